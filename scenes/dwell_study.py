"""The paper's dwell-time study: ten creep tests, two in vivo protocols, the open modelling
choices, and outputs/dwell_study/report.md with its figures (docs/study.md).

    python scenes/dwell_study.py                         # axi_converged (the default)
    python scenes/dwell_study.py --lattice standard      # the 3-D quarter
"""
import sys

from taichi_skin.cli import main

if __name__ == "__main__":
    sys.exit(main(["study", "dwell", *sys.argv[1:]]))
