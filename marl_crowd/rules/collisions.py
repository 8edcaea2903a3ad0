"""Rule: each robot's clearance to the other present agents and to the static segments, and its
collisions with robots, with pedestrians (a present robot's disc touching or overlapping another present
agent's) and with the static geometry (its disc touching a segment before the walls pushed it out,
``step.static_gap`` of :mod:`marl_crowd.rules.walls`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import torch

from marl_crowd.rules.numerics import INF, distance, robot_distances
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


@numba.njit(cache=True)
def collisions_kernel(positions, radii, present, distances, clearance, hit_robot, hit_pedestrian):
    """``clearance`` (B, R) m from each robot's disc to the nearest other present agent's (inf: none),
    ``hit_robot``, ``hit_pedestrian`` (B, R) bool for the present robots; ``distances`` as
    :func:`~marl_crowd.rules.numerics.distance` takes them."""
    B, N = present.shape
    R = clearance.shape[1]
    for w in range(B):
        for i in range(R):
            to_robots, to_pedestrians = INF, INF
            for j in range(N):
                if j == i or not present[w, j]:
                    continue
                gap = distance(positions, distances, w, i, j) - radii[w, i] - radii[w, j]
                if j < R:
                    to_robots = min(to_robots, gap)
                else:
                    to_pedestrians = min(to_pedestrians, gap)
            clearance[w, i] = min(to_robots, to_pedestrians)
            hit_robot[w, i] = present[w, i] and to_robots <= 0
            hit_pedestrian[w, i] = present[w, i] and to_pedestrians <= 0


class Collisions(Rule):
    """The robots' clearances and collisions with robots and with pedestrians."""

    name = "collisions"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        step.clearance, to_robots, to_pedestrians = world.robot_clearances()
        step.hit_robot, step.hit_pedestrian = step.active & (to_robots <= 0), step.active & (to_pedestrians <= 0)
        step.collided = step.hit_robot | step.hit_pedestrian
        if world.num_segments:
            step.hit_static = step.active & (step.static_gap <= 0)
            step.clearance = torch.minimum(step.clearance, step.static_gap)
            step.collided = step.collided | step.hit_static
        else:
            step.hit_static = torch.zeros_like(step.hit_robot)
        if world.external_pedestrians:  # their gaps before the ended robots leave
            step.ped_gaps = world.external_pedestrian_gaps()

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes ``step.clearance``, ``hit_robot``, ``hit_pedestrian``, ``collided`` and ``step.distances``
        (the centre distances the later rules take, see :func:`~marl_crowd.rules.numerics.robot_distances`)."""
        B, R, segments = world.num_worlds, world.num_robots, world.num_segments

        def run(world: CrowdWorld, step: Step) -> None:
            state = step.state
            step.distances = robot_distances(world.positions, R)
            step.clearance = np.empty((B, R), dtype=np.float32)
            hits = np.empty((2, B, R), dtype=np.bool_)
            step.hit_robot, step.hit_pedestrian = hits[0], hits[1]
            collisions_kernel(
                state.positions,
                state.radii,
                state.present,
                step.distances,
                step.clearance,
                step.hit_robot,
                step.hit_pedestrian,
            )
            step.collided = step.hit_robot | step.hit_pedestrian
            if segments:
                step.hit_static = state.present[:, :R] & (step.static_gap <= 0)
                np.minimum(step.clearance, step.static_gap, out=step.clearance)
                step.collided |= step.hit_static
            else:
                step.hit_static = np.zeros((B, R), dtype=np.bool_)

        return run


COLLISIONS = Collisions()
