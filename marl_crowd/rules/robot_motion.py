"""Rule: the robots' dynamics, integration and headings.

The model follows the world's flags: ``world.unicycle`` ([v, omega] controls,
:func:`~marl_crowd.dynamics.unicycle_step`), else the single integrator ([vx, vy],
:func:`~marl_crowd.dynamics.single_integrator_step`) whose heading is the direction of motion, or 0 after
every step where it reports the authors' code's theta (``world.code_heading``). Robots already removed
get zero controls. The twin leaves the unicycle's cos / sin of the heading to torch (SLEEF rounds
otherwise than the C library); ``atan2`` is the C library's on both sides.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numpy as np
import torch

from marl_crowd.dynamics import single_integrator_step, unicycle_step
from marl_crowd.rules.numerics import F32, MOVING, float32s, norm, saturated, shrunk
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


@numba.njit(cache=True)
def robot_motion_kernel(
    positions,
    headings,
    goals,
    present,
    actions,
    cos,
    sin,
    constants,
    unicycle,
    code_heading,
    out_positions,
    out_velocities,
    out_headings,
    controls,
    previous_distance,
):
    """The robots' rows (:R) of ``out_positions``, ``out_velocities`` (B, N, 2) and ``out_headings``
    (B, N), their executed ``controls`` (B, R, 2) and ``previous_distance`` (B, R) m to their goals,
    from ``actions`` (B, R, 2) (finite); ``cos``, ``sin`` (B, R) of the headings (unicycle only);
    ``constants`` (dt, v_max, omega_max, pi, 2 pi) float32."""
    B, R = actions.shape[0], actions.shape[1]
    dt, v_max, w_max, pi, two_pi = constants[0], constants[1], constants[2], constants[3], constants[4]
    for w in range(B):
        for i in range(R):
            previous_distance[w, i] = norm(positions[w, i, 0] - goals[w, i, 0], positions[w, i, 1] - goals[w, i, 1])
            on = F32(1.0) if present[w, i] else F32(0.0)
            ux, uy = actions[w, i, 0] * on, actions[w, i, 1] * on
            if unicycle:
                v, omega = min(max(ux, -v_max), v_max), min(max(uy, -w_max), w_max)
                vx, vy = v * cos[w, i], v * sin[w, i]
                turned = headings[w, i] + dt * omega + pi
                wrapped = F32(np.fmod(turned, two_pi))  # torch.remainder's floating rule
                if wrapped != 0 and (wrapped < 0) != (two_pi < 0):
                    wrapped += two_pi
                out_headings[w, i] = wrapped - pi
                controls[w, i, 0], controls[w, i, 1] = v, omega
            else:
                vx, vy = saturated(*shrunk(ux, uy), v_max)
                if code_heading:
                    out_headings[w, i] = F32(0.0)
                else:
                    out_headings[w, i] = math.atan2(vy, vx) if norm(vx, vy) > MOVING else headings[w, i]
                controls[w, i, 0], controls[w, i, 1] = vx, vy
            out_velocities[w, i, 0], out_velocities[w, i, 1] = vx, vy
            out_positions[w, i, 0] = positions[w, i, 0] + dt * vx
            out_positions[w, i, 1] = positions[w, i, 1] + dt * vy


class RobotMotion(Rule):
    """The robots' dynamics, integration and headings."""

    name = "robot_motion"

    def torch(self, world: CrowdWorld, step: Step) -> None:
        robot = world.config.robot
        R, dt = world.num_robots, world.config.dt
        step.active = world.present[:, :R].clone()
        position, heading = world.positions[:, :R], world.headings[:, :R]
        step.previous_distance = (position - world.goals[:, :R]).norm(dim=-1)
        controls = step.robot_actions * step.active.unsqueeze(-1)
        if world.unicycle:
            step.robot_positions, step.robot_headings, step.robot_velocities, step.controls = unicycle_step(
                position, heading, controls, robot.v_max, robot.omega_max, dt
            )
            return
        step.robot_positions, velocity = single_integrator_step(position, controls, robot.v_max, dt)
        if world.code_heading:  # the authors' simulator: theta = 0 after every step (RobotConfig.heading)
            step.robot_headings = torch.zeros_like(heading)
        else:
            moving = velocity.norm(dim=-1) > 1e-6
            step.robot_headings = torch.where(moving, torch.atan2(velocity[..., 1], velocity[..., 0]), heading)
        step.robot_velocities = step.controls = velocity

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes ``step.active``, the robots' rows of ``step.positions``, ``velocities``, ``headings``, and
        ``step.controls``, ``step.previous_distance``."""
        robot, R = world.config.robot, world.num_robots
        constants = float32s(world.config.dt, robot.v_max, robot.omega_max, math.pi, 2 * math.pi)
        unicycle, code_heading = world.unicycle, world.code_heading
        unit = np.zeros((world.num_worlds, R), dtype=np.float32)  # read-only placeholder of cos / sin

        def run(world: CrowdWorld, step: Step) -> None:
            state, cos, sin = step.state, unit, unit
            step.active = state.present[:, :R].copy()
            if unicycle:
                heading = world.headings[:, :R]
                cos, sin = torch.cos(heading).numpy(), torch.sin(heading).numpy()
            robot_motion_kernel(
                state.positions,
                state.headings,
                state.goals,
                state.present,
                step.robot_actions,
                cos,
                sin,
                constants,
                unicycle,
                code_heading,
                step.positions,
                step.velocities,
                step.headings,
                step.controls,
                step.previous_distance,
            )

        return run


ROBOT_MOTION = RobotMotion()
