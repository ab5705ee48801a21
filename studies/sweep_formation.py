"""Sweep study: formation error vs (kp, kv) and vs (k_rho, U1) (issue 5).

Run `python studies/sweep_formation.py [OUT_DIR] [TRIALS]`; re-running resumes the sweep stores.
Add `--dask-local N` to run the blocks on a local Dask cluster of N workers.
"""

import sys

if __name__ == "__main__":
    from circumnav_jax.cli import _setup

    _setup()  # float64, one JAX host device per core (the blocks' trials are split over them)
    from circumnav_jax.studies import sweep_formation

    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    scheduler = None
    if "--dask-local" in sys.argv:
        from distributed import Client, LocalCluster

        n = int(sys.argv[sys.argv.index("--dask-local") + 1])
        args = [a for a in args if a != str(n)]
        scheduler = Client(LocalCluster(n_workers=n, threads_per_worker=1, dashboard_address=None))
    out = args[0] if args else "results/sweep-formation"
    trials = int(args[1]) if len(args) > 1 else 32
    s = sweep_formation.run(out, trials=trials, scheduler=scheduler)
    print(f"sweep-formation: {s['seconds']:.1f} s; report: {out}/report.md")
