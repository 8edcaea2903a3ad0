"""The oracle: a privileged planner that knows the crowd's future -- the SR ceiling of a world.

Not a method (no published one has it) but a yardstick: every table can say how far a controller
is from the best a controller could do. It is *privileged*: it reads the worlds its observation
rows come from, which it is told with ``bind(worlds)`` (:func:`~marl_crowd.policies.robots.base.bind_worlds`,
called by the evaluation protocol, ``scripts/rollout.py``, the viewer and the benchmark); called
unbound -- on raw observations, a PettingZoo view, a recording, inside a ``+sf`` filter -- it
raises. A bound world is a ``marl_crowd.CrowdWorld`` (read duck-typed: ``policies/`` never
imports the world).

**Prediction.** A copy of each world batch (its state, its random stream and its pedestrian
models' state: ``copy.deepcopy``) stepped ``horizon`` steps with the world's own ``step`` gives
every agent's next positions; the world and its generator are left untouched (its episodes run
exactly as they would without the oracle). In the copy the robots execute their previous plan
(shifted by one step, its last control held; standing after a reset). How exact that is:

* step 1 always (the pedestrians' next velocities come from the current state and the stream);
* the whole horizon when the pedestrians ignore the robots (``react_to_robots=False``, the
  default) -- except that in the paper scenario a pedestrian's new goal on arrival is redrawn when
  it falls near a present robot's position or goal, so a robot that leaves its previous plan can
  change a goal drawn later in the horizon (and with it that pedestrian's later steps);
* with ``react_to_robots=True``, steps 2.. are a prediction under the robots' previous plans.

**Plan** (sampling-based MPC, receding horizon). Candidate control sequences are piecewise
constant, two segments (the first ``switch`` steps, then the rest), each from a grid:

* single integrator: velocities at ``headings`` directions (the first toward the goal) times
  ``speeds`` speeds ``v_max i / speeds`` (i = 1..speeds), plus standing still;
* unicycle: ``[v, omega]`` with ``v`` in ``v_max i / speeds`` (i = -1..speeds: one reverse speed
  and standing) and ``turn_rates`` rates evenly over ``[-omega_max, omega_max]`` (0 included);

and one more: the robot's previous plan, one step on (its last control held), so that a plan
found collision-free stays available (without it the grid's fixed switch step can lose it: a
robot then ran out of free candidates and collided, measured in the paper's world).

Each candidate is rolled through the world's kinematics (explicit Euler: ``p += dt u`` or
``p += dt v (cos, sin)(theta)``, ``theta = wrap(theta + dt omega)``; positions clamped to the
walls), its episode ending as the world ends it: a collision at the first step with a disc
overlap (clearance <= 0) with any other agent present in the copy at that step, a success at the
first step within the goal radius without one. The choice: the candidates whose first collision
comes latest (none within the horizon where any is collision-free), of those the one with the
earliest estimated arrival (the arrival step if it arrives, else ``horizon + distance to goal /
(v_max dt)``); the first control is executed. Everything is batched over robots x candidates x
steps x agents (chunks of robots bound the memory).

The oracle is deterministic (no randomness of its own), has no safety layer
(``safety_pass`` None) and forgets a robot's plan on ``reset``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor

from marl_crowd.policies.observation import split_observation
from marl_crowd.policies.robots.base import Controller, ControllerContext

#: Elements of one chunk's (robots, candidates, steps, agents) distance tensor: bounds the memory.
CHUNK_ELEMENTS = 4_000_000


def _count(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"oracle: {name} must be an integer >= {low}, got {value!r}")
    return value


def _hits(path: Tensor, obstacles: Tensor, contact: Tensor) -> Tensor:
    """(a, C, T) bool: disc overlaps of the robot on ``path`` (a, C, T, 2) with the agents at
    ``obstacles`` (a, T, K, 2): centre distance <= ``contact`` (a, T, K) m (the radii's sum, -1 for
    an agent that cannot be hit). The distance is the world's (``torch.cdist`` without the
    matrix-product shortcut, also the fastest here)."""
    a, C, T = path.shape[:3]
    K = obstacles.shape[2]
    points = path.transpose(1, 2).reshape(a * T, C, 2)
    distance = torch.cdist(points, obstacles.reshape(a * T, K, 2), compute_mode="donot_use_mm_for_euclid_dist")
    return (distance <= contact.reshape(a * T, 1, K)).any(dim=-1).view(a, T, C).transpose(1, 2)


#: The robot models the oracle plans for: it rolls out their velocity-level controls in the world.
ORACLE_MODELS = ("single_integrator", "unicycle")


class Oracle(Controller):
    """The oracle planner; see the module docstring.

    Options:
        horizon: steps (25, i.e. 2.5 s at dt = 0.1 s) planned and checked ahead, >= 1.
        switch: step at which the second control segment starts, in [1, horizon] (= horizon: one
            segment); None (default): two fifths of the horizon (10 of 25 steps).
        headings: directions of the single integrator's velocity grid (16), >= 1.
        speeds: non-zero forward speeds of the grid (2: v_max / 2 and v_max), >= 1.
        turn_rates: the unicycle's turn rates (7), an odd integer >= 1 (so that 0 is one of them).
    """

    velocity_level = False  # it plans in the world's own robot model (the registry does not track it)

    def __init__(
        self,
        context: ControllerContext,
        horizon: int = 25,
        switch: int | None = None,
        headings: int = 16,
        speeds: int = 2,
        turn_rates: int = 7,
    ) -> None:
        if context.robot.model not in ORACLE_MODELS:
            raise ValueError(f"oracle plans for the robot models {ORACLE_MODELS}, not {context.robot.model!r}")
        self.horizon = _count("horizon", horizon, 1)
        self.switch = max(1, 2 * self.horizon // 5) if switch is None else _count("switch", switch, 1)
        if self.switch > self.horizon:
            raise ValueError(f"oracle: switch must be in [1, horizon] = [1, {horizon}] steps, got {switch!r}")
        self.headings = _count("headings", headings, 1)
        self.speeds = _count("speeds", speeds, 1)
        self.turn_rates = _count("turn_rates", turn_rates, 1)
        if self.turn_rates % 2 == 0:
            raise ValueError(f"oracle: turn_rates must be odd (so that 0 rad/s is one of them), got {turn_rates!r}")
        self.context, self.robot, self.dt = context, context.robot, context.dt
        self.unicycle = context.robot.model == "unicycle"
        self.worlds: list[Any] | None = None
        self.plans: Tensor | None = None  # (rows, horizon, 2): each robot's last chosen control sequence

    # ------------------------------------------------------------------ binding

    def bind(self, worlds: Sequence[Any]) -> None:
        """Plan for the robots of ``worlds`` (``CrowdWorld`` batches): observation row ``i`` is
        their ``i``-th robot, world batch after world batch, each in ``(B, R)`` order. Forgets every plan."""
        worlds = list(worlds)
        if not worlds:
            raise ValueError("oracle: bind needs at least one world")
        for world in worlds:
            cfg = getattr(world, "config", None)
            if cfg is None or not hasattr(world, "step") or not hasattr(world, "positions"):
                raise TypeError(f"oracle: bind takes CrowdWorld batches, got {type(world).__name__}")
            if cfg.robot.model != self.robot.model or world.layout != self.context.layout or cfg.dt != self.dt:
                raise ValueError(
                    f"oracle: a bound world has a {cfg.robot.model} robot, observations {world.layout} "
                    f"and dt {cfg.dt} s; the oracle was built for a {self.robot.model} robot, "
                    f"{self.context.layout} and dt {self.dt} s"
                )
            if world.external_pedestrians:
                raise ValueError(
                    "oracle: cannot predict externally driven pedestrians (their actions come from outside the world)"
                )
        self.worlds = worlds
        rows = sum(world.num_worlds * world.num_robots for world in worlds)
        self.plans = worlds[0].positions.new_zeros(rows, self.horizon, 2)

    def reset(self, mask: Tensor) -> None:
        """Forget the plans of the robots ``mask`` (rows,) bool (they stand in the next prediction)."""
        if self.plans is None:
            return
        if mask.shape != (self.plans.shape[0],):
            raise ValueError(
                f"oracle: reset mask must have shape ({self.plans.shape[0]},) (the bound worlds' "
                f"robots), got {tuple(mask.shape)}"
            )
        self.plans[mask.to(self.plans.device)] = 0.0

    # ------------------------------------------------------------------ prediction

    def predict(self, world: Any, robot_controls: Tensor) -> tuple[Tensor, Tensor]:
        """``world``'s next ``horizon`` states from a copy whose robots execute ``robot_controls``
        (B, R, horizon, 2); ``world`` itself is untouched. Returns every agent's positions
        (horizon, B, N, 2) metres and presence (horizon, B, N) bool after steps 1..horizon."""
        shadow = copy.deepcopy(world)
        positions, present = [], []
        for k in range(self.horizon):
            shadow.step(robot_controls[:, :, k])
            positions.append(shadow.positions)
            present.append(shadow.present.clone())
        return torch.stack(positions), torch.stack(present)

    # ------------------------------------------------------------------ control

    def __call__(self, observations: Tensor) -> Tensor:
        """observations (rows, D) of the bound worlds' robots -> controls (rows, 2)."""
        if self.worlds is None or self.plans is None:
            raise RuntimeError(
                "the oracle is a privileged controller: it must be bound to the worlds its "
                "observations come from (marl_crowd.policies.robots.base.bind_worlds(controller, "
                "worlds)), as evaluate.py, rollout.py, the viewer and bench_controllers do; it cannot "
                "run on raw observations (a PettingZoo view, a recording, a +sf filter)"
            )
        rows = self.plans.shape[0]
        if observations.ndim != 2 or observations.shape != (rows, self.context.layout.size):
            raise ValueError(
                f"oracle: observations must have shape (rows, D) = ({rows}, {self.context.layout.size}) "
                f"for the bound worlds' robots, got {tuple(observations.shape)}"
            )
        # the copy's robots follow the previous plans, one step on
        self.plans = torch.cat([self.plans[:, 1:], self.plans[:, -1:]], dim=1)
        offset, running = 0, []
        for world in self.worlds:
            B, R = world.num_worlds, world.num_robots
            span = slice(offset, offset + B * R)
            offset += B * R
            self._check_current(world, observations[span])
            active = world.present[:, :R].reshape(-1)
            running.append(active)
            if not bool(active.any()):
                continue
            positions, present = self.predict(world, self.plans[span].reshape(B, R, self.horizon, 2))
            plans = self.plans[span]
            plans[active] = self._plan(world, active, positions, present, plans[active])
        # robots whose episode has ended get zero (the world ignores them anyway)
        return (self.plans[:, 0] * torch.cat(running).unsqueeze(-1)).to(observations.dtype)

    def _check_current(self, world: Any, observations: Tensor) -> None:
        # The robots' state is read from the world: make sure the rows are that world's, now.
        if self.context.layout.frame != "world":
            return
        seen = split_observation(observations, self.context.layout).position
        actual = world.positions[:, : world.num_robots].reshape(-1, 2).to(seen.dtype)
        if not torch.allclose(seen, actual, atol=1e-4):
            raise ValueError(
                "oracle: the observations are not those of the bound worlds' robots in their current "
                "state (bind the controller to the worlds being stepped, in the order of the rows)"
            )

    def _plan(self, world: Any, active: Tensor, positions: Tensor, present: Tensor, previous: Tensor) -> Tensor:
        """(A, horizon, 2) chosen control sequences of the A ``active`` robots (rows of ``world``);
        ``previous`` (A, horizon, 2): their previous plans, one step on, the last candidate."""
        R, H = world.num_robots, self.horizon
        robot_rows = active.nonzero().squeeze(1)
        b, r = robot_rows // R, robot_rows % R
        start, heading, goal = world.positions[b, r], world.headings[b, r], world.goals[b, r]
        radius, radii = world.radii[b, r], world.radii[b]  # (A,), (A, N)
        A = b.numel()
        others = present[:, b].permute(1, 0, 2).clone()  # (A, H, N): who can be hit at each step
        others[torch.arange(A), :, r] = False  # not the robot itself (robots come first)
        obstacles = positions[:, b].permute(1, 0, 2, 3)  # (A, H, N, 2)
        # only the agents a robot can reach within the horizon (at most v_max per step) are checked
        reach = self.robot.v_max * self.dt * torch.arange(1, H + 1, dtype=start.dtype, device=start.device) + 1e-3
        margin = (obstacles - start[:, None, None]).norm(dim=-1) - radius[:, None, None] - radii[:, None]
        relevant = (others & (margin <= reach[None, :, None])).any(dim=1)  # (A, N)
        K = max(int(relevant.sum(dim=1).max()), 1)
        nearest = torch.sort(relevant.to(torch.uint8), dim=1, descending=True, stable=True).indices[:, :K]  # (A, K)
        rows = torch.arange(A)[:, None]
        obstacles = obstacles.permute(0, 2, 1, 3)[rows, nearest].permute(0, 2, 1, 3)  # (A, H, K, 2)
        others = others.permute(0, 2, 1)[rows, nearest].permute(0, 2, 1) & relevant[rows, nearest][:, None]
        # a hit is a centre distance <= r + r_o; -1 where the agent is absent (never hit)
        contact = (radius[:, None] + radii[rows, nearest])[:, None].expand(-1, H, -1)
        contact = torch.where(others, contact, torch.full_like(contact, -1.0))  # (A, H, K) m

        grid = self._grid(start, goal)  # (A, M, 2): the controls of each segment
        M, S = grid.shape[1], self.switch
        C = M * M if S < H else M  # first segment slowest: candidate c = (c // M, c % M); C: the previous plan
        chunk = max(1, CHUNK_ELEMENTS // (C * H * K))
        wall, goal_radius = world.wall_half_extent, world.config.robot.goal_radius
        choices = []
        for lo in range(0, A, chunk):
            part = slice(lo, lo + chunk)
            a = grid[part].shape[0]
            # the first segment's steps are shared by every second segment that follows it
            path, theta = self._segment(start[part, None], heading[part, None], grid[part], S, wall)  # (a, M, S, 2)
            collided = _hits(path, obstacles[part, :S], contact[part, :S])  # (a, M, S)
            to_goal = (path - goal[part, None, None]).norm(dim=-1)
            if S < H:
                later, _ = self._segment(path[:, :, None, -1], theta[:, :, None], grid[part, None], H - S, wall)
                later = later.reshape(a, C, H - S, 2)
                collided = torch.cat(
                    [collided.repeat_interleave(M, dim=1), _hits(later, obstacles[part, S:], contact[part, S:])], dim=2
                )
                to_goal = torch.cat(
                    [to_goal.repeat_interleave(M, dim=1), (later - goal[part, None, None]).norm(dim=-1)], dim=2
                )
            kept = self._sequence(start[part], heading[part], previous[part], wall)[:, None]  # (a, 1, H, 2)
            collided = torch.cat([collided, _hits(kept, obstacles[part], contact[part])], dim=1)
            to_goal = torch.cat([to_goal, (kept - goal[part, None, None]).norm(dim=-1)], dim=1)
            choices.append(self._choose(collided, to_goal < goal_radius, to_goal[..., -1]))
        choice = torch.cat(choices)
        rows = torch.arange(A, device=choice.device)
        grid_choice = choice.clamp(max=C - 1)
        first, second = (grid_choice // M, grid_choice % M) if S < H else (grid_choice, grid_choice)
        steps = (torch.arange(H, device=choice.device) < S)[None, :, None]  # (1, H, 1): the first segment's
        chosen = torch.where(steps, grid[rows, first][:, None], grid[rows, second][:, None])
        return torch.where((choice == C)[:, None, None], previous, chosen)

    def _choose(self, collided: Tensor, reached: Tensor, final_distance: Tensor) -> Tensor:
        """(a,) index of the chosen candidate from (a, C, H) collisions and arrivals per step and the
        (a, C) distances to the goal after the horizon."""
        H = self.horizon
        ends = collided | reached
        ended = ends.any(dim=-1)
        end = torch.where(ended, ends.to(torch.uint8).argmax(dim=-1), torch.full_like(ended, H, dtype=torch.long))
        step = end.clamp(max=H - 1).unsqueeze(-1)
        by_collision = ended & collided.gather(-1, step).squeeze(-1)
        arrives = ended & ~by_collision
        first_collision = torch.where(by_collision, end, torch.full_like(end, H))  # H: none within the horizon
        arrival = torch.where(
            arrives, (end + 1).to(final_distance.dtype), H + final_distance / (self.robot.v_max * self.dt)
        )
        latest = first_collision == first_collision.amax(dim=-1, keepdim=True)
        return arrival.masked_fill(~latest, math.inf).argmin(dim=-1)

    def _grid(self, start: Tensor, goal: Tensor) -> Tensor:
        """(A, M, 2) the controls a segment may hold, for robots at ``start`` going to ``goal`` (A, 2) m:
        velocities m/s (standing last) or ``[v, omega]`` (see the module docstring)."""
        A, dtype, device = start.shape[0], start.dtype, start.device
        levels = torch.arange(1, self.speeds + 1, dtype=dtype, device=device) * (self.robot.v_max / self.speeds)
        if self.unicycle:
            v = torch.cat([-levels[:1], levels.new_zeros(1), levels])
            spread = (
                torch.linspace(-1.0, 1.0, self.turn_rates, dtype=dtype, device=device)
                if self.turn_rates > 1
                else torch.zeros(1, dtype=dtype, device=device)
            )
            return torch.cartesian_prod(v, spread * self.robot.omega_max).unsqueeze(0).expand(A, -1, -1)
        to_goal = goal - start
        bearing = torch.atan2(to_goal[:, 1], to_goal[:, 0])
        angles = bearing[:, None] + torch.arange(self.headings, dtype=dtype, device=device) * (
            2 * math.pi / self.headings
        )
        directions = torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1)  # (A, headings, 2)
        moving = (levels[None, :, None, None] * directions[:, None]).reshape(A, -1, 2)
        return torch.cat([moving, start.new_zeros(A, 1, 2)], dim=1)

    def _segment(
        self, position: Tensor, theta: Tensor, control: Tensor, steps: int, wall: float | None
    ) -> tuple[Tensor, Tensor]:
        """Positions (..., steps, 2) m after each of ``steps`` steps of the constant ``control``
        (..., 2) from ``position`` (..., 2) m and heading ``theta`` (...) rad (broadcast), and the
        heading (...) after them: the world's Euler steps in closed form (sums of the same terms),
        clamped to the walls (exactly the world's clamp for straight motion)."""
        k = torch.arange(steps, dtype=control.dtype, device=control.device)
        if self.unicycle:
            v, omega = control[..., 0], control[..., 1]
            angles = theta[..., None] + self.dt * omega[..., None] * k  # (..., steps): heading before each step
            moves = (self.dt * v)[..., None, None] * torch.stack([torch.cos(angles), torch.sin(angles)], dim=-1)
            path = position[..., None, :] + moves.cumsum(dim=-2)
            theta = torch.remainder(angles[..., -1] + self.dt * omega + math.pi, 2 * math.pi) - math.pi
        else:
            path = position[..., None, :] + (self.dt * (k + 1))[:, None] * control[..., None, :]
            theta = theta.expand(path.shape[:-2])
        return (path if wall is None else path.clamp(-wall, wall)), theta

    def _sequence(self, start: Tensor, heading: Tensor, controls: Tensor, wall: float | None) -> Tensor:
        """(a, horizon, 2) positions m after each step of the control sequences (a, horizon, 2) from
        ``start`` (a, 2) m and ``heading`` (a,) rad: the world's Euler steps in closed form, clamped
        to the walls."""
        if self.unicycle:
            turned = torch.cumsum(self.dt * controls[..., 1], dim=1)
            angles = heading[:, None] + turned - self.dt * controls[..., 1]  # the heading before each step
            moves = (self.dt * controls[..., 0])[..., None] * torch.stack([torch.cos(angles), torch.sin(angles)], -1)
        else:
            moves = self.dt * controls
        path = start[:, None] + moves.cumsum(dim=1)
        return path if wall is None else path.clamp(-wall, wall)
