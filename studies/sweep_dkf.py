"""Sweep study: DKF occluded RMSE vs epsilon x occlusion fraction (issue 5).

Run `python studies/sweep_dkf.py [OUT_DIR] [TRIALS]`; re-running resumes the sweep store.
Add `--dask-local N` to run the blocks on a local Dask cluster of N workers.
"""

import sys

if __name__ == "__main__":
    from circumnav_jax.studies.sweep_script import main

    sys.exit(main("sweep_dkf", 100, sys.argv[1:]))
