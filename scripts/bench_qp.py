"""``python scripts/bench_qp.py`` is ``marl-crowd bench qp`` run from a checkout.

The command, its --help included, is marl_crowd/commands/bench_qp.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("bench_qp"))
