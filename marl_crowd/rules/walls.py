"""Rule: positions are clamped per axis to +/- ``world.wall_half_extent`` after the move (velocities stay
as executed); no walls when it is None."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba

from marl_crowd.rules.numerics import float32s
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


@numba.njit(cache=True)
def clamp_kernel(positions, wall):
    """``positions`` (B, N, 2) m clamped in place to [-wall, wall] (float32), as torch's ``clamp``."""
    flat = positions.reshape(-1)
    for k in range(flat.shape[0]):
        flat[k] = min(max(flat[k], -wall), wall)


class Walls(Rule):
    """Positions clamped to the walls."""

    name = "walls"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        wall = world.wall_half_extent
        if wall is not None:
            world.positions = world.positions.clamp(-wall, wall)

    def fused(self, world: CrowdWorld) -> FusedRule | None:
        if world.wall_half_extent is None:
            return None
        wall = float32s(world.wall_half_extent)[0]

        def run(world: CrowdWorld, step: Step) -> None:
            clamp_kernel(step.state.positions, wall)

        return run


WALLS = Walls()
