"""``python scripts/view.py`` is ``marl-crowd view`` run from a checkout.

The command, its --help included, is marl_crowd/commands/view.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("view"))
