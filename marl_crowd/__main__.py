"""``python -m marl_crowd <command> ...``: the ``marl-crowd`` console command (:mod:`marl_crowd.commands`)."""

import sys

from marl_crowd.commands import main

sys.exit(main())
