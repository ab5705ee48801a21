"""Sweep study: DKF occluded RMSE vs epsilon x occlusion fraction (issue 5).

Edit the configuration below and run `python studies/sweep_dkf.py`; it is the same as
`circumnav sweep-study sweep-dkf --seed 0 --out results/sweep-dkf` (re-running
resumes the sweep store; options pass through: `--trials M`, `--quick`, `--dask-local N`, `--json`).
"""

import sys

from circumnav_jax.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["sweep-study", "sweep-dkf", "--seed", "0", "--out", "results/sweep-dkf",
                   *sys.argv[1:]]))
