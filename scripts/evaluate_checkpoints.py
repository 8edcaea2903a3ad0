"""``python scripts/evaluate_checkpoints.py`` is ``marl-crowd evaluate_checkpoints`` run from a checkout.

The command, its --help included, is marl_crowd/commands/evaluate_checkpoints.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("evaluate_checkpoints"))
