"""What every script's command line shares: the parser, world options, and errors as one line.

* No silent prefix matching (``--num-ped`` is not ``--num-pedestrians``): ``allow_abbrev=False``.
* A bad option or value is one line -- ``prog: error: ...`` and where to read the options --, not
  the whole usage text and never a traceback: world options are validated here, and scripts turn
  the errors of building a controller into :meth:`CrowdArgumentParser.error` as well.
"""

from __future__ import annotations

import argparse
from typing import Any, NoReturn

from marl_crowd.config import add_world_arguments, world_config, world_kwargs_from_args

#: Errors a user's input raises while a script sets up (as opposed to bugs, which keep their traceback).
USER_ERRORS = (ValueError, TypeError, FileNotFoundError, FileExistsError, PermissionError)


class CrowdArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with ``allow_abbrev=False`` and one-line errors."""

    def __init__(self, description: str | None = None, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(description=description, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n(see {self.prog} --help for the options)\n")


def make_parser(description: str | None, world_options: bool = True) -> CrowdArgumentParser:
    """A script's parser; with ``world_options`` one ``--flat-name`` option per world option."""
    parser = CrowdArgumentParser(description)
    if world_options:
        add_world_arguments(parser)
    return parser


def world_options(parser: argparse.ArgumentParser, args: argparse.Namespace, preset: str | None = None,
                  base: dict[str, Any] | None = None) -> dict[str, Any]:
    """The flat world options set on the command line over ``base`` (e.g. what a policy file
    needs), checked now: a bad value is a parser error naming the option."""
    options = {**(base or {}), **world_kwargs_from_args(args)}
    try:
        world_config(preset=preset, **options)
    except USER_ERRORS as error:
        parser.error(str(error))
    return options
