"""Runnable script for the circumnavigation study (paper Sec. V-C, Fig. 8).

Edit the configuration below and run `python studies/circumnavigation.py`; it is the same as
`circumnav study circumnavigation --trials 200 --seed 0 --out results/circumnavigation`.
"""

import sys

from circumnav_jax.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["study", "circumnavigation", "--trials", "200", "--seed", "0",
                   "--out", "results/circumnavigation", *sys.argv[1:]]))
