"""Sweep study: relative-localization bias vs the tanh rate a and the VIO noise (issue 5).

Edit the configuration below and run `python studies/sweep_bias.py`; it is the same as
`circumnav sweep-study sweep-bias --seed 0 --out results/sweep-bias` (re-running
resumes the sweep store; options pass through: `--trials M`, `--quick`, `--dask-local N`, `--json`).
"""

import sys

from circumnav_jax.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["sweep-study", "sweep-bias", "--seed", "0", "--out", "results/sweep-bias",
                   *sys.argv[1:]]))
