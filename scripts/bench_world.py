"""``python scripts/bench_world.py`` is ``marl-crowd bench world`` run from a checkout.

The command, its --help included, is marl_crowd/commands/bench_world.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("bench_world"))
