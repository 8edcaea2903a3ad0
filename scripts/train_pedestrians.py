"""``python scripts/train_pedestrians.py`` is ``marl-crowd train_pedestrians`` run from a checkout.

The command, its --help included, is marl_crowd/commands/train_pedestrians.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("train_pedestrians"))
