"""``python scripts/bench_geometry.py`` is ``marl-crowd bench geometry`` run from a checkout.

The command, its --help included, is marl_crowd/commands/bench_geometry.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("bench_geometry"))
