"""The notebooks in notebooks/: committed clean (no outputs), and executed end to end at tiny sizes.

Each notebook's first code cell is tagged ``parameters`` (papermill convention); the test inserts
an ``injected-parameters`` cell after it with tiny values, runs the notebook with nbclient in a
kernel of this very interpreter (a ``python3`` kernel spec written to a temporary JUPYTER_PATH
entry, which jupyter searches first, so a user-level spec pointing elsewhere cannot be picked
up), working directory and every output in ``tmp_path``, then checks what it produced.
"""

import ast
import json
import os
import sys
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
NAMES = ("bias_study.ipynb", "sweeps.ipynb", "tuning.ipynb")
CELL_TIMEOUT_S = 600  # per cell; each notebook takes ~30-40 s of CPU at the sizes below
ALLOWED_IMPORTS = {"circumnav_jax", "numpy", "matplotlib", "xarray", "jax"}
SHORT = dict(N_STEPS=200, BURN_IN_S=5.0)  # the short Scenario of tests/test_sweep.py


def _code_source(cell) -> str:
    """A code cell's Python, IPython magics (``%...``) dropped."""
    return "\n".join(line for line in cell.source.splitlines() if not line.lstrip().startswith("%"))


def _parameters_index(nb) -> int:
    return next(i for i, c in enumerate(nb.cells) if "parameters" in c.get("metadata", {}).get("tags", []))


def _outputs(nb, kind=None):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if kind is None or o.output_type == kind]


def _text(nb) -> str:
    return "".join(o.get("text", "") for o in _outputs(nb, "stream"))


def _pngs(nb) -> int:
    return sum("image/png" in o.get("data", {}) for o in _outputs(nb) if o.output_type in ("display_data", "execute_result"))


@pytest.mark.parametrize("name", NAMES)
def test_committed_notebook_is_clean(name):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    for c in code:
        assert c.outputs == [] and c.execution_count is None, f"{name}: commit it without outputs (cell {c.get('id')})"
    assert "parameters" in code[0].metadata.get("tags", []), "the first code cell must be tagged 'parameters'"
    assert nb.metadata.get("kernelspec", {}).get("name") == "python3"
    third_party = set()
    for c in code:
        for node in ast.walk(ast.parse(_code_source(c))):
            if isinstance(node, ast.Import):
                third_party |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                third_party.add(node.module.split(".")[0])
    third_party -= set(sys.stdlib_module_names)
    assert third_party <= ALLOWED_IMPORTS, f"{name} imports {sorted(third_party - ALLOWED_IMPORTS)}"


@pytest.fixture(scope="module")
def this_python_kernel(tmp_path_factory):
    """JUPYTER_PATH with a 'python3' kernel spec that runs sys.executable; inline matplotlib in the kernel."""
    d = tmp_path_factory.mktemp("jupyter")
    spec = d / "kernels" / "python3"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (test interpreter)", "language": "python"}))
    old = os.environ.get("JUPYTER_PATH")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JUPYTER_PATH", str(d) + (os.pathsep + old if old else ""))
        mp.delenv("MPLBACKEND", raising=False)  # ipykernel then selects its inline backend
        yield


def _execute(name: str, overrides: dict, workdir: Path):
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    i = _parameters_index(nb)
    declared = {t.id for node in ast.parse(nb.cells[i].source).body if isinstance(node, ast.Assign)
                for t in node.targets if isinstance(t, ast.Name)}
    assert set(overrides) <= declared, f"{name}: no such parameters {sorted(set(overrides) - declared)}"
    nb.cells.insert(i + 1, nbformat.v4.new_code_cell(
        "\n".join(f"{k} = {v!r}" for k, v in overrides.items()), metadata={"tags": ["injected-parameters"]}))
    nb.cells.append(nbformat.v4.new_code_cell("import sys\nprint('KERNEL_PYTHON=' + sys.executable)"))
    NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                   resources={"metadata": {"path": str(workdir)}}).execute()  # raises CellExecutionError on error
    assert not _outputs(nb, "error")
    kernel_python = _text(nb).split("KERNEL_PYTHON=")[-1].strip()
    assert os.path.realpath(kernel_python) == os.path.realpath(sys.executable)
    return nb


def test_bias_study_notebook_runs(this_python_kernel, tmp_path):
    out = tmp_path / "out"
    nb = _execute("bias_study.ipynb", dict(TRIALS=4, HYPOTHESIS_TRIALS=4, SEED=1, OUT_DIR=str(out), **SHORT), tmp_path)
    summary = json.loads((out / "results.json").read_text())
    assert summary["trials"] == 4 and summary["seed"] == 1 and summary["dtype"] == "float64"
    assert (out / "report.md").is_file() and (out / "radial_bias_vs_time.png").is_file()
    text = _text(nb)
    assert "| method" in text and "radial bias steady" in text
    for m in ("kf", "modified_kf", "bias_compensated_kf", "rls"):  # the printed table shows the measured numbers
        d = summary["methods_detail"][m]
        assert f"{d['rmse_steady']:.3f} [" in text and f"{d['radial_bias_steady']:+.3f} [" in text
    assert _pngs(nb) >= 4  # per-method bars, hypotheses, the study's error and radial-bias figures


def test_sweeps_notebook_runs(this_python_kernel, tmp_path):
    from circumnav_jax.experiment import sweep

    store_dir = tmp_path / "store"
    store_dir.mkdir()
    nb = _execute("sweeps.ipynb", dict(A_VALUES=[0.01, 0.3], VIO_SIGMA_VALUES=[0.005, 0.02], TRIALS=4, TRIAL_CHUNK=2,
                                       GRID_ROWS=1, SEED=2, FIRST_RUN_MAX_BLOCKS=2, STORE_DIR=str(store_dir), **SHORT),
                  tmp_path)
    text = _text(nb)
    assert "'blocks_done': 2, 'blocks_computed_now': 2, 'blocks_skipped': 0, 'complete': False" in text  # interrupted
    assert "'blocks_done': 4, 'blocks_computed_now': 2, 'blocks_skipped': 2, 'complete': True" in text  # resumed
    assert "third run: computed 0 skipped 4" in text
    ds = sweep.open_sweep(str(store_dir / "sweep.zarr"))
    assert dict(ds["mse_steady"].sizes) == {"a": 2, "vio_sigma": 2, "trial": 4, "method": 4}
    assert ds["mse_steady"].dims == ("a", "vio_sigma", "trial", "method")
    assert bool(ds["done"].values.all()) and ds.attrs["seed"] == 2 and ds.attrs["study"] == "relative-localization"
    for m in ("mse_steady", "radial_steady", "nees_steady", "nis_steady"):
        assert not np.isnan(ds[m].values).any()
    np.testing.assert_array_equal(ds["a"].values, [0.01, 0.3])
    assert _pngs(nb) >= 3  # RMSE heatmaps, radial-bias heatmaps, lines with CI bands
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]  # nothing written beside the given directory


def test_tuning_notebook_runs(this_python_kernel, tmp_path):
    out = tmp_path / "out"
    nb = _execute("tuning.ipynb", dict(NAMES="kp,kv", STEPS=3, TRIALS=2, HORIZON_S=2.0, VALIDATION_TRIALS=2,
                                       TEST_TRIALS=2, EVAL_EVERY=2, SEED=1, OUT_DIR=str(out)), tmp_path)
    t = json.loads((out / "tuned.json").read_text())
    assert set(t["values"]) == {"kp", "kv"} and t["steps_run"] == 3 and t["config"]["seed"] == 1
    assert set(t["evaluation"]) == {"held-out", "noise-x2", "failure", "packet-loss"}
    text = _text(nb)
    for k, e in t["evaluation"].items():  # the printed table shows the measured numbers
        assert f"{k:12s} J {e['default']:.4f} -> {e['tuned']:.4f}: {100 * e['improvement']:+.1f} %" in text
    assert _pngs(nb) >= 3  # loss curve, improvements with CIs, the objective's terms
