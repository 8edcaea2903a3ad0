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
import pickle
import re
import warnings
import zipfile
from collections.abc import Callable, Mapping
from typing import Any

import torch

ZIP_MAGIC = b"PK\x03\x04"  # torch.save writes a zip archive


class UnreadableFileError(ValueError):
    """A file that exists but is not a readable file of the expected kind."""


class UnsafeFileError(UnreadableFileError):
    """A file holding objects other than tensors and plain containers: not written by this code
    (which saves nothing else), and unpickling those objects could run code. Unlike a file cut
    off by a crash, nothing should quietly fall back past it."""


#: A ``keys`` type of :func:`read_torch_file`: a dict of parameter names to finite tensors.
STATE_DICT = "state dict"


def read_torch_file(
    path: str | os.PathLike,
    what: str,
    keys: tuple[str, ...] | Mapping[str, Any] = (),
    format_name: str | None = None,
    version: int | None = None,
    hint: str = "",
) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU, checked: ``what`` names the kind of file
    in messages (e.g. ``"robot policy"``). With ``keys``, ``format_name`` or ``version`` the
    content must be a dict with those keys and its ``"format"`` / ``"version"`` entries equal to
    them; ``keys`` as a mapping also gives each key's type (a type or a tuple of types, or
    :data:`STATE_DICT`: a dict of names to tensors, all finite). ``hint`` (how to make a good
    file) ends every error message.

    Only tensors and plain containers are ever unpickled (``weights_only`` is never turned off): a pickle
    can call any function while it loads, so a file holding other objects is refused before one
    of them is built.

    Raises FileNotFoundError without a file, :class:`UnreadableFileError` for a bad one.
    """
    path = os.fspath(path)
    suffix = f"; {hint}" if hint else ""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        with warnings.catch_warnings():  # e.g. a plain pickle's "Detected pickle protocol 4": the error says it all
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch.load fails with EOFError, RuntimeError, UnpicklingError, OSError, ...
        why, unsafe = _why_unreadable(path, error)
        kind = UnsafeFileError if unsafe else UnreadableFileError
        raise kind(f"{path} is not a readable {what}: {why}{suffix}") from error
    if not (keys or format_name or version is not None):
        return data
    if not isinstance(data, dict):
        raise UnreadableFileError(f"{path} is not a {what}: it holds a {type(data).__name__}, not a dict{suffix}")
    if format_name is not None and data.get("format") != format_name:
        raise UnreadableFileError(
            f"{path} is not a {what}: its format is {data.get('format')!r}, not {format_name!r}{suffix}"
        )
    if version is not None and data.get("version") != version:
        raise UnreadableFileError(
            f"{path} is a {what} of format version {data.get('version')!r}; this code reads version {version}{suffix}"
        )
    missing = [key for key in keys if key not in data]
    if missing:
        raise UnreadableFileError(f"{path} is not a readable {what}: it lacks {', '.join(map(repr, missing))}{suffix}")
    if isinstance(keys, Mapping):
        for key, kind in keys.items():
            problem = (
                state_dict_problem(data[key])
                if kind == STATE_DICT
                else None
                if isinstance(data[key], kind)
                else f"is a {type(data[key]).__name__}"
            )
            if problem:
                raise UnreadableFileError(f"{path} is not a readable {what}: its {key!r} {problem}{suffix}")
    return data


def state_dict_problem(value: Any) -> str | None:
    """Why ``value`` is not a state dict of finite tensors (``"holds NaN or inf in 'mlp.0.weight'"``),
    or None: a NaN weight would make every control NaN, found only mid-run."""
    if not isinstance(value, Mapping):
        return f"is a {type(value).__name__}, not a dict of tensors"
    for name, tensor in value.items():
        if not isinstance(tensor, torch.Tensor):
            return f"holds a {type(tensor).__name__} as {name!r}, not a tensor"
        if not bool(torch.isfinite(tensor).all()):
            return f"holds NaN or inf in {name!r}"
    return None


def load_weights(
    module: torch.nn.Module, state_dict: Mapping[str, torch.Tensor], path: str | os.PathLike, what: str
) -> None:
    """``module.load_state_dict(state_dict)``; weights that do not fit ``module`` (the architecture the
    file's own config builds) give one :class:`UnreadableFileError` naming the file and the first
    differences, instead of torch's many-line list."""
    expected = module.state_dict()
    missing = [name for name in expected if name not in state_dict]
    unexpected = [name for name in state_dict if name not in expected]
    shapes = [
        f"{name} {_shape(state_dict[name])} where the architecture has {_shape(tensor)}"
        for name, tensor in expected.items()
        if name in state_dict and state_dict[name].shape != tensor.shape
    ]
    problems = [
        f"{label} {_first(names)}"
        for label, names in (("missing", missing), ("unexpected", unexpected), ("of another shape:", shapes))
        if names
    ]
    if problems:
        raise UnreadableFileError(
            f"{os.fspath(path)} is not a readable {what}: its weights do not fit the "
            f"architecture its config describes ({'; '.join(problems)})"
        )
    module.load_state_dict(state_dict)


def _shape(tensor: torch.Tensor) -> str:
    return "x".join(map(str, tensor.shape)) or "scalar"


def _first(names: list[str], shown: int = 3) -> str:
    more = f" and {len(names) - shown} more" if len(names) > shown else ""
    return ", ".join(names[:shown]) + more


def _why_unreadable(path: str, error: Exception) -> tuple[str, bool]:
    """What is wrong with the file ``torch.load`` failed on, and whether it holds foreign objects."""
    if os.path.getsize(path) == 0:
        return "the file is empty", False
    with open(path, "rb") as f:
        head = f.read(len(ZIP_MAGIC))
    if head == ZIP_MAGIC and not zipfile.is_zipfile(path):
        return "the file is truncated (cut off while it was written?)", False
    refused = isinstance(error, pickle.UnpicklingError) and "weights only" in str(error).lower()
    found = re.search(r"GLOBAL ([\w.]+)", str(error)) if refused else None
    if head != ZIP_MAGIC and not found:
        return "it is not a file written by torch.save", False
    if refused:  # the safe unpickler stopped at something that is no tensor or plain container
        return (
            "it holds objects other than tensors and plain containers"
            f"{f' ({found.group(1)})' if found else ''}, which could run code when loaded, so it is not read"
        ), True
    return f"torch.load failed ({type(error).__name__}: {error})", False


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
