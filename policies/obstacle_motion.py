"""The safety layer's motion model of each observed obstacle: the constant-velocity GMM
(:func:`marl_crowd.safety.gmm.constant_velocity_gmm`), a pedestrian's or another robot's by the kind of the
observation slot the obstacle sits in (:attr:`~marl_crowd.policies.observation.RobotObservation.robot_slots`),
and the safety filter applied to an observation with it (:func:`filter_observation`).

Another robot's rows come two ways (``robot_rows``, :data:`ROBOT_ROWS`):

* ``"predicted"``: like a pedestrian's, around its observed velocity (with the robots' GMM). Two
  robots that both do this each answer the other's last velocity, which the other has just
  changed: head-on they brake and advance in turn with a growing swing until they collide.
* ``"reciprocal"``: each robot takes half of the pair's barrier, the other robot's velocity left
  out -- ``2 (p - p_o) . u >= -(alpha / 2) h`` with ``p_o`` still -- so that the two halves add up
  to the pair's condition ``dh/dt >= -alpha h`` whatever the other does within its own half
  (the decentralised reciprocal barrier of Wang, Ames & Egerstedt, "Safety barrier certificates
  for collisions-free multirobot systems", IEEE T-RO 2017). It holds only between robots that all
  use it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from marl_crowd.policies.observation import RobotObservation
from marl_crowd.safety import CVaRBarrierFilter
from marl_crowd.safety.filter import FilterInfo
from marl_crowd.safety.gmm import PAPER_GMM_STDS, GaussianMixture, constant_velocity_gmm

#: A 3-mode constant-velocity GMM: (weights, isotropic stds m/s, lateral_ratio).
GMMParameters = tuple[Sequence[float], Sequence[float], float]

#: Factor on the pedestrian GMM's stds that gives the default GMM of another robot's velocity: a
#: robot executes its control exactly (no motion noise) and changes it smoothly, so it is more
#: predictable than a pedestrian. The default robot GMM is the paper's pedestrian GMM (same
#: weights and lateral modes) with these stds.
ROBOT_GMM_STD_SCALE = 0.5
ROBOT_GMM_STDS: tuple[float, ...] = tuple(ROBOT_GMM_STD_SCALE * s for s in PAPER_GMM_STDS)


#: How a safety layer builds its rows for the other robots (the module docstring).
ROBOT_ROWS = ("predicted", "reciprocal")


def obstacle_gmm(
    parts: RobotObservation, pedestrian: GMMParameters, robot: GMMParameters, robot_rows: str = "predicted"
) -> GaussianMixture:
    """The GMM (N, K, 3 modes) of every obstacle slot of ``parts``: ``robot``'s in the robot slots,
    ``pedestrian``'s in the others (all of them when the layout keeps no robot slots); with
    ``robot_rows="reciprocal"`` the robot slots' around a standing robot (the module docstring)."""
    slots = parts.robot_slots
    if slots.start == slots.stop:
        return constant_velocity_gmm(parts.obstacle_vel, *pedestrian)
    people = constant_velocity_gmm(parts.obstacle_vel[:, : slots.start], *pedestrian)
    velocity = parts.obstacle_vel[:, slots]
    robots = constant_velocity_gmm(torch.zeros_like(velocity) if robot_rows == "reciprocal" else velocity, *robot)
    return GaussianMixture(
        **{
            name: torch.cat([getattr(people, name), getattr(robots, name)], dim=1)
            for name in ("weights", "means", "stds")
        }
    )


def slot_alpha(parts: RobotObservation, alpha: float, robot_rows: str) -> Tensor | None:
    """(N, K) 1/s class-K gain of each obstacle slot: ``alpha`` but half of it in the robot slots with
    ``robot_rows="reciprocal"`` (each robot its half of the pair's barrier); None (``alpha`` for
    every slot) otherwise."""
    if robot_rows not in ROBOT_ROWS:
        raise ValueError(f"robot_rows must be one of {ROBOT_ROWS}, got {robot_rows!r}")
    slots = parts.robot_slots
    if robot_rows == "predicted" or slots.start == slots.stop:
        return None
    gains = torch.full(
        parts.obstacle_mask.shape, float(alpha), dtype=parts.obstacle_pos.dtype, device=parts.obstacle_pos.device
    )
    gains[:, slots] = alpha / 2
    return gains


def filter_observation(
    layer: CVaRBarrierFilter,
    parts: RobotObservation,
    gmm: GaussianMixture,
    u_nom: Tensor,
    beta: Tensor | None = None,
    delta_r: Tensor | None = None,
    alpha: Tensor | None = None,
) -> tuple[Tensor, FilterInfo]:
    """``layer`` on what ``parts`` observed: its obstacle slots with ``gmm`` (their prediction,
    :func:`obstacle_gmm`) and its segment points, if any, for ``u_nom (N, 2)`` and the optional
    ``beta``, ``delta_r`` and ``alpha (N, K)``. Returns ``u_safe (N, 2)`` and the ``FilterInfo``."""
    return layer(
        parts.state,
        parts.obstacle_pos,
        parts.obstacle_radius,
        parts.obstacle_mask,
        gmm,
        u_nom,
        beta,
        delta_r,
        alpha,
        parts.segment_points,
        parts.segment_mask,
    )
