"""Runnable script for the relative-localization study (paper Table I, Fig. 5).

Edit the configuration below and run `python studies/relative_localization.py`; it is the
same as `circumnav study relative-localization --trials 1000 --seed 0 --out results/relative-localization`.
"""

import sys

from circumnav_jax.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["study", "relative-localization", "--trials", "1000", "--seed", "0",
                   "--out", "results/relative-localization", *sys.argv[1:]]))
