"""Reading and writing the project's torch files (checkpoints, policies, learned pedestrians).

A file cut off by a crash or a Ctrl-C, an empty one or one of another kind gives one
:class:`UnreadableFileError` naming the file and what is wrong with it, instead of whatever
``torch.load`` raises deep inside (``EOFError: Ran out of input``). Files are written atomically,
so an interrupted write leaves the previous file, never a truncated one.
"""

from __future__ import annotations

import os
import zipfile
from typing import Any

import torch

ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive


class UnreadableFileError(ValueError):
    """A file that exists but is not a readable file of the expected kind."""


def read_torch_file(path: str | os.PathLike, what: str, keys: tuple[str, ...] = (), format_name: str | None = None,
                    version: int | None = None, weights_only: bool = True, hint: str = "") -> Any:
    """``torch.load(path)`` on the CPU, checked: ``what`` names the kind of file in messages (e.g.
    ``"robot policy"``). With ``keys``, ``format_name`` or ``version`` the content must be a dict
    with those keys and its ``"format"`` / ``"version"`` entries equal to them. ``hint`` (how to
    make a good file) ends every error message.

    Raises FileNotFoundError without a file, :class:`UnreadableFileError` for a bad one.
    """
    path = os.fspath(path)
    suffix = f"; {hint}" if hint else ""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=weights_only)
    except Exception as error:  # torch.load fails with EOFError, RuntimeError, UnpicklingError, OSError, ...
        raise UnreadableFileError(f"{path} is not a readable {what}: {_why_unreadable(path, error)}{suffix}") from error
    if not (keys or format_name or version is not None):
        return data
    if not isinstance(data, dict):
        raise UnreadableFileError(f"{path} is not a {what}: it holds a {type(data).__name__}, not a dict{suffix}")
    if format_name is not None and data.get("format") != format_name:
        raise UnreadableFileError(f"{path} is not a {what}: its format is {data.get('format')!r}, "
                                  f"not {format_name!r}{suffix}")
    if version is not None and data.get("version") != version:
        raise UnreadableFileError(f"{path} is a {what} of format version {data.get('version')!r}; this code reads "
                                  f"version {version}{suffix}")
    missing = [key for key in keys if key not in data]
    if missing:
        raise UnreadableFileError(f"{path} is not a readable {what}: it lacks {', '.join(map(repr, missing))}{suffix}")
    return data


def _why_unreadable(path: str, error: Exception) -> str:
    if os.path.getsize(path) == 0:
        return "the file is empty"
    with open(path, "rb") as f:
        head = f.read(len(ZIP_MAGIC))
    if head == ZIP_MAGIC and not zipfile.is_zipfile(path):
        return "the file is truncated (cut off while it was written?)"
    if head != ZIP_MAGIC:
        return "it is not a file written by torch.save"
    return f"torch.load failed ({type(error).__name__}: {error})"


def save_torch_file(data: Any, path: str | os.PathLike) -> None:
    """``torch.save(data, path)`` atomically: written to a temporary file in the same directory
    (so that ``os.replace`` is a rename on one file system) and then renamed over ``path``. An
    interrupted write (a second Ctrl-C) leaves ``path`` as it was."""
    path = os.fspath(path)
    temporary = f"{path}.tmp{os.getpid()}"
    try:
        torch.save(data, temporary)
        os.replace(temporary, path)
    except BaseException:  # KeyboardInterrupt included: leave no half-written temporary behind
        if os.path.exists(temporary):
            os.remove(temporary)
        raise
