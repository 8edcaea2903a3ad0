"""``python scripts/bench_controllers.py`` is ``marl-crowd bench controllers`` run from a checkout.

The command, its --help included, is marl_crowd/commands/bench_controllers.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("bench_controllers"))
