"""Rule: the robots' rewards (:mod:`marl_crowd.rewards`: the set's terms and the future-intrusion
penalty, 0 for robots already removed), and what the episode accumulates from them: the discounted
return, the discount, the minimum clearance."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numba
import numpy as np
import torch

from marl_crowd.rewards import (
    CODE_COLLISION,
    CODE_DIVISOR,
    CODE_PROGRESS_WEIGHT,
    CODE_STEP_PENALTY,
    intrusion_penalty,
    robot_reward,
)
from marl_crowd.rules.numerics import F32, float32s, norm
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld

# Indices into the twin's float32 constants.
DT, VMAX, WMAX, GOAL, COLLISION, PROGRESS, ROT, BACK, DISC_DIST, DISC_W, SCALE = range(11)
BOUND, STEP_PENALTY, DIVISOR, INTRUSION, DISCOUNT = range(11, 16)


@numba.njit(cache=True)
def _robot_reward(c, code, discomfort, unicycle, reached, collided, previous, distance, clearance, v, omega):
    """rewards.robot_reward of one robot (before the intrusion penalty and the activity mask)."""
    dt = c[DT]
    progress = c[PROGRESS] * (previous - distance)
    if code:
        progress = min(max(progress, -c[BOUND]), c[BOUND])
        if clearance < c[DISC_DIST]:
            progress = c[DISC_W] * (clearance - c[DISC_DIST]) * dt
    reward = c[COLLISION] if collided else (c[GOAL] if reached else progress)
    if unicycle:
        if code:
            v, omega = min(max(v, -c[VMAX]), c[VMAX]), min(max(omega, -c[WMAX]), c[WMAX])
        turn = omega * dt
        reward = reward - c[ROT] * (turn * turn)
        reward = reward - c[BACK] * (-v if v < 0 else F32(0.0))
    if code:
        return (reward + c[STEP_PENALTY]) / c[DIVISOR]
    if discomfort:
        too_close = clearance < c[DISC_DIST] and not collided
        term = c[DISC_W] * (clearance - c[DISC_DIST]) * dt
        reward = reward + (term if too_close else F32(0.0))
    return reward * c[SCALE]


@numba.njit(cache=True)
def _intrusion(positions, velocities, radii, present, c, horizon, w, i):
    """rewards.intrusion_penalty of robot i: the earliest predicted overlap's share of the collision penalty."""
    penalty = F32(0.0)
    dt = c[DT]
    for k in range(horizon):
        ahead = dt * F32(k + 1)
        share = c[INTRUSION] / F32(2.0 ** (k + 2))
        intrudes = False
        for j in range(positions.shape[1]):
            if j == i or not present[w, j]:
                continue
            fx = positions[w, j, 0] + ahead * velocities[w, j, 0]
            fy = positions[w, j, 1] + ahead * velocities[w, j, 1]
            if norm(fx - positions[w, i, 0], fy - positions[w, i, 1]) < radii[w, i] + radii[w, j]:
                intrudes = True
        penalty = min(penalty, share if intrudes else F32(0.0))
    return penalty


@numba.njit(cache=True)
def rewards_kernel(
    positions,
    velocities,
    radii,
    present,
    controls,
    previous_distance,
    distance,
    clearance,
    reached,
    collided,
    c,
    code,
    discomfort,
    unicycle,
    horizon,
    returns,
    discounts,
    min_clearance,
    rewards,
    new_discounts,
    new_min_clearance,
):
    """``rewards`` (B, R), ``returns`` (B, R) updated in place, ``new_discounts`` and ``new_min_clearance``
    (B, R) from the old ``discounts``, ``min_clearance``; ``c`` the float32 constants (indices above)."""
    B, R = rewards.shape
    for w in range(B):
        for i in range(R):
            active = present[w, i]
            reward = _robot_reward(
                c,
                code,
                discomfort,
                unicycle,
                reached[w, i],
                collided[w, i],
                previous_distance[w, i],
                distance[w, i],
                clearance[w, i],
                controls[w, i, 0],
                controls[w, i, 1],
            )
            reward = (reward + _intrusion(positions, velocities, radii, present, c, horizon, w, i)) * (
                F32(1.0) if active else F32(0.0)
            )
            rewards[w, i] = reward
            returns[w, i] = returns[w, i] + discounts[w, i] * reward
            new_discounts[w, i] = discounts[w, i] * c[DISCOUNT] if active else discounts[w, i]
            new_min_clearance[w, i] = min(min_clearance[w, i], clearance[w, i]) if active else min_clearance[w, i]


class Rewards(Rule):
    """The robots' rewards, returns, discounts and minimum clearances."""

    name = "rewards"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        cfg, R = world.config, world.num_robots
        reward = robot_reward(
            cfg.reward,
            step.reached,
            step.collided,
            step.previous_distance,
            step.distance,
            step.clearance,
            step.drive,
            world.robot_model.steers,
            cfg.dt,
            cfg.robot.v_max,
            cfg.robot.omega_max,
        )
        penalty = intrusion_penalty(
            cfg.reward, world.positions, world.velocities, world.radii, world.present, R, cfg.dt
        )
        active = step.active
        step.rewards = (reward + penalty) * active
        world.returns += world.discounts * step.rewards
        world.discounts = torch.where(active, world.discounts * cfg.discount, world.discounts)
        world.min_clearance = torch.where(
            active, torch.minimum(world.min_clearance, step.clearance), world.min_clearance
        )

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes ``step.rewards``; updates the world's returns, discounts and minimum clearances."""
        cfg, B, R = world.config, world.num_worlds, world.num_robots
        reward, robot = cfg.reward, cfg.robot
        code = reward.set == "paper_code"
        k_p = CODE_PROGRESS_WEIGHT[world.robot_model.steers]
        terms = (
            (20.0, -20.0, k_p, 4.5, 0.1, 0.25, 10.0, 1.0)
            if code
            else (
                reward.goal,
                reward.collision,
                reward.progress_weight,
                reward.rotation_weight,
                reward.backward_weight,
                reward.discomfort_distance,
                reward.discomfort_weight,
                reward.scale,
            )
        )
        collision = CODE_COLLISION / CODE_DIVISOR if code else reward.collision * reward.scale
        c = float32s(
            cfg.dt,
            robot.v_max,
            robot.omega_max,
            *terms,
            cfg.dt * robot.v_max * k_p,
            CODE_STEP_PENALTY,
            CODE_DIVISOR,
            collision,
            cfg.discount,
        )
        discomfort = code or (reward.discomfort_weight > 0 and reward.discomfort_distance > 0)
        unicycle, horizon = world.robot_model.steers, reward.future_intrusion_steps

        def run(world: CrowdWorld, step: Step) -> None:
            state, publish = step.state, step.arrays.publish
            floats = np.empty((3, B, R), dtype=np.float32)
            step.rewards = floats[0]
            rewards_kernel(
                state.positions,
                state.velocities,
                state.radii,
                state.present,
                state.controls,
                step.previous_distance,
                step.distance,
                step.clearance,
                step.reached,
                step.collided,
                c,
                code,
                discomfort,
                unicycle,
                horizon,
                state.returns,
                state.discounts,
                state.min_clearance,
                floats[0],
                floats[1],
                floats[2],
            )
            publish("discounts", floats[1])
            publish("min_clearance", floats[2])

        return run


REWARDS = Rewards()
