"""``python scripts/train.py`` is ``marl-crowd train`` run from a checkout.

The command, its --help included, is marl_crowd/commands/train.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("train"))
