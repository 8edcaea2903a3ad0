"""Where the reproduction keeps what it made: one JSON per finished cell and the shipped policies.

Layout under a root (``docs/reproduction`` for the ``full`` budget, ``runs/reproduction/<budget>``
otherwise, so a trial never touches the committed results)::

    cells/train/<method>_<robot_model>_s<seed>.json     what the run was, its wall time and curve
    cells/eval/<row>_<robot_model>[_s<seed>]_<case>.json  the evaluation's per-run and summary metrics
    policies/<method>_<robot_model>_s<seed>.pt           the trained policy (train cells)

:class:`ResultStore` is the one writer of these files and their reader. A cell counts as done when
its JSON exists and records the same ``spec`` (what would be run now); a JSON with another spec is
*stale* and is never replaced unless the user asks (``redo``).
"""

from __future__ import annotations

import json
import os
import tempfile
from typing import Any

from marl_crowd.reproduction.experiment import Cell

STATUSES = ("done", "todo", "stale", "failed", "blocked", "unavailable")


class ResultStore:
    """Cell results and shipped policies under ``root``."""

    def __init__(self, root: str) -> None:
        self.root = root

    def cell_path(self, cell: Cell) -> str:
        return os.path.join(self.root, "cells", cell.id + ".json")

    def policy_path(self, cell: Cell) -> str:
        """The shipped policy of a train cell (``policies/<method>_<robot_model>_s<seed>.pt``)."""
        return os.path.join(self.root, "policies", cell.policy_name)

    def read(self, cell: Cell) -> dict[str, Any] | None:
        """The saved result of ``cell``, or None if it has none."""
        path = self.cell_path(cell)
        if not os.path.isfile(path):
            return None
        with open(path) as f:
            try:
                return json.load(f)
            except json.JSONDecodeError as error:
                raise ValueError(f"{path} is not valid JSON ({error}); delete it to redo the cell") from error

    def is_current(self, cell: Cell, spec: dict[str, Any]) -> bool | None:
        """True when ``cell``'s result records ``spec``, False when it records another (stale),
        None when there is no result."""
        saved = self.read(cell)
        if saved is None:
            return None
        return saved.get("spec") == _jsonable(spec)

    def current(self, cell: Cell, spec: dict[str, Any]) -> dict[str, Any] | None:
        """``cell``'s saved result when it records ``spec``, else None (none, or a stale one)."""
        saved = self.read(cell)
        return saved if saved is not None and saved.get("spec") == _jsonable(spec) else None

    def write(self, cell: Cell, spec: dict[str, Any], result: dict[str, Any], overwrite: bool = False) -> str:
        """Save ``result`` of ``cell`` with its ``spec``, atomically; an existing file is kept
        unless ``overwrite``. A failure recorded for the cell is removed: the result supersedes it."""
        path = self.cell_path(cell)
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} exists; pass --redo to replace it")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump({"cell": cell.id, "spec": _jsonable(spec), **result}, f, indent=1, allow_nan=True)
        os.replace(tmp, path)
        if os.path.exists(self.failure_path(cell)):
            os.remove(self.failure_path(cell))
        return path

    def failure_path(self, cell: Cell) -> str:
        return self.cell_path(cell)[: -len(".json")] + ".failed.json"

    def write_failure(self, cell: Cell, spec: dict[str, Any], error: str) -> None:
        """Record that ``cell`` failed with ``spec`` (e.g. a world whose agents cannot be placed),
        so that the sweep does not retry it until its spec changes or the user asks (``redo``)."""
        os.makedirs(os.path.dirname(self.failure_path(cell)), exist_ok=True)
        with open(self.failure_path(cell), "w") as f:
            json.dump({"cell": cell.id, "spec": _jsonable(spec), "error": error}, f, indent=1)

    def failure(self, cell: Cell, spec: dict[str, Any]) -> str | None:
        """The error ``cell`` failed with under ``spec``, or None."""
        path = self.failure_path(cell)
        if not os.path.isfile(path):
            return None
        with open(path) as f:
            saved = json.load(f)
        return saved["error"] if saved.get("spec") == _jsonable(spec) else None

    def failures(self) -> dict[str, str]:
        """Every recorded failure: cell id -> error."""
        found = {}
        for folder, _, names in os.walk(os.path.join(self.root, "cells")):
            for name in sorted(names):
                if name.endswith(".failed.json"):
                    with open(os.path.join(folder, name)) as f:
                        data = json.load(f)
                    found[data["cell"]] = data["error"]
        return found

    def claim(self, cell: Cell) -> bool:
        """Mark ``cell`` as being run by this process (``cells/<id>.lock`` holding its pid), so
        that two sweeps started side by side split the cells; False when a live process holds it.
        A lock left by a process that died is taken over."""
        path = self.cell_path(cell)[: -len(".json")] + ".lock"
        os.makedirs(os.path.dirname(path), exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                if _alive(path):
                    return False
                os.remove(path)  # its process is gone
                continue
            with os.fdopen(fd, "w") as f:
                f.write(str(os.getpid()))
            return True
        return False

    def release(self, cell: Cell) -> None:
        """Drop this process's claim on ``cell``."""
        path = self.cell_path(cell)[: -len(".json")] + ".lock"
        if os.path.isfile(path):
            os.remove(path)

    def results(self, kind: str = "eval") -> dict[str, dict[str, Any]]:
        """Every saved result of ``kind`` (``"eval"`` or ``"train"``), by cell id."""
        folder = os.path.join(self.root, "cells", kind)
        found = {}
        if os.path.isdir(folder):
            for name in sorted(os.listdir(folder)):
                if name.endswith(".json") and not name.endswith(".failed.json"):
                    with open(os.path.join(folder, name)) as f:
                        data = json.load(f)
                    found[data["cell"]] = data
        return found


def _alive(lock_path: str) -> bool:
    try:
        with open(lock_path) as f:
            pid = int(f.read().strip() or 0)
        os.kill(pid, 0)
    except (OSError, ValueError):
        return False
    return pid > 0


def _jsonable(value: Any) -> Any:
    # what json would give back after a round trip (tuples become lists), so specs compare equal
    return json.loads(json.dumps(value))
