"""The sweep studies as commands: ``circumnav sweep-study NAME`` and ``circumnav reproduce --sweeps``.

  circumnav sweep-study sweep-bias|sweep-dkf|sweep-formation [--out DIR] [--trials M] [--seed S] [--quick]
                        [--dask-local N | --scheduler tcp://HOST:PORT] [--json] [--float32]

Each sweep study (:data:`SWEEP_STUDY_RUNS`, the one list of them) runs its grid(s) x M trials
into resumable Zarr stores in ``--out`` (default ``results/NAME``) and writes its heatmaps,
report.md and results.json; re-running the same command resumes (finished blocks are skipped).
``--quick``: a smoke run (2 x 2 grids, a few trials, short scenarios: the sizes the tests use).
"""

from __future__ import annotations

import importlib
import os
from typing import Callable, NamedTuple

from circumnav_jax.cli.options import positive_int, print_json

__all__ = ["SWEEP_STUDY_RUNS", "SweepStudyRun", "add_parsers", "cmd_sweep_study", "run_sweep_study",
           "reproduce_sweeps", "sweep_runs"]


class SweepStudyRun(NamedTuple):
    """A sweep study as the commands run it.

    module: the module whose ``run(out_dir, ..., trials=, seed=, params=, progress=, scheduler=)``
    runs it; trials: its default trials per grid point; doc: one line; quick(): the keyword
    arguments of ``run`` for ``--quick`` (grids, trials, trial chunk, a short scenario)."""

    module: str
    trials: int
    doc: str
    quick: Callable


def _quick_bias() -> dict:
    from circumnav_jax.sim.scenario import Scenario

    return dict(a_values=[0.01, 0.3], vio_values=[0.005, 0.02], trials=4, trial_chunk=4,
                scenario=Scenario(n_agents=2, n_steps=200, dt=0.1, burn_in_s=5.0))


def _quick_dkf() -> dict:
    from circumnav_jax.sim.scenario import Scenario

    return dict(eps_values=[0.1, 0.5], frac_values=[0.15, 0.3], trials=4, trial_chunk=4,
                scenario=Scenario(n_agents=2, n_steps=300, dt=0.1, burn_in_s=10.0, record_every=2))


def _quick_formation() -> dict:
    from circumnav_jax.sim.scenario import Scenario

    grids = {"kp_kv": {"kp": [1.0, 1.5], "kv": [1.5, 2.0]}, "krho_u1": {"k_rho": [0.3, 0.6], "U1": [1.0, 2.0]}}
    return dict(grids=grids, trials=2, trial_chunk=2,
                scenario=Scenario(n_agents=3, n_steps=450, dt=0.1, burn_in_s=30.0, record_every=5))


SWEEP_STUDY_RUNS = {
    "sweep-bias": SweepStudyRun("circumnav_jax.studies.sweep_bias", 100,
                                "relative-localization bias vs the tanh rate a and the VIO noise", _quick_bias),
    "sweep-dkf": SweepStudyRun("circumnav_jax.studies.sweep_dkf", 100,
                               "occluded target RMSE vs the DKF's epsilon and the occlusion fraction", _quick_dkf),
    "sweep-formation": SweepStudyRun("circumnav_jax.studies.sweep_formation", 32,
                                     "formation error vs (kp, kv) and (k_rho, U1)", _quick_formation),
}
"""The sweep studies by name (the command's choices, ``reproduce --sweeps``, the ``studies/`` scripts)."""


def run_sweep_study(name: str, out_dir: str, *, quick: bool = False, trials: int | None = None, seed: int = 0,
                    float32: bool = False, progress: bool | None = None, scheduler=None) -> dict:
    """Run (or resume) the sweep study ``name`` into ``out_dir``; returns its summary.

    trials: per grid point (default the study's, or the quick size with ``quick``)."""
    import numpy as np

    from circumnav_jax.sim.scenario import default_params

    if name not in SWEEP_STUDY_RUNS:
        raise ValueError(f"unknown sweep study {name!r}; available: {', '.join(SWEEP_STUDY_RUNS)}")
    entry = SWEEP_STUDY_RUNS[name]
    kwargs = entry.quick() if quick else {"trials": entry.trials}
    if trials is not None:
        kwargs["trials"] = trials
    run = importlib.import_module(entry.module).run
    return run(out_dir, seed=seed, params=default_params(np.float32 if float32 else np.float64), progress=progress,
               scheduler=scheduler, **kwargs)


def sweep_runs(summary: dict) -> list:
    """The ``run_sweep`` summaries inside a sweep study's summary (one per store)."""
    return [summary["sweep"]] if "sweep" in summary else list(summary["sweeps"].values())


class _Scheduler:
    """``--scheduler ADDR`` as given, or ``--dask-local N``: a local cluster closed on exit."""

    def __init__(self, address: str | None, local: int | None):
        if address and local:
            raise ValueError("give --scheduler or --dask-local, not both")
        self.address, self.local, self.client, self.cluster = address, local, None, None

    def __enter__(self):
        if not self.local:
            return self.address
        from distributed import Client, LocalCluster

        self.cluster = LocalCluster(n_workers=self.local, threads_per_worker=1, processes=True, dashboard_address=None)
        self.client = Client(self.cluster)
        return self.client

    def __exit__(self, *exc):
        if self.client is not None:
            self.client.close()
            self.cluster.close()
        return False


def _line(name: str, s: dict, out: str) -> str:
    runs = sweep_runs(s)
    done = sum(r["blocks_computed_now"] for r in runs)
    skipped = sum(r["blocks_skipped"] for r in runs)
    return (f"{name}: {s['trials']} trials per grid point in {s['seconds']:.1f} s ({done} blocks computed, {skipped} "
            f"already in the store{'s' if len(runs) > 1 else ''}); report: {os.path.join(out, 'report.md')}")


def cmd_sweep_study(args) -> int:
    from circumnav_jax.experiment.jax_setup import configure

    configure(args.float32)
    out = args.out or os.path.join("results", args.name)
    with _Scheduler(args.scheduler, args.dask_local) as scheduler:
        s = run_sweep_study(args.name, out, quick=args.quick, trials=args.trials, seed=args.seed,
                            float32=args.float32, progress=False if args.json else None, scheduler=scheduler)
    if args.json:
        print_json(s)
    else:
        print(_line(args.name, s, out))
    return 0


def reproduce_sweeps(out: str, quick: bool, seed: int, float32: bool, quiet: bool) -> dict:
    """``circumnav reproduce --sweeps``: every sweep study into ``out/NAME``; {name: summary}."""
    results = {}
    for name in SWEEP_STUDY_RUNS:
        sub = os.path.join(out, name)
        results[name] = run_sweep_study(name, sub, quick=quick, seed=seed, float32=float32,
                                        progress=False if quiet else None)
        if not quiet:
            print(_line(name, results[name], sub))
    return results


def add_parsers(sub) -> None:
    """Register ``sweep-study`` on the ``circumnav`` subparsers ``sub``."""
    p = sub.add_parser("sweep-study", help="a sweep study: grid(s) x M trials, heatmaps and report.md (resumable)",
                       description="; ".join(f"{n}: {e.doc}" for n, e in SWEEP_STUDY_RUNS.items()))
    p.add_argument("name", choices=SWEEP_STUDY_RUNS)
    p.add_argument("--out", default=None, metavar="DIR",
                   help="directory for the Zarr store(s), report.md, results.json and figures (default results/NAME; "
                        "re-running resumes)")
    p.add_argument("--trials", type=positive_int, default=None,
                   help="trials per grid point (default: " + ", ".join(f"{n} {e.trials}" for n, e in
                                                                      SWEEP_STUDY_RUNS.items()) + "; --quick: 2-4)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="a smoke run: 2 x 2 grids, a few trials, short scenarios")
    p.add_argument("--dask-local", type=positive_int, default=None, metavar="N",
                   help="start a local Dask cluster of N worker processes")
    p.add_argument("--scheduler", default=None, help="a Dask scheduler address tcp://HOST:PORT: blocks become tasks")
    p.add_argument("--json", action="store_true", help="print the study's summary as one JSON object on stdout")
    p.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    p.set_defaults(func=cmd_sweep_study)
