"""Reading and writing the project's torch files (checkpoints, policies, learned pedestrians).

A file cut off by a crash or a Ctrl-C, an empty one or one of another kind gives one
:class:`UnreadableFileError` naming the file and what is wrong with it, instead of whatever
``torch.load`` raises deep inside (``EOFError: Ran out of input``). Files are written atomically,
so an interrupted write leaves the previous file, never a truncated one.
"""

from __future__ import annotations

import errno
import json
import math
import os
import zipfile
from collections.abc import Callable, Mapping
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
    """``torch.save(data, path)`` atomically (see :func:`write_atomically`)."""
    write_atomically(path, lambda temporary: torch.save(data, temporary))


def write_text_file(text: str, path: str | os.PathLike) -> None:
    """Write ``text`` to ``path`` (UTF-8) atomically (see :func:`write_atomically`)."""
    write_atomically(path, lambda temporary: _write_text(text, temporary))


def _write_text(text: str, path: str) -> None:
    with open(path, "w", encoding="utf-8", newline="") as f:
        f.write(text)


def write_text_files(texts: Mapping[str | os.PathLike, str]) -> None:
    """Write every ``path: text`` of ``texts`` (UTF-8), all or none (a set of result files that
    belong together): every temporary is written before the first rename, and a failure (a full
    disk, a Ctrl-C) removes the temporaries and the files this call already put in place. Errors
    as :func:`write_atomically`'s, naming the file that could not be written."""
    staged: list[tuple[str, str]] = []
    placed: list[str] = []
    try:
        for path, text in texts.items():
            staged.append((temporary_path(path), os.fspath(path)))
            try:
                _write_text(text, staged[-1][0])
            except BaseException as error:
                failure = _write_failure(staged[-1][1], error)
                if failure is error:
                    raise
                raise failure from error
        for temporary, path in staged:
            os.replace(temporary, path)
            placed.append(path)
    except BaseException:
        for path in [temporary for temporary, _ in staged] + placed:
            if os.path.exists(path):
                os.remove(path)
        raise


def json_text(data: Any, indent: int | None = 2) -> str:
    """``data`` as strict JSON text (NaN and ±inf as ``null``, which every JSON reader takes), newline-terminated."""
    return json.dumps(strict_json(data), indent=indent, allow_nan=False) + "\n"


def write_json_file(data: Any, path: str | os.PathLike, indent: int | None = 2) -> None:
    """``data`` as strict JSON (:func:`json_text`), atomically."""
    write_text_file(json_text(data, indent), path)


def strict_json(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None, containers rebuilt (tuples as lists)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: strict_json(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [strict_json(item) for item in value]
    return value


def temporary_path(path: str | os.PathLike) -> str:
    """The temporary file :func:`write_atomically` writes ``path`` through: ``<path>.tmp<pid>``."""
    return f"{os.fspath(path)}.tmp{os.getpid()}"


def write_atomically(path: str | os.PathLike, write: Callable[[str], None]) -> None:
    """``write(temporary)`` then rename the temporary over ``path``: the temporary lies in the same
    directory (so that ``os.replace`` is a rename on one file system), and an interrupted or failed
    write (a second Ctrl-C, a full disk) leaves ``path`` as it was and no temporary behind.

    A write that fails on the OS's side (full or read-only disk, no permission) raises
    :class:`OSError` whose message names ``path`` and the OS's reason."""
    path = os.fspath(path)
    temporary = temporary_path(path)
    try:
        write(temporary)
        os.replace(temporary, path)
    except BaseException as error:  # KeyboardInterrupt included: leave no half-written temporary behind
        if os.path.exists(temporary):
            os.remove(temporary)
        failure = _write_failure(path, error)
        if failure is error:
            raise
        raise failure from error


def _write_failure(path: str, error: BaseException) -> BaseException:
    """The one-line OSError naming ``path`` that a failed write of it raises, or ``error`` itself
    when it is not the OS refusing the write (a Ctrl-C, a bug)."""
    if isinstance(error, OSError) and error.errno:
        return _write_error(path, os.strerror(error.errno), error.errno)
    if isinstance(error, RuntimeError) and _is_write_failure(error):
        return _write_error(path, *_disk_reason(os.path.dirname(path) or "."))
    return error


def _write_error(path: str, reason: str, number: int | None) -> OSError:
    """An OSError whose message is one line (no ``[Errno N]`` prefix) and whose ``errno`` is the OS's."""
    error = OSError(f"could not write {path}: {reason}")
    error.errno = number
    return error


def _is_write_failure(error: BaseException | None) -> bool:
    """torch.save's C++ writer reports a full or read-only disk as a RuntimeError
    (``basic_ios::clear: iostream error``, ``PytorchStreamWriter failed writing file``)."""
    while error is not None:  # the first failure may hide behind the zip writer's own on closing
        if any(sign in str(error) for sign in ("iostream error", "failed writing", "file write failed")):
            return True
        error = error.__context__
    return False


def _disk_reason(folder: str) -> tuple[str, int | None]:
    """The OS's reason (message, errno) a write into ``folder`` fails, as far as it can be told after the fact."""
    if not os.path.isdir(folder):
        return os.strerror(errno.ENOENT), errno.ENOENT
    stats = os.statvfs(folder)
    if stats.f_flag & os.ST_RDONLY:
        return os.strerror(errno.EROFS), errno.EROFS
    if not os.access(folder, os.W_OK):
        return os.strerror(errno.EACCES), errno.EACCES
    if stats.f_bavail * stats.f_frsize < 1 << 20:
        return os.strerror(errno.ENOSPC), errno.ENOSPC
    return "the write failed (is the disk full or read-only?)", None
