"""Rule: the pedestrians' motion noise, nominal velocities to executed ones.

A 3-mode GMM (:func:`~marl_crowd.dynamics.perturb_velocities`) rotates each nominal velocity by its
mode's angle and adds Gaussian noise; gated off within ``noise_goal_gate`` radii of the goal and clipped
to the preferred speed where the world's rules say. The twin takes its random numbers from torch, drawn
from the world's generator in the batched order and shapes (``rand (B, P)``, then ``randn (B, P, 2)``),
and the modes' cos / sin from torch (SLEEF rounds otherwise than the C library).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
import torch
from torch import Tensor

from marl_crowd.dynamics import perturb_velocities
from marl_crowd.policies.geometry import saturate_speed
from marl_crowd.rules.numerics import float32s, norm, saturated
from marl_crowd.rules.rule import FusedRule, Rule, Step

if TYPE_CHECKING:
    from marl_crowd.world import CrowdWorld


def perturbed(world: CrowdWorld, nominal: Tensor) -> Tensor:
    """(B, P, 2) executed pedestrian velocities: the ``nominal`` ones (B, P, 2) m/s through the motion
    noise, gated near the goals and clipped as the world's rules say."""
    noise, R = world.config.motion_noise, world.num_robots
    if not noise.enabled:
        return nominal
    executed = perturb_velocities(nominal, noise, world.generator)[0]
    gate = world.noise_goal_gate
    if gate is not None:
        far = (world.positions[:, R:] - world.goals[:, R:]).norm(dim=-1) >= gate * world.radii[:, R:]
        executed = torch.where(far.unsqueeze(-1), executed, nominal)
    if world.clip_noise_to_preferred_speed:
        executed = saturate_speed(executed, world.preferred_speeds[:, R:])
    return executed


@numba.njit(cache=True)
def perturbed_kernel(
    nominal, draw, gaussian, bounds, mode_cos, mode_sin, mode_stds, positions, goals, radii, speeds, gate, clip, out
):
    """:func:`perturbed` of every pedestrian into ``out`` (B, P, 2): ``draw`` (B, P) uniform and
    ``gaussian`` (B, P, 2) normal numbers; the mode table ``bounds`` (M - 1,) (float32 cumsum of the
    weights), ``mode_cos``, ``mode_sin``, ``mode_stds`` (M,); ``positions``, ``goals`` (B, N, 2),
    ``radii`` (B, N), ``speeds`` (B, N); ``gate`` (radii, < 0: no gate); ``clip`` bool."""
    B, P = draw.shape
    R = positions.shape[1] - P
    for w in range(B):
        for p in range(P):
            i = R + p
            nx, ny = nominal[w, p, 0], nominal[w, p, 1]
            mode = 0
            for m in range(bounds.shape[0]):
                if bounds[m] <= draw[w, p]:
                    mode = m + 1
            c, s, std = mode_cos[mode], mode_sin[mode], mode_stds[mode]
            ex = c * nx - s * ny + std * gaussian[w, p, 0]
            ey = s * nx + c * ny + std * gaussian[w, p, 1]
            if gate >= 0:
                far = (
                    norm(positions[w, i, 0] - goals[w, i, 0], positions[w, i, 1] - goals[w, i, 1]) >= gate * radii[w, i]
                )
                if not far:
                    ex, ey = nx, ny
            if clip:
                ex, ey = saturated(ex, ey, speeds[w, i])
            out[w, p, 0], out[w, p, 1] = ex, ey


def kernel_constants(world: CrowdWorld) -> tuple:
    """:func:`perturbed_kernel`'s mode table and switches for ``world`` (whose noise is enabled): the
    float32 cumsum ``bounds`` of the weights and torch's cos / sin of the angles, as the batched path
    computes them, the stds, the gate (radii, -1: none) and the clip."""
    noise = world.config.motion_noise
    weights = torch.tensor(noise.weights, dtype=torch.float32)
    angles = torch.tensor(noise.mode_angles, dtype=torch.float32)
    bounds = torch.cumsum(weights, 0)[:-1].numpy().copy()
    mode_cos, mode_sin = torch.cos(angles).numpy().copy(), torch.sin(angles).numpy().copy()
    gate = world.noise_goal_gate
    gate = float32s(-1.0 if gate is None else gate)[0]
    return bounds, mode_cos, mode_sin, float32s(*noise.stds), gate, world.clip_noise_to_preferred_speed


def kernel_perturbed(world: CrowdWorld, nominal: np.ndarray, state: Any, constants: tuple) -> np.ndarray:
    """(B, P, 2) executed velocities of the ``nominal`` ones (float32 numpy) by :func:`perturbed_kernel`,
    its random numbers drawn from the world's generator in the batched order and shapes; ``state``
    holds the float32 numpy ``positions``, ``goals``, ``radii`` and ``preferred_speeds`` of all agents."""
    B, P = nominal.shape[:2]
    draw = torch.rand((B, P), generator=world.generator).numpy()
    gaussian = torch.randn((B, P, 2), generator=world.generator).numpy()
    bounds, mode_cos, mode_sin, mode_stds, gate, clip = constants
    out = np.empty_like(nominal)
    perturbed_kernel(
        nominal,
        draw,
        gaussian,
        bounds,
        mode_cos,
        mode_sin,
        mode_stds,
        state.positions,
        state.goals,
        state.radii,
        state.preferred_speeds,
        gate,
        clip,
        out,
    )
    return out


class MotionNoise(Rule):
    """The pedestrians' nominal velocities through the motion noise."""

    name = "motion_noise"
    #: the torch version runs the twin's kernel on float32 CPU worlds when no gradient flows through
    #: the velocities (the same numbers, bit for bit; at B = 4096 the ~15 broadcast ops and their
    #: draws cost ~2.4 ms a step against ~1.4 ms)
    kernel_on_cpu = True

    def torch(self, world: CrowdWorld, step: Step) -> None:
        nominal = step.ped_velocities
        cpu32 = world.device.type == "cpu" and nominal.dtype == torch.float32 and world.positions.dtype == torch.float32
        needs_grad = torch.is_grad_enabled() and nominal.requires_grad
        if self.kernel_on_cpu and cpu32 and not needs_grad and world.config.motion_noise.enabled:
            state = SimpleNamespace(
                **{
                    name: np.ascontiguousarray(getattr(world, name).detach().numpy())
                    for name in ("positions", "goals", "radii", "preferred_speeds")
                }
            )
            constants = kernel_constants(world)
            step.ped_velocities = torch.from_numpy(
                kernel_perturbed(world, np.ascontiguousarray(nominal.detach().numpy()), state, constants)
            )
            return
        step.ped_velocities = perturbed(world, nominal)

    def fused(self, world: CrowdWorld) -> FusedRule | None:
        if not world.config.motion_noise.enabled:
            return None
        constants = kernel_constants(world)

        def run(world: CrowdWorld, step: Step) -> None:
            step.ped_velocities = kernel_perturbed(world, step.ped_velocities, step.state, constants)

        return run


MOTION_NOISE = MotionNoise()
