"""Sweep study: formation error vs (kp, kv) and vs (k_rho, U1) (issue 5).

Run `python studies/sweep_formation.py [OUT_DIR] [TRIALS]`; re-running resumes the sweep stores.
Add `--dask-local N` to run the blocks on a local Dask cluster of N workers.
"""

import sys

if __name__ == "__main__":
    from circumnav_jax.studies.sweep_script import main

    sys.exit(main("sweep_formation", 32, sys.argv[1:]))
