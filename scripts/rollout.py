"""``python scripts/rollout.py`` is ``marl-crowd rollout`` run from a checkout.

The command, its --help included, is marl_crowd/commands/rollout.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("rollout"))
