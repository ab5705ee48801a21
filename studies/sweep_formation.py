"""Sweep study: formation error vs (kp, kv) and vs (k_rho, U1) (issue 5).

Edit the configuration below and run `python studies/sweep_formation.py`; it is the same as
`circumnav sweep-study sweep-formation --seed 0 --out results/sweep-formation` (re-running
resumes the sweep store; options pass through: `--trials M`, `--quick`, `--dask-local N`, `--json`).
"""

import sys

from circumnav_jax.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["sweep-study", "sweep-formation", "--seed", "0", "--out", "results/sweep-formation",
                   *sys.argv[1:]]))
