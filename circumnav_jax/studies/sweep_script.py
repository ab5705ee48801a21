"""The command line of the runnable sweep-study scripts in ``studies/``:
``python studies/sweep_NAME.py [OUT_DIR] [TRIALS] [--dask-local N]`` (re-running resumes)."""

from __future__ import annotations


def main(study_module: str, default_trials: int, argv: list[str]) -> int:
    from circumnav_jax.experiment.jax_setup import configure

    configure()  # float64, one JAX host device per core (the blocks' trials are split over them)
    import importlib

    mod = importlib.import_module(f"circumnav_jax.studies.{study_module}")
    name = study_module.replace("_", "-")
    args = [a for a in argv if not a.startswith("--")]
    scheduler = None
    if "--dask-local" in argv:
        from distributed import Client, LocalCluster

        n = int(argv[argv.index("--dask-local") + 1])
        args = [a for a in args if a != str(n)]
        scheduler = Client(LocalCluster(n_workers=n, threads_per_worker=1, dashboard_address=None))
    out = args[0] if args else f"results/{name}"
    trials = int(args[1]) if len(args) > 1 else default_trials
    s = mod.run(out, trials=trials, scheduler=scheduler)
    print(f"{name}: {s['seconds']:.1f} s; report: {out}/report.md")
    return 0
