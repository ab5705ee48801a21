"""Re-execute the committed notebooks in place, so they carry their outputs (figures included).

    python notebooks/regenerate.py [NAME ...]     # NAME: bias_study, sweeps, tuning (default: all)

Each notebook runs top to bottom at its own committed parameter values, with nbclient in a
kernel of this interpreter (a ``python3`` kernel spec in a temporary JUPYTER_PATH entry), its
working directory and temporary files in a temporary directory that is removed afterwards (no
result file lands in the repository). Cell timing metadata is not recorded; the notebook's
metadata gets ``circumnav.source_sha256``, the :func:`source_sha256` of its code cells, which
``tests/test_notebooks.py`` compares with the current cells to catch stale outputs.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
NAMES = ("bias_study", "sweeps", "tuning")
CELL_TIMEOUT_S = 1800


def source_sha256(nb) -> str:
    """SHA-256 of the notebook's code cells' sources, in order (outputs and markdown excluded)."""
    code = [c["source"] for c in nb["cells"] if c["cell_type"] == "code"]
    return hashlib.sha256(json.dumps(code).encode()).hexdigest()


@contextlib.contextmanager
def this_python_kernel(directory):
    """Within: JUPYTER_PATH starts with ``directory``, holding a ``python3`` kernel spec that runs
    ``sys.executable``; MPLBACKEND unset (the kernel then selects its inline backend)."""
    spec = Path(directory) / "kernels" / "python3"
    spec.mkdir(parents=True, exist_ok=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "Python 3 (this interpreter)", "language": "python"}))
    saved = {k: os.environ.get(k) for k in ("JUPYTER_PATH", "MPLBACKEND")}
    os.environ["JUPYTER_PATH"] = str(directory) + (os.pathsep + saved["JUPYTER_PATH"] if saved["JUPYTER_PATH"] else "")
    os.environ.pop("MPLBACKEND", None)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def regenerate(name: str) -> float:
    """Execute ``notebooks/<name>.ipynb`` in place; returns the seconds it took."""
    import nbformat
    from nbclient import NotebookClient

    path = HERE / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"regenerate-{name}-") as tmp:
        saved_tmpdir = os.environ.get("TMPDIR")
        os.environ["TMPDIR"] = tmp  # the kernel's tempfile.mkdtemp() lands here too
        try:
            with this_python_kernel(Path(tmp) / "jupyter"):
                NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3", record_timing=False,
                               resources={"metadata": {"path": tmp}}).execute()
        finally:
            if saved_tmpdir is None:
                os.environ.pop("TMPDIR", None)
            else:
                os.environ["TMPDIR"] = saved_tmpdir
    seconds = time.perf_counter() - t0
    for c in nb.cells:
        c.metadata.pop("execution", None)
    nb.metadata["language_info"] = {"name": "python"}  # the kernel's version details: volatile
    nb.metadata["circumnav"] = {"source_sha256": source_sha256(nb),
                                "regenerate": f"python notebooks/regenerate.py {name}"}
    nbformat.validate(nb)
    nbformat.write(nb, path)
    return seconds


def main(argv: list[str]) -> int:
    names = [n.removesuffix(".ipynb") for n in argv] or list(NAMES)
    unknown = sorted(set(names) - set(NAMES))
    if unknown:
        print(f"unknown notebook(s) {unknown}; choose from {list(NAMES)}", file=sys.stderr)
        return 2
    for name in names:
        seconds = regenerate(name)
        size = (HERE / f"{name}.ipynb").stat().st_size
        print(f"{name}.ipynb: {seconds:.0f} s, {size / 1e6:.2f} MB", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
