"""Velocity-level Social Force model, batched over worlds (the CrowdNav variant the paper uses).

Each step a pedestrian's velocity relaxes toward its preferred velocity and is pushed away from
neighbours by an exponential repulsion::

    v' = v + dt * (KI (v_pref_vec - v) + sum_j A exp((r_i + r_j - d_ij) / B) n_ij)

clipped to the pedestrian's preferred speed, where ``n_ij`` is the unit vector from neighbour j
to pedestrian i. Written by hand because no maintained library offers a batched SFM.

Two implementations of the one formula: a torch one for any device, and a fused numba kernel
used on the CPU, where the torch version spends its time streaming (B, P, M) temporaries through
memory (about 8x slower at B = 4096). ``SocialForceConfig.backend`` chooses
(:mod:`marl_crowd.policies.pedestrians.backends`: by default numba for CPU tensors, torch on any other device,
where the tensors then never leave it). Tests check that they agree.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
import torch
from torch import Tensor

from marl_crowd.policies.pedestrians.backends import BACKENDS, use_torch
from marl_crowd.policies.pedestrians.base import CrowdState, PedestrianPolicy
from marl_crowd.safety.qp._parallel import numba_threads


@dataclass
class SocialForceConfig:
    """Paper defaults (docs/design.md): KI 3.0 1/s, A 8.0 m/s², B 0.2 m.

    ``backend`` (:data:`~marl_crowd.policies.pedestrians.backends.BACKENDS`): ``"auto"`` (numba on the CPU,
    torch elsewhere), ``"numba"`` (other devices' tensors go through the CPU) or ``"torch"``; the
    torch version also runs whenever gradients are needed.
    """

    # "flat": a world option, named after the block's prefix (sfm_ki...; marl_crowd.config.world_options)
    ki: float = field(default=3.0, metadata={"flat": True})
    a: float = field(default=8.0, metadata={"flat": True})
    b: float = field(default=0.2, metadata={"flat": True})
    backend: str = "auto"

    def __post_init__(self) -> None:
        for name in ("ki", "a", "b"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"SocialForceConfig.{name} must be > 0, got {value}")
        if self.backend not in BACKENDS:
            raise ValueError(f"SocialForceConfig.backend must be one of {BACKENDS}, got {self.backend!r}")


# Waking numba's worker threads costs tens of microseconds (milliseconds when the cores are busy),
# more than a small batch takes: small batches run on the calling thread alone.
PARALLEL_MIN_WORLDS = 64


class SocialForce(PedestrianPolicy):
    """Velocity-level Social Force pedestrians: nominal velocities (B, P, 2) m/s from a :class:`CrowdState`.

    Uses the numba kernel or :meth:`torch_velocities` as ``config.backend`` says, the latter always
    when gradients are needed. With ``react_to_robots`` False the robots exert no force on the
    pedestrians.
    """

    def __init__(self, config: SocialForceConfig | None = None, react_to_robots: bool = False) -> None:
        self.config = config or SocialForceConfig()
        self.react_to_robots = react_to_robots

    def __call__(self, state: CrowdState) -> Tensor:
        needs_grad = torch.is_grad_enabled() and (state.positions.requires_grad or state.velocities.requires_grad)
        if needs_grad or use_torch(self.config.backend, state.positions.device):
            return self.torch_velocities(state)
        return self._numba(state)

    def _numba(self, state: CrowdState) -> Tensor:
        cfg, first = self.config, self.first_partner(state)
        as_np = lambda t: np.ascontiguousarray(t.detach().cpu().numpy())  # noqa: E731
        out = np.empty(state.goals.shape, dtype=np.float32)
        # one thread for small batches, else at most torch's thread count (the process budget)
        with numba_threads(state.goals.shape[0], PARALLEL_MIN_WORLDS):
            _social_force_kernel(
                as_np(state.positions.float()),
                as_np(state.velocities.float()),
                as_np(state.radii.float()),
                as_np(state.present),
                as_np(state.goals.float()),
                as_np(state.preferred_speeds.float()),
                state.num_robots,
                first,
                cfg.ki,
                cfg.a,
                cfg.b,
                state.dt,
                out,
            )
        return torch.from_numpy(out).to(device=state.positions.device, dtype=state.positions.dtype)

    def torch_velocities(self, state: CrowdState) -> Tensor:
        """The model in plain torch ops (any device, differentiable)."""
        cfg = self.config
        R, P, first = state.num_robots, state.num_pedestrians, self.first_partner(state)
        own_pos, own_vel = state.pedestrian_positions, state.pedestrian_velocities
        partners = state.positions[:, first:]
        # x and y kept apart: elementwise ops on (B, P, M) beat reductions over a trailing dim of 2
        dx = own_pos[..., 0, None] - partners[:, None, :, 0]  # (B, P, M), from partner to pedestrian
        dy = own_pos[..., 1, None] - partners[:, None, :, 1]
        dist = torch.hypot(dx, dy).clamp_min(1e-6)
        reach = state.radii[:, R:, None] + state.radii[:, None, first:]
        weight = torch.exp((reach - dist) / cfg.b) / dist
        # no force from oneself, nor from agents that have left the world
        own = torch.arange(P, device=dist.device)
        weight[:, own, R + own - first] = 0.0
        weight = weight * state.present[:, None, first:]
        repulsion = cfg.a * torch.stack([(weight * dx).sum(-1), (weight * dy).sum(-1)], dim=-1)

        driving = cfg.ki * (state.preferred_velocities() - own_vel)
        velocity = own_vel + state.dt * (driving + repulsion)
        speed = torch.hypot(velocity[..., 0], velocity[..., 1])
        limit = state.preferred_speeds
        return velocity * torch.clamp(limit / speed.clamp_min(1e-12), max=1.0).unsqueeze(-1)


@numba.njit(parallel=True, cache=True)
def _social_force_kernel(positions, velocities, radii, present, goals, speeds, num_robots, first, ki, a, b, dt, out):
    B, N = radii.shape
    P = goals.shape[1]
    for w in numba.prange(B):
        for p in range(P):
            i = num_robots + p
            px, py = positions[w, i, 0], positions[w, i, 1]
            vx, vy = velocities[w, i, 0], velocities[w, i, 1]
            gx, gy = goals[w, p, 0] - px, goals[w, p, 1] - py
            gd = math.sqrt(gx * gx + gy * gy)
            dvx, dvy = -vx, -vy
            if gd > 1e-9:
                dvx += gx / gd * speeds[w, p]
                dvy += gy / gd * speeds[w, p]
            fx, fy = ki * dvx, ki * dvy
            for j in range(first, N):
                if j == i or not present[w, j]:
                    continue
                dx, dy = px - positions[w, j, 0], py - positions[w, j, 1]
                d = max(math.sqrt(dx * dx + dy * dy), 1e-6)
                weight = a * math.exp((radii[w, i] + radii[w, j] - d) / b) / d
                fx += weight * dx
                fy += weight * dy
            nx, ny = vx + dt * fx, vy + dt * fy
            speed = math.sqrt(nx * nx + ny * ny)
            scale = min(speeds[w, p] / max(speed, 1e-12), 1.0)
            out[w, p, 0] = nx * scale
            out[w, p, 1] = ny * scale
