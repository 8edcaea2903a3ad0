"""``python scripts/train_predictor.py`` is ``marl-crowd train_predictor`` run from a checkout.

The command, its --help included, is marl_crowd/commands/train_predictor.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("train_predictor"))
