"""Recorded crowd trajectories as predictor data: samples, turning pedestrians, displacement errors.

A :class:`Trajectories` holds T consecutive states of a world batch (``scripts/train_predictor.py``
records them); :meth:`Trajectories.samples` cuts them into one sample per pedestrian and start
step t < T - H: the predictor's inputs at t and the positions at t + 1..t + H.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from marl_crowd.policies.prediction.inputs import inputs_from_state
from marl_crowd.policies.prediction.learned import PredictorSpec


@dataclass
class PredictorSamples:
    """S samples: inputs ``own`` (S, 5) and ``neighbours`` (S, M, 6); ``targets`` (S, H, 2) m, the
    true positions; ``turn`` (S,) rad, how far the pedestrian's nominal (noise-free) velocity turns
    over the horizon."""

    own: Tensor
    neighbours: Tensor
    targets: Tensor
    turn: Tensor

    def __len__(self) -> int:
        return self.own.shape[0]

    def subset(self, keep: Tensor) -> PredictorSamples:
        """The samples where ``keep`` (S,) bool."""
        return PredictorSamples(self.own[keep], self.neighbours[keep], self.targets[keep], self.turn[keep])


@dataclass
class Trajectories:
    """T recorded states of B worlds of N agents (robots first, then P pedestrians).

    positions, velocities (T, B, N, 2) m, m/s; nominal (T, B, P, 2) m/s: the pedestrians' model
    velocities before the motion noise; radii (B, N) m; present (T, B, N) bool; dt s per step.
    """

    positions: Tensor
    velocities: Tensor
    nominal: Tensor
    radii: Tensor
    present: Tensor
    num_robots: int
    dt: float

    def samples(self, spec: PredictorSpec) -> PredictorSamples:
        """One sample per pedestrian and start step (flattened in (t, b, p) order)."""
        T, H, R = self.positions.shape[0], spec.horizon, self.num_robots
        if T <= H:
            raise ValueError(f"{T} recorded steps give no sample of horizon {H}; record more than {H}")
        if abs(self.dt - spec.dt) > 1e-9:
            raise ValueError(f"the trajectories step {self.dt} s, the predictor {spec.dt} s")
        own, neighbours, targets, turn = [], [], [], []
        for t in range(T - H):  # one step at a time: (B, P, N) candidate tensors, not (T, B, P, N)
            o, n = inputs_from_state(
                self.positions[t],
                self.velocities[t],
                self.radii,
                self.present[t],
                R,
                spec.num_neighbors,
                spec.sensing_radius,
                spec.see_robots,
            )
            own.append(o.flatten(0, 1))
            neighbours.append(n.flatten(0, 1))
            targets.append(self.positions[t + 1 : t + 1 + H, :, R:].permute(1, 2, 0, 3).flatten(0, 1))
            turn.append(angle_between(self.nominal[t], self.nominal[t + H - 1]).flatten())
        return PredictorSamples(torch.cat(own), torch.cat(neighbours), torch.cat(targets), torch.cat(turn))


def angle_between(a: Tensor, b: Tensor) -> Tensor:
    """(...) rad in [0, pi] between the 2-D vectors a and b (..., 2); 0 where either is zero."""
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = (a * b).sum(-1)
    return torch.atan2(cross, dot).abs()


def displacement_error(predicted: Tensor, targets: Tensor) -> Tensor:
    """(S,) average displacement error (m): the mean over the H steps of ||predicted - target||,
    both (S, H, 2) m."""
    return (predicted - targets).norm(dim=-1).mean(-1)
