"""Per-episode records and the paper's five metrics (§V-A), plus timeout rate.

Units, the same in every table, log and file of the framework: rates in percent (0-100), times in
seconds, distances in metres, returns unitless.

The world emits, at every step, the records of the robot episodes that ended in that step
(:class:`EpisodeRecords`, batched tensors); :class:`EpisodeLog` collects them on the CPU and
:func:`summarize` turns them into SR, CR, timeout rate, average discounted return, trajectory
time and minimum distance (the last two over successful episodes only, as in the paper).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from torch import Tensor


@dataclass
class EpisodeRecords:
    """Episodes that ended in one step; each field (E,) for E ended robot episodes."""

    world: Tensor
    robot: Tensor
    success: Tensor
    collision: Tensor
    timeout: Tensor
    discounted_return: Tensor
    time: Tensor
    min_clearance: Tensor

    def __len__(self) -> int:
        return self.world.numel()

    def to(self, device: str | torch.device) -> "EpisodeRecords":
        return EpisodeRecords(**{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    @staticmethod
    def cat(records: list["EpisodeRecords"]) -> "EpisodeRecords":
        return EpisodeRecords(
            **{f.name: torch.cat([getattr(r, f.name) for r in records]) for f in fields(EpisodeRecords)}
        )


class EpisodeLog:
    """Accumulates :class:`EpisodeRecords` (on the CPU) across steps."""

    def __init__(self) -> None:
        self._records: list[EpisodeRecords] = []

    def add(self, records: EpisodeRecords) -> None:
        if len(records):
            self._records.append(records.to("cpu"))

    def __len__(self) -> int:
        return sum(len(r) for r in self._records)

    def records(self) -> EpisodeRecords:
        if not self._records:
            raise ValueError("no episode has ended yet")
        return EpisodeRecords.cat(self._records)


def summarize(records: EpisodeRecords) -> dict[str, float]:
    """The paper's metrics over a set of episodes.

    Returns a dict with ``episodes``, ``success_rate``, ``collision_rate``, ``timeout_rate`` (in
    percent, as every rate of the framework), ``avg_return`` (mean discounted return over all
    episodes), ``traj_time`` (s) and ``min_dist`` (m), the last two averaged over successful
    episodes (NaN when none succeeded).
    """
    n = len(records)
    if n == 0:
        raise ValueError("summarize needs at least one episode")
    success = records.success
    m_s = int(success.sum())
    mean_over_success = lambda x: float(x[success].double().mean()) if m_s else math.nan  # noqa: E731
    return {
        "episodes": n,
        "success_rate": 100.0 * m_s / n,
        "collision_rate": 100.0 * float(records.collision.double().mean()),
        "timeout_rate": 100.0 * float(records.timeout.double().mean()),
        "avg_return": float(records.discounted_return.double().mean()),
        "traj_time": mean_over_success(records.time),
        "min_dist": mean_over_success(records.min_clearance),
    }
