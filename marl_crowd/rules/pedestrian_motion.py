"""Rule: the pedestrians move at their executed velocities over dt; their heading is the direction of
motion, kept while they stand (speed <= 1e-6 m/s)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import torch

from marl_crowd.rules.numerics import MOVING, float32s, norm
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


@numba.njit(cache=True)
def pedestrian_motion_kernel(positions, headings, velocities, dt, out_positions, out_headings):
    """The pedestrians' rows (R:) of ``out_positions`` (B, N, 2) and ``out_headings`` (B, N) from their
    executed ``velocities`` (B, P, 2) m/s and the state's ``positions`` (B, N, 2), ``headings`` (B, N)."""
    B, P = velocities.shape[0], velocities.shape[1]
    R = positions.shape[1] - P
    for w in range(B):
        for p in range(P):
            i = R + p
            ex, ey = velocities[w, p, 0], velocities[w, p, 1]
            out_positions[w, i, 0] = positions[w, i, 0] + dt * ex
            out_positions[w, i, 1] = positions[w, i, 1] + dt * ey
            out_headings[w, i] = math.atan2(ey, ex) if norm(ex, ey) > MOVING else headings[w, i]


class PedestrianMotion(Rule):
    """The pedestrians move at their executed velocities."""

    name = "pedestrian_motion"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        R, executed = world.num_robots, step.ped_velocities
        step.ped_positions = world.positions[:, R:] + world.config.dt * executed
        moving = executed.norm(dim=-1) > 1e-6
        step.ped_headings = torch.where(moving, torch.atan2(executed[..., 1], executed[..., 0]), world.headings[:, R:])

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes the pedestrians' rows of ``step.positions``, ``step.headings`` (and of ``step.velocities``:
        the executed ones)."""
        dt, R = float32s(world.config.dt)[0], world.num_robots

        def run(world: CrowdWorld, step: Step) -> None:
            state = step.state
            step.velocities[:, R:] = step.ped_velocities
            pedestrian_motion_kernel(
                state.positions, state.headings, step.ped_velocities, dt, step.positions, step.headings
            )

        return run


PEDESTRIAN_MOTION = PedestrianMotion()
