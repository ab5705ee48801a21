"""Runnable script for the dkf-occlusion study (paper Sec. V-B, Fig. 7).

Edit the configuration below and run `python studies/dkf_occlusion.py`; it is the same as
`circumnav study dkf-occlusion --trials 500 --seed 0 --out results/dkf-occlusion`.
"""

import sys

from circumnav_jax.cli.main import main

if __name__ == "__main__":
    sys.exit(main(["study", "dkf-occlusion", "--trials", "500", "--seed", "0",
                   "--out", "results/dkf-occlusion", *sys.argv[1:]]))
