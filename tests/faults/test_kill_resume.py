"""Kill and resume (circumnav_jax.faults.kill_resume): a SIGKILLed sweep, re-run, equals an
uninterrupted one bit for bit; and the two crash windows that did not resume (found by the
campaign) stay fixed: a sweep killed while creating its store, a tuning run killed after its
last checkpoint (early stop) and before writing its file."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from circumnav_jax.experiment import sweep
from circumnav_jax.experiment import tuning as tu
from circumnav_jax.faults import kill_resume as kr
from circumnav_jax.sim.scenario import Scenario
from circumnav_jax.studies.circumnavigation import tuning as cnt
from circumnav_jax.studies.registry import SWEEP_STUDIES

RL = SWEEP_STUDIES["relative-localization"]
SC = Scenario(n_agents=2, n_steps=200, dt=0.1, burn_in_s=5.0)


class _Killed(RuntimeError):
    pass


@pytest.mark.parametrize("writes", [1, 4, 9])
def test_sweep_killed_while_creating_its_store_resumes(tmp_path, monkeypatch, writes):
    """The store's creation stops after ``writes`` file writes (as a SIGKILL would): the
    re-run must not find a half-made store at --out (it was refused as "a different sweep"),
    and creates it afresh. No block is computed (max_blocks=0): nothing is compiled."""
    import zarr.storage

    spec = sweep.SweepSpec("relative-localization", {"a": np.linspace(0.01, 0.5, 3)}, trials=4, seed=2,
                           grid_rows=2, trial_chunk=2)
    store = tmp_path / "s.zarr"
    real_set, n = zarr.storage.LocalStore.set, {"n": 0}

    async def dying_set(self, key, value):
        n["n"] += 1
        if n["n"] > writes:
            raise _Killed(f"killed after {writes} writes")
        return await real_set(self, key, value)

    monkeypatch.setattr(zarr.storage.LocalStore, "set", dying_set)
    with pytest.raises(_Killed):
        sweep.run_sweep(spec, str(store), study=RL, scenario=SC, progress=False, max_blocks=0)
    monkeypatch.setattr(zarr.storage.LocalStore, "set", real_set)
    assert n["n"] > writes
    r = sweep.run_sweep(spec, str(store), study=RL, scenario=SC, progress=False, max_blocks=0)
    assert r["blocks"] == 4 and r["blocks_done"] == 0 and not r["complete"]
    assert not (tmp_path / "s.zarr.partial").exists()  # the interrupted creation's leftover is gone
    ds = sweep.open_sweep(str(store))
    assert ds.attrs["fingerprint"] == r["fingerprint"] and np.all(np.isnan(ds["mse_steady"].values))


class _QuadraticTuner:
    """A stand-in for the compiled Tuner (nothing to compile): loss sum((z - 1)^2) per trial
    plus a per-trial offset, its exact gradient."""

    names, trials, n_devices = ("kp", "kv"), 4, 1

    def z0(self):
        return np.zeros(2)

    def warm_up(self, z=None):
        pass

    def values(self, z):
        return {n: float(np.exp(v)) for n, v in zip(self.names, np.asarray(z, float))}

    def apply(self, z, args):
        return args

    def loss_and_grad(self, z, keys, args=None):
        z = np.asarray(z, float)
        return float(np.sum((z - 1) ** 2)), 2 * (z - 1), np.zeros((self.trials, 4))

    def evaluate(self, z, key, n, args=None, smooth=False):
        base = float(np.sum((np.asarray(z, float) - 1) ** 2))
        loss = base + 0.1 * np.arange(n) / n
        return loss, np.tile(loss[:, None] / 4, (1, 4))


@pytest.mark.parametrize("patience,lr", [(1, 1e-6), (100, 0.05)])
def test_tuning_killed_after_its_last_checkpoint_resumes_identically(tmp_path, patience, lr):
    """A run killed after its last checkpoint and before writing its file leaves exactly the
    uninterrupted run's final checkpoint and no file; the re-run must give the same result.
    With early stopping (patience 1, a learning rate too small to improve) the re-run went on
    optimising past the step the run had stopped at."""
    cfg = tu.TuneConfig(names=("kp", "kv"), horizon_s=3.0, steps=6, trials=4, validation_trials=4, test_trials=4,
                        eval_every=1, patience=patience, learning_rate=lr)
    full = tu.tune(cfg, cnt.TUNING, out=str(tmp_path / "full.json"), progress=False, tuner=_QuadraticTuner(),
                   evaluate_variants=False)
    assert full["stopped_early"] == (patience == 1)
    assert full["steps_run"] == (1 if patience == 1 else 6)
    shutil.copy(tmp_path / "full.json.ckpt.npz", tmp_path / "killed.json.ckpt.npz")
    resumed = tu.tune(cfg, cnt.TUNING, out=str(tmp_path / "killed.json"), progress=False, tuner=_QuadraticTuner(),
                      evaluate_variants=False)
    assert resumed["resumed_from"] == full["steps_run"]
    for k in ("steps_run", "stopped_early", "best_step", "values", "loss_curve", "evaluation"):
        assert resumed[k] == full[k], k
    assert kr.compare_tuned(tmp_path / "full.json", tmp_path / "killed.json") == []
    # the comparison sees a changed tuned value
    d = json.loads((tmp_path / "killed.json").read_text())
    d["values"]["kp"] = np.nextafter(d["values"]["kp"], 10)
    (tmp_path / "killed.json").write_text(json.dumps(d))
    assert any("values" in x for x in kr.compare_tuned(tmp_path / "full.json", tmp_path / "killed.json"))


def test_a_killed_sweep_resumes_bit_for_bit(tmp_path):
    """The campaign's sweep job (subprocesses): one SIGKILL inside the work, the resume, the
    store equal to the uninterrupted reference; a changed value is seen."""
    r = kr.run_kill_resume(tmp_path, seed=0, quick=True, jobs=("sweep",))
    assert r["kills"] == 1 and r["resumes_identical"] == 1 and r["failed_resumes"] == 0
    (job,) = r["jobs"]
    assert job["reference_ok"] and job["identical"] and len(job["kill_times"]) == 1
    run = [x for x in job["runs"] if x["kills"]][0]
    killed, resumed = run["launches"][0], run["launches"][-1]
    assert killed["returncode"] == -9 and 0 < killed["units_at_end"] < job["progress_units"]
    # the resume skipped what the killed launch had finished, and completed
    assert resumed["returncode"] == 0 and resumed["units_at_start"] == killed["units_at_end"]
    assert resumed["units_at_end"] == job["progress_units"]
    out = json.loads((Path(run["out"]).parent / f"launch{len(run['launches']) - 1}.stdout").read_text())
    assert out["complete"] and out["blocks_skipped"] == killed["units_at_end"]
    json.dumps(r, allow_nan=False)
    assert len(kr.figure(r).axes) == 2  # per job: the launches, the progress
    # the comparison sees one changed value
    import zarr

    ref = tmp_path / "sweep" / "reference" / "sweep.zarr"
    arr = zarr.open_array(str(Path(run["out"]) / "mse_steady"), mode="r+")
    arr[0, 0, 0, 0] = np.nextafter(arr[0, 0, 0, 0], np.inf)
    assert kr.compare_sweeps(ref, run["out"]) == ["mse_steady: 1 of %d values differ" % arr.size]
