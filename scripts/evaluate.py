"""``python scripts/evaluate.py`` is ``marl-crowd evaluate`` run from a checkout.

The command, its --help included, is marl_crowd/commands/evaluate.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("evaluate"))
