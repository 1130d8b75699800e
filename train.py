"""Train an A2C rebalancing policy: ``python train.py --help`` (the same program as ``amodjax-train``)."""

import sys

from amodjax.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
