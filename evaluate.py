"""Evaluate rebalancing policies on cities: ``python evaluate.py --help`` (the same program as ``amodjax-evaluate``)."""

import sys

from amodjax.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
