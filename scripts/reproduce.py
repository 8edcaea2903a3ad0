"""``python scripts/reproduce.py`` is ``marl-crowd reproduce`` run from a checkout.

The command, its --help included, is marl_crowd/commands/reproduce.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("reproduce"))
