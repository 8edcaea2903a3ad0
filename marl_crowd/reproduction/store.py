"""Where the reproduction keeps what it made: one JSON per finished cell and the shipped policies.

Layout under a root (``docs/reproduction`` for the ``full`` budget, ``runs/reproduction/<budget>``
otherwise, so a trial never touches the committed results)::

    cells/train/<method>_<robot_model>_s<seed>.json     what the run was, its wall time and curve
    cells/eval/<row>_<robot_model>[_s<seed>]_<case>.json  the evaluation's per-run and summary metrics
    cells/select/<row>_<robot_model>_s<seed>.json       a run's checkpoint scores, the chosen one's evaluation
    policies/<method>_<robot_model>_s<seed>.pt           the trained policy (train cells)
    policies/selected/<method>_<robot_model>_s<seed>.pt  the run's checkpoint chosen on the validation seeds

:class:`ResultStore` is the one writer of these files and their reader. A cell counts as done when
its JSON exists and records the same ``spec`` (what would be run now); a JSON with another spec is
*stale* and is never replaced unless the user asks (``redo``).
"""

from __future__ import annotations

import json
import os
from typing import Any

from marl_crowd.locks import FileLock
from marl_crowd.policies.files import write_json_file, write_text_file
from marl_crowd.reproduction.experiment import Cell

STATUSES = ("done", "todo", "stale", "failed", "blocked", "unavailable")


class ResultStore:
    """Cell results and shipped policies under ``root``."""

    def __init__(self, root: str) -> None:
        self.root = root
        self._claims: dict[str, FileLock] = {}  # cell id -> the lock this process holds on it

    def cell_path(self, cell: Cell) -> str:
        return os.path.join(self.root, "cells", cell.id + ".json")

    def policy_path(self, cell: Cell) -> str:
        """The shipped policy of a train cell (``policies/<method>_<robot_model>_s<seed>.pt``) or of a
        select cell (``policies/selected/...``)."""
        return os.path.join(self.root, "policies", *(["selected"] if cell.kind == "select" else []), cell.policy_name)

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
        return saved.get("spec") == jsonable(spec)

    def current(self, cell: Cell, spec: dict[str, Any]) -> dict[str, Any] | None:
        """``cell``'s saved result when it records ``spec``, else None (none, or a stale one)."""
        saved = self.read(cell)
        return saved if saved is not None and saved.get("spec") == jsonable(spec) else None

    def write(self, cell: Cell, spec: dict[str, Any], result: dict[str, Any], overwrite: bool = False) -> str:
        """Save ``result`` of ``cell`` with its ``spec``, atomically; an existing file is kept
        unless ``overwrite``. A failure recorded for the cell is removed: the result supersedes it."""
        path = self.cell_path(cell)
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} exists; pass --redo to replace it")
        os.makedirs(os.path.dirname(path), exist_ok=True)
        # NaN stays a bare token here (unlike metrics.json): the committed cells hold it, and their
        # readers (report.aggregate, the re-evaluation test) take an undefined metric as a float NaN
        write_text_file(json.dumps({"cell": cell.id, "spec": jsonable(spec), **result}, indent=1, allow_nan=True), path)
        if os.path.exists(self.failure_path(cell)):
            os.remove(self.failure_path(cell))
        return path

    def failure_path(self, cell: Cell) -> str:
        return self.cell_path(cell)[: -len(".json")] + ".failed.json"

    def write_failure(self, cell: Cell, spec: dict[str, Any], error: str) -> None:
        """Record that ``cell`` failed with ``spec`` (e.g. a world whose agents cannot be placed),
        so that the sweep does not retry it until its spec changes or the user asks (``redo``)."""
        os.makedirs(os.path.dirname(self.failure_path(cell)), exist_ok=True)
        write_json_file({"cell": cell.id, "spec": jsonable(spec), "error": error}, self.failure_path(cell), indent=1)

    def failure(self, cell: Cell, spec: dict[str, Any]) -> str | None:
        """The error ``cell`` failed with under ``spec``, or None."""
        path = self.failure_path(cell)
        if not os.path.isfile(path):
            return None
        with open(path) as f:
            saved = json.load(f)
        return saved["error"] if saved.get("spec") == jsonable(spec) else None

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
        """Mark ``cell`` as being run by this process (``cells/<id>.lock``, a :class:`FileLock`
        holding its pid), so that two sweeps started side by side split the cells; False when a
        live process holds it. A lock left by a process that died is taken over."""
        path = self.cell_path(cell)[: -len(".json")] + ".lock"
        os.makedirs(os.path.dirname(path), exist_ok=True)
        lock = FileLock(path)
        if lock.acquire() is not None:
            return False
        self._claims[cell.id] = lock
        return True

    def release(self, cell: Cell) -> None:
        """Drop this process's claim on ``cell``."""
        lock = self._claims.pop(cell.id, None)
        if lock is not None:
            lock.release()

    def results(self, kind: str = "eval") -> dict[str, dict[str, Any]]:
        """Every saved result of ``kind`` (a cell kind: ``"eval"``, ``"train"``, ...), by cell id."""
        folder = os.path.join(self.root, "cells", kind)
        found = {}
        if os.path.isdir(folder):
            for name in sorted(os.listdir(folder)):
                if name.endswith(".json") and not name.endswith(".failed.json"):
                    with open(os.path.join(folder, name)) as f:
                        data = json.load(f)
                    found[data["cell"]] = data
        return found


def jsonable(value: Any) -> Any:
    """``value`` as a JSON round trip gives it back (tuples become lists), so that settings compare equal."""
    return json.loads(json.dumps(value))
