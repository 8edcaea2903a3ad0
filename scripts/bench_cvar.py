"""``python scripts/bench_cvar.py`` is ``marl-crowd bench cvar`` run from a checkout.

The command, its --help included, is marl_crowd/commands/bench_cvar.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("bench_cvar"))
