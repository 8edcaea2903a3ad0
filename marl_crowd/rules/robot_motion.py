"""Rule: the robots' dynamics, integration and headings: ``world.robot_model.step``
(:mod:`marl_crowd.policies.robot_models`), the heading 0 after every step where a single integrator
reports the authors' code's theta (``world.code_heading``). Robots already removed get zero controls
and keep no model state.

The twin covers the models with ``fused`` set: the unicycle (``robot_model.steers``, [v, omega]) and
the single integrator ([vx, vy], heading the direction of motion). It leaves the unicycle's cos / sin
of the heading to torch (SLEEF rounds otherwise than the C library); ``atan2`` is the C library's on
both sides.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numpy as np
import torch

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
        R = world.num_robots
        step.active = world.present[:, :R].clone()
        position = world.positions[:, :R]
        step.previous_distance = (position - world.goals[:, :R]).norm(dim=-1)
        controls = step.robot_actions * step.active.unsqueeze(-1)
        state = world.robot_state * step.active.unsqueeze(-1)  # an ended robot keeps no speed: it stays where it ended
        motion = world.robot_model.step(position, world.headings[:, :R], state, controls, world.config.dt)
        step.robot_positions, step.robot_velocities, step.controls = motion.position, motion.velocity, motion.control
        step.robot_headings, step.drive = motion.heading, motion.drive
        if world.code_heading:  # the authors' simulator: theta = 0 after every step (RobotConfig.heading)
            step.robot_headings = torch.zeros_like(motion.heading)
        world.robot_state = motion.state

    def fused(self, world: CrowdWorld) -> FusedRule:
        """Writes ``step.active``, the robots' rows of ``step.positions``, ``velocities``, ``headings``, and
        ``step.controls``, ``step.previous_distance``."""
        robot, R = world.config.robot, world.num_robots
        constants = float32s(world.config.dt, robot.v_max, robot.omega_max, math.pi, 2 * math.pi)
        # the twins are those of the single integrator and the unicycle (fast_step.unsupported)
        unicycle, code_heading = world.robot_model.steers, world.code_heading
        unit = np.zeros((world.num_worlds, R), dtype=np.float32)  # read-only placeholder of cos / sin

        def run(world: CrowdWorld, step: Step) -> None:
            state, cos, sin = step.state, unit, unit
            step.active = state.present[:, :R].copy()
            step.drive = step.controls  # the fused models' drive is their executed control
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
