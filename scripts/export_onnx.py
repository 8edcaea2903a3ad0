"""``python scripts/export_onnx.py`` is ``marl-crowd export_onnx`` run from a checkout.

The command, its --help included, is marl_crowd/commands/export_onnx.py.
"""

import sys

from marl_crowd.commands import run

if __name__ == "__main__":
    sys.exit(run("export_onnx"))
