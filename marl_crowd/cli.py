"""What every script's command line shares: the parser, world options, and errors as one line.

* One thread budget: ``--threads N|auto`` (:mod:`marl_crowd.threads`), applied as soon as the
  command line is parsed, before any world or model exists.
* No silent prefix matching (``--num-ped`` is not ``--num-pedestrians``): ``allow_abbrev=False``.
* A bad option or value is one line -- ``prog: error: ...`` and where to read the options --, not
  the whole usage text and never a traceback: world options are validated here, and scripts turn
  the errors of building a controller into :meth:`CrowdArgumentParser.error` as well.
"""

from __future__ import annotations

import argparse
import math
from typing import Any, NoReturn

from marl_crowd.config import add_world_arguments, world_config, world_kwargs_from_args
from marl_crowd.devices import check_device
from marl_crowd.threads import add_threads_argument, apply_threads_argument

#: Errors a user's input raises while a script sets up (as opposed to bugs, which keep their traceback).
USER_ERRORS = (ValueError, TypeError, FileNotFoundError, FileExistsError, PermissionError)


class CrowdArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with ``allow_abbrev=False``, one-line errors and, with
    ``threads``, the ``--threads`` option applied when the command line is parsed."""

    def __init__(self, description: str | None = None, threads: bool = True, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(description=description, **kwargs)
        self.threads = threads
        if threads:
            add_threads_argument(self)

    def parse_args(self, args: Any = None, namespace: Any = None) -> argparse.Namespace:  # type: ignore[override]
        parsed = super().parse_args(args, namespace)
        if self.threads:
            apply_threads_argument(parsed)
        return parsed

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n(see {self.prog} --help for the options)\n")


def make_parser(description: str | None, world_options: bool = True, threads: bool = True) -> CrowdArgumentParser:
    """A script's parser; with ``world_options`` one ``--flat-name`` option per world option, with
    ``threads`` the ``--threads`` option."""
    parser = CrowdArgumentParser(description, threads=threads)
    if world_options:
        add_world_arguments(parser)
    return parser


def world_options(
    parser: argparse.ArgumentParser,
    args: argparse.Namespace,
    preset: str | None = None,
    base: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The flat world options set on the command line over ``base`` (e.g. what a policy file
    needs), checked now: a bad value is a parser error naming the option."""
    options = {**(base or {}), **world_kwargs_from_args(args)}
    try:
        world_config(preset=preset, **options)
    except USER_ERRORS as error:
        parser.error(str(error))
    return options


def positive_int(text: str) -> int:
    """argparse ``type`` of a size or a count: an integer >= 1, else the option's one-line error."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse ``type`` of a duration: a finite number > 0, else the option's one-line error."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def available_device(text: str) -> str:
    """argparse ``type`` of ``--device``: the name as given, once this machine is known to have it."""
    try:
        check_device(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None
    return text
