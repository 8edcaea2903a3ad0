"""``python scripts/bench_train.py`` is ``marl-crowd bench train`` run from a checkout.

The command, its --help included, is marl_crowd/commands/bench_train.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("bench_train"))
