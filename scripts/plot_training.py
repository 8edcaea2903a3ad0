"""``python scripts/plot_training.py`` is ``marl-crowd plot_training`` run from a checkout.

The command, its --help included, is marl_crowd/commands/plot_training.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("plot_training"))
