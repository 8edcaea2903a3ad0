"""``python scripts/bench_multi_robot.py`` is ``marl-crowd bench multi_robot`` run from a checkout.

The command, its --help included, is marl_crowd/commands/bench_multi_robot.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("bench_multi_robot"))
