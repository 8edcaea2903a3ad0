"""Velocity-level Social Force model, batched over worlds (the CrowdNav variant the paper uses).

Each step a pedestrian's velocity relaxes toward its preferred velocity and is pushed away from
neighbours and from the static segments (walls, obstacle edges) by exponential repulsions::

    v' = v + dt * (KI (v_pref_vec - v) + sum_j A exp((r_i + r_j - d_ij) / B) n_ij
                                       + sum_w A_w exp((r_i - d_iw) / B_w) n_iw [d_iw <= range])

clipped to the pedestrian's preferred speed, where ``n_ij`` is the unit vector from neighbour j
to pedestrian i, ``d_iw`` the distance from pedestrian i's centre to the point of segment w nearest
to it and ``n_iw`` the unit vector from that point to the pedestrian. Written by hand because no
maintained library offers a batched SFM.

The agent term is the "circular specification" that CrowdNav's ``social_force.py`` (and the paper's
authors' copy of it) implements: the social repulsion of Helbing, Farkas & Vicsek (2000, "Simulating
dynamical features of escape panic", Nature 407, 487), without its contact (body and sliding
friction) forces. CrowdNav has no wall term; ours is that paper's wall force
``f_iW = A exp((r_i - d_iW) / B) n_iW``, likewise without the contact forces (the paper treats walls
"analogously" to agents, with the same A and B: our defaults for A_w and B_w). It is Helbing &
Molnár's (1995, "Social force model for pedestrian dynamics", Phys. Rev. E 51, 4282) repulsive wall
potential ``U0 exp(-d / R)`` of point pedestrians (a force ``(U0 / R) exp(-d / R)`` along the same
``n``) with the distance taken from the disc's edge: at r = 0.4 m the defaults give
8 e^2 ≈ 59 m/s² exp(-d / 0.2 m), the 1995 values (U0 = 10 m²/s², R = 0.2 m) 50 m/s² exp(-d / 0.2 m).
Each segment pushes on its own, as each wall does in both papers, so at a polygon's corner, where two
segments share their nearest point, the push is twice one segment's. Segments further than
``wall_range`` exert nothing (the papers have no cut-off; it bounds the work to nearby geometry).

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
from marl_crowd.policies.segments import nearest_on_segment, segment_distances
from marl_crowd.safety.qp._parallel import numba_threads


@dataclass
class SocialForceConfig:
    """Paper defaults (docs/design.md): KI 3.0 1/s, A 8.0 m/s², B 0.2 m.

    The wall term (module docstring; it acts only where the :class:`CrowdState` holds segments):
    ``walls`` switches it on (default True), ``wall_a`` A_w > 0 m/s² (default 8.0) and ``wall_b``
    B_w > 0 m (default 0.2) are its strength and range, the agent term's values as in Helbing, Farkas
    & Vicsek (2000), and ``wall_range`` > 0 m (default 3.0) the centre-to-segment distance beyond
    which a segment exerts no force (at r = 0.4 m the defaults' cut force is 8 e^-13 ≈ 2e-5 m/s²).

    ``backend`` (:data:`~marl_crowd.policies.pedestrians.backends.BACKENDS`): ``"auto"`` (numba on the CPU,
    torch elsewhere), ``"numba"`` (other devices' tensors go through the CPU) or ``"torch"``; the
    torch version also runs whenever gradients are needed.
    """

    # "flat": a world option, named after the block's prefix (sfm_ki...; marl_crowd.config.world_options)
    ki: float = field(default=3.0, metadata={"flat": True})
    a: float = field(default=8.0, metadata={"flat": True})
    b: float = field(default=0.2, metadata={"flat": True})
    walls: bool = field(default=True, metadata={"flat": True})
    wall_a: float = field(default=8.0, metadata={"flat": True})
    wall_b: float = field(default=0.2, metadata={"flat": True})
    wall_range: float = field(default=3.0, metadata={"flat": True})
    backend: str = "auto"

    def __post_init__(self) -> None:
        for name in ("ki", "a", "b", "wall_a", "wall_b", "wall_range"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"SocialForceConfig.{name} must be > 0, got {value}")
        if not isinstance(self.walls, bool):
            raise ValueError(f"SocialForceConfig.walls must be True or False, got {self.walls!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"SocialForceConfig.backend must be one of {BACKENDS}, got {self.backend!r}")


# Waking numba's worker threads costs tens of microseconds (milliseconds when the cores are busy),
# more than a small batch takes: small batches run on the calling thread alone.
PARALLEL_MIN_WORLDS = 64


class SocialForce(PedestrianPolicy):
    """Velocity-level Social Force pedestrians: nominal velocities (B, P, 2) m/s from a :class:`CrowdState`.

    Uses the numba kernel or :meth:`torch_velocities` as ``config.backend`` says, the latter always
    when gradients are needed. With ``react_to_robots`` False the robots exert no force on the
    pedestrians. The state's segments (None: open space) push them as the module docstring says.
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
        segments, segment_mask = self.kernel_segments(state.segments, state.segment_mask, state.goals.shape[0])
        # one thread for small batches, else at most torch's thread count (the process budget)
        with numba_threads(state.goals.shape[0], PARALLEL_MIN_WORLDS) as threads:
            _social_force_kernel(
                as_np(state.positions.float()),
                as_np(state.velocities.float()),
                as_np(state.radii.float()),
                as_np(state.present),
                as_np(state.goals.float()),
                as_np(state.preferred_speeds.float()),
                segments,
                segment_mask,
                state.num_robots,
                first,
                cfg.ki,
                cfg.a,
                cfg.b,
                cfg.wall_a,
                cfg.wall_b,
                cfg.wall_range,
                state.dt,
                out,
                min(state.goals.shape[0], threads),
            )
        return torch.from_numpy(out).to(device=state.positions.device, dtype=state.positions.dtype)

    def kernel_segments(
        self, segments: Tensor | None, segment_mask: Tensor | None, num_worlds: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """The kernel's segment arguments: ``segments`` (B, S, 2, 2) m float32 and ``segment_mask``
        (B, S) bool as contiguous arrays, or S = 0 ones (no wall term) in open space or with ``walls`` off."""
        if segments is None or segment_mask is None or not self.config.walls:
            return np.empty((num_worlds, 0, 2, 2), dtype=np.float32), np.empty((num_worlds, 0), dtype=np.bool_)
        return (
            np.ascontiguousarray(segments.detach().float().cpu().numpy()),
            np.ascontiguousarray(segment_mask.cpu().numpy()),
        )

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
        if cfg.walls and state.segments is not None and state.segment_mask is not None:
            repulsion = repulsion + self._torch_walls(state)

        driving = cfg.ki * (state.preferred_velocities() - own_vel)
        velocity = own_vel + state.dt * (driving + repulsion)
        speed = torch.hypot(velocity[..., 0], velocity[..., 1])
        limit = state.preferred_speeds
        return velocity * torch.clamp(limit / speed.clamp_min(1e-12), max=1.0).unsqueeze(-1)

    def _torch_walls(self, state: CrowdState) -> Tensor:
        """(B, P, 2) m/s²: the wall term, summed over the segments within ``wall_range``."""
        cfg, own_pos = self.config, state.pedestrian_positions
        assert state.segments is not None and state.segment_mask is not None
        distances, nearest = segment_distances(own_pos, state.segments, state.segment_mask)  # (B, P, S)
        near = distances <= cfg.wall_range  # masked segments are at inf
        dist = torch.where(near, distances, torch.ones_like(distances)).clamp_min(1e-6)
        offset = own_pos.unsqueeze(2) - nearest  # (B, P, S, 2), from the segment to the pedestrian
        radii = state.radii[:, state.num_robots :, None]
        weight = torch.where(near, cfg.wall_a * torch.exp((radii - dist) / cfg.wall_b) / dist, 0.0)
        return (weight.unsqueeze(-1) * offset).sum(dim=2)


@numba.njit(cache=True)
def _add_wall_push(fx, fy, px, py, radius, ends, count, offsets, near, wall_a, wall_b, wall_range):
    """(fx, fy) m/s² plus the wall term of the pedestrian at (px, py) m of ``radius`` m, the segments'
    pushes added in their order; ``ends`` (4, S) m float32 the world's real segments (rows ax, ay, bx,
    by; the first ``count`` columns), ``offsets`` (3, S) and ``near`` (S,) int64 scratch."""
    # Offsets and distances to every segment first, in a loop without branches that the compiler
    # vectorises: a bounding-box test that skipped the distant ones (3 in 4 of 16 scattered walls)
    # cost more in mispredicted branches than it saved.
    for k in range(count):
        qx, qy = nearest_on_segment(px, py, ends[0, k], ends[1, k], ends[2, k], ends[3, k])
        dx, dy = px - qx, py - qy
        offsets[0, k], offsets[1, k], offsets[2, k] = dx, dy, math.sqrt(dx * dx + dy * dy)
    # the segments in range listed without a branch, then their exponentials
    n = 0
    for k in range(count):
        near[n] = k
        n += not (offsets[2, k] > wall_range)
    for m in range(n):
        k = near[m]
        d = max(offsets[2, k], 1e-6)
        weight = wall_a * math.exp((radius - d) / wall_b) / d
        fx += weight * offsets[0, k]
        fy += weight * offsets[1, k]
    return fx, fy


@numba.njit(parallel=True, cache=True)
def _social_force_kernel(
    positions,
    velocities,
    radii,
    present,
    goals,
    speeds,
    segments,
    segment_mask,
    num_robots,
    first,
    ki,
    a,
    b,
    wall_a,
    wall_b,
    wall_range,
    dt,
    out,
    chunks,
):
    """The model's velocities of every world's pedestrians into ``out`` (B, P, 2), in ``chunks``
    slices of worlds."""
    B, N = radii.shape
    P, S = goals.shape[1], segments.shape[1]
    # One slice of worlds per thread, its scratch allocated once: allocating in every world's
    # iteration serialised the threads (2 threads ran no faster than 1, docs/benchmarks.md).
    for c in numba.prange(chunks):
        # the world's real segments, a row per coordinate (ax, ay, bx, by), the first `count` columns
        ends = np.empty((4, S), dtype=np.float32)
        offsets = np.empty((3, S), dtype=np.float32)
        near = np.empty(S, dtype=np.int64)
        for w in range(c * B // chunks, (c + 1) * B // chunks):
            count = 0
            for s in range(S):
                if segment_mask[w, s]:
                    ends[0, count], ends[1, count] = segments[w, s, 0, 0], segments[w, s, 0, 1]
                    ends[2, count], ends[3, count] = segments[w, s, 1, 0], segments[w, s, 1, 1]
                    count += 1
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
                if count:
                    fx, fy = _add_wall_push(
                        fx, fy, px, py, radii[w, i], ends, count, offsets, near, wall_a, wall_b, wall_range
                    )
                nx, ny = vx + dt * fx, vy + dt * fy
                speed = math.sqrt(nx * nx + ny * ny)
                scale = min(speeds[w, p] / max(speed, 1e-12), 1.0)
                out[w, p, 0] = nx * scale
                out[w, p, 1] = ny * scale
