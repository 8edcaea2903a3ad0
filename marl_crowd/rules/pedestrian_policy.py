"""Rule: the pedestrians' nominal velocities, from their models (the drivers) or the caller's actions.

The fused twin calls the model's own numba kernel (the batched path's compiled formula) on views of the
world's state (its static segments included); it covers one scripted sfm or orca model for the whole crowd
(:func:`fused_support`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import torch
from torch import Tensor

from marl_crowd.policies.geometry import saturate_speed, shrink_huge
from marl_crowd.policies.pedestrians import ORCA, SocialForce
from marl_crowd.policies.pedestrians import orca as orca_module
from marl_crowd.policies.pedestrians import sfm as sfm_module
from marl_crowd.policies.pedestrians.backends import use_torch
from marl_crowd.rules.numerics import F32
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld

# The batched path's SFM kernel is parallel; its serial twin (same source, same float semantics) saves
# the thread-pool launch on small batches.
_social_force_serial = numba.njit(cache=True)(sfm_module._social_force_kernel.py_func)


def pedestrian_velocities(world: CrowdWorld, pedestrian_actions: Tensor | None) -> Tensor:
    """(B, P, 2) m/s nominal velocities: each driver group's own, the external ones from
    ``pedestrian_actions`` (B, P_ext, 2), saturated at each pedestrian's preferred speed."""
    if not world.external_pedestrians and pedestrian_actions is not None:
        raise ValueError("pedestrian_actions must be None: no pedestrian is driven 'external'")
    if world.external_pedestrians and pedestrian_actions is None:
        raise ValueError("pedestrian_actions are required: some pedestrians are driven 'external'")
    state = world.crowd_state()
    nominal = torch.zeros_like(state.goals)
    for group in world.drivers:
        if group.policy is None and pedestrian_actions is not None:  # (not None: checked above)
            actions = world.check_actions("pedestrian_actions", pedestrian_actions, group.index.numel())
            speeds = world.preferred_speeds[:, world.num_robots + group.index]
            nominal[:, group.index] = saturate_speed(shrink_huge(actions), speeds)
        elif group.policy is None:
            continue
        elif len(world.drivers) == 1:
            nominal = group.policy(state)
        else:
            nominal[:, group.index] = group.policy(state)[:, group.index]
    return nominal


def fused_support(world: CrowdWorld) -> str | None:
    """Why the fused twin cannot drive ``world``'s pedestrians (None when it can)."""
    if world.external_pedestrians:
        return "external pedestrians step on the batched path"
    if len(world.drivers) != 1:  # none (no pedestrians) or a mixture
        return "the fused step drives one scripted model (sfm or orca) for the whole crowd"
    policy = world.drivers[0].policy
    if (
        type(policy) not in (SocialForce, ORCA)  # the exact models: a subclass may compute otherwise
        or not isinstance(policy, (SocialForce, ORCA))  # (what the type checker narrows on)
    ):
        return "the fused step drives one scripted model (sfm or orca) for the whole crowd"
    if use_torch(policy.config.backend, world.device):
        return "the pedestrian model is configured for its torch backend"
    return None


class PedestrianPolicy(Rule):
    """The pedestrians' nominal velocities from their drivers."""

    name = "pedestrian_policy"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        step.ped_velocities = pedestrian_velocities(world, step.pedestrian_actions)
        if world.external_pedestrians:  # where they stand before the move, for their rewards
            R = world.num_robots
            step.ped_distance_before = (world.positions[:, R:] - world.goals[:, R:]).norm(dim=-1)
            step.ped_robot_gap_before = world.external_pedestrian_gaps()[0]

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes ``step.ped_velocities`` (B, P, 2) from the model's kernel, called as the model calls it."""
        policy, R, B, dt = world.drivers[0].policy, world.num_robots, world.num_worlds, world.config.dt
        assert isinstance(policy, (SocialForce, ORCA))  # fast_step.unsupported refused the others
        first = policy.first_partner(world.crowd_state())
        radii = np.ascontiguousarray(world.radii.numpy()).copy()  # constant: the world never changes its radii
        if isinstance(policy, SocialForce):
            c = policy.config
            parallel = B >= sfm_module.PARALLEL_MIN_WORLDS
            walls = c.walls and world.num_segments > 0
            open_space = policy.kernel_segments(None, None, B)
            constants = (R, first, c.ki, c.a, c.b, c.wall_a, c.wall_b, c.wall_range, dt)

            def kernel(state, goals, speeds, out):
                segments = (state.static_segments, state.static_segment_mask) if walls else open_space
                _social_force_serial(
                    state.positions,
                    state.velocities,
                    radii,
                    state.present,
                    goals,
                    speeds,
                    *segments,
                    *constants,
                    out,
                    1,
                )

        else:
            inflated = orca_module.inflated_radii(radii, policy.config.safety_space)
            _, first, neighbor_dist, max_neighbors, horizon, share, dt = policy._arguments(world.crowd_state())
            horizons = (F32(horizon), F32(policy.config.time_horizon_obst))
            arguments = (R, first, F32(neighbor_dist), max_neighbors, *horizons, F32(share), F32(dt))
            parallel = False
            orca = orca_module.orca_kernel if B >= orca_module.PARALLEL_MIN_WORLDS else orca_module.orca_kernel_serial

            def kernel(state, goals, speeds, out):
                # the model's cache rebuilds only the worlds whose geometry changed since the last step
                obstacles = policy.obstacles(state.static_segments, state.static_segment_mask)
                orca(
                    state.positions,
                    state.velocities,
                    inflated,
                    state.present,
                    goals,
                    speeds,
                    obstacles,
                    *arguments,
                    out,
                )

        def run(world: CrowdWorld, step: Step) -> None:
            state = step.state
            goals = np.ascontiguousarray(state.goals[:, R:])
            if goals.shape[1] == 0:
                step.ped_velocities = goals * 0
            elif parallel:  # the model's own call: it sizes numba's thread pool
                model = world.drivers[0].policy
                assert isinstance(model, SocialForce)
                step.ped_velocities = model._numba(world.crowd_state()).numpy()
            else:
                speeds = np.ascontiguousarray(state.preferred_speeds[:, R:])
                step.ped_velocities = np.empty(goals.shape, dtype=np.float32)
                kernel(state, goals, speeds, step.ped_velocities)

        return run


PEDESTRIAN_POLICY = PedestrianPolicy()
