"""Runnable script for the real-uwb study (the four relative filters on the real MILUV ranges).

Edit the configuration below and run `python studies/real_uwb.py`; it is the same as
`circumnav study real-uwb --trials 50 --seed 0 --out results/real-uwb` (trials = VIO-noise
seeds). The data folder defaults to the packaged copy circumnav_jax/data/miluv; set
CIRCUMNAV_MILUV_DIR to use another copy.
"""

import sys

from circumnav_jax.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["study", "real-uwb", "--trials", "50", "--seed", "0",
                   "--out", "results/real-uwb", *sys.argv[1:]]))
