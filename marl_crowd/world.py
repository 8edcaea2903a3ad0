"""The batched crowd world: B independent worlds of robots and pedestrians, stepped together.

Agents are ordered robots first (``0..R-1``) then pedestrians (``R..N-1``). A robot's episode
ends when it reaches its goal, collides (its disc touches or overlaps any other present agent's;
a robot's or a pedestrian's, recorded apart) or times out after ``max_steps`` steps of its own
episode; its :class:`~marl_crowd.metrics.EpisodeRecords` entry is emitted. Then, by default, the
robot is *removed* from its world (no longer an obstacle or observed); a world is done when all
its robots have ended, and the caller resets done worlds with ``reset(mask)`` while the other
worlds go on, so a batch never waits for its slowest world. With ``respawn_robots`` the robot
instead starts a new episode at once, from a new start to a new goal drawn by the scenario clear
of the agents present (:meth:`~marl_crowd.scenarios.Scenario.respawn_robots`), with its own step
counter, return and clearance restarted, and its world never waits; the world is done when its
round is (every robot has ended once since its reset; ``crowd_reset``, in
:class:`~marl_crowd.config.WorldConfig`), which cuts off respawned episodes. Pedestrians never end: each
one gets a new goal from the scenario when it reaches its current one.

The scenario (:mod:`marl_crowd.scenarios`) places the agents and sets the world's rules: when a
pedestrian has arrived, the walls, how the pedestrian motion noise is gated and clipped. A world
option, when set, wins over the scenario's rule (:attr:`CrowdWorld.wall_half_extent`...).

A scenario may replay a recorded crowd (``eth_ucy``, with ``pedestrian_policy="replay"``;
docs/real_crowds.md): then each world replays its own window of the recording, the pedestrians
enter and leave as recorded (``present``), :attr:`CrowdWorld.replay_ids` and
:attr:`CrowdWorld.replay_time` say which pedestrian each slot holds and when, and a robot that
replaces a recorded pedestrian has that walk's budget (:attr:`CrowdWorld.step_budget`).

All randomness of a world batch comes from one ``torch.Generator`` seeded with ``seed``: the same
seed, device and actions give the same run.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from marl_crowd.config import SWAPPABLE, WorldConfig, world_config
from marl_crowd.devices import check_device
from marl_crowd.drivers import build_drivers
from marl_crowd.fast_step import FUSED_MAX_WORLDS, FusedStep, unsupported
from marl_crowd.metrics import EpisodeRecords
from marl_crowd.policies.observation import (
    ObservationLayout,
    distances_to_others,
    pedestrian_observations,
    robot_observations,
    segment_lookahead_for,
)
from marl_crowd.policies.pedestrians import CrowdState
from marl_crowd.policies.robot_models import robot_model
from marl_crowd.real_crowds.replay import ReplayFrame, ReplayTable
from marl_crowd.real_crowds.scenario import EthUcy, ReplayPlacement
from marl_crowd.rules import RULES, Step
from marl_crowd.rules.social import COLUMNS as SOCIAL_COLUMNS
from marl_crowd.rules.social import restart as restart_social
from marl_crowd.scenarios import build_scenario, scenario_parts

#: The largest world seed: torch's generators hold 64 bits (larger seeds overflow, negative ones alias).
MAX_SEED = 2**64 - 1


@dataclass
class StepResult:
    """What one batched step returns.

    Attributes:
        observations: (B, R, D) robot observations after the step.
        rewards: (B, R) robot rewards of the step (0 for robots already removed).
        terminated: (B, R) bool, robots whose episode ended in this step by goal or collision.
        truncated: (B, R) bool, robots whose episode ended in this step by timeout.
        world_done: (B,) bool, worlds whose robots have all ended (reset them to go on); with
            ``respawn_robots``, worlds whose round is over (``crowd_reset``).
        episodes: the robot episodes that ended in this step.
        clearance: (B, R) metres from each robot's disc to the nearest other agent's disc.
        pedestrian_observations, pedestrian_rewards: (B, P_ext, Dp) and (B, P_ext) for the
            external pedestrians, else None.
    """

    observations: Tensor
    rewards: Tensor
    terminated: Tensor
    truncated: Tensor
    world_done: Tensor
    episodes: EpisodeRecords
    clearance: Tensor
    pedestrian_observations: Tensor | None = None
    pedestrian_rewards: Tensor | None = None


class CrowdWorld:
    """B worlds of ``config.num_robots`` robots and ``config.pedestrians.num`` pedestrians."""

    def __init__(self, num_worlds: int, config: WorldConfig, device: str | torch.device = "cpu", seed: int = 0) -> None:
        if not (isinstance(num_worlds, int) and num_worlds >= 1):
            raise ValueError(f"num_worlds must be an integer >= 1, got {num_worlds!r}")
        self.device = check_device(device)
        self.num_worlds = num_worlds
        self.generator = torch.Generator(device=self.device)
        self.seed(seed)
        self._build(config)
        self.reset()

    def _build(self, config: WorldConfig) -> None:
        """Allocate the state of ``config``'s agents and build their drivers."""
        self.config = config
        self.num_robots = config.num_robots
        self.num_pedestrians = config.pedestrians.num
        self.num_agents = self.num_robots + self.num_pedestrians
        self.robot_model = robot_model(config.robot.limits)
        # a single integrator reporting the authors' code's θ: pi/2 at reset, 0 after each step
        self.code_heading = not self.robot_model.steers and config.robot.heading == "code"
        self.layout = ObservationLayout(
            config.observation.num_obstacles,
            config.observation.frame,
            config.robot.model,
            num_robot_obstacles=config.observation.num_robot_obstacles,
            num_segment_points=config.observation.num_segment_points,
            scan_beams=config.observation.scan_beams,
            robot_intent=config.observation.robot_intent,
            segment_lookahead=(
                segment_lookahead_for(self.robot_model.velocity_model, config.robot.lookahead)
                if config.observation.num_segment_points
                else 0.0
            ),
        )
        self.respawns_robots = bool(config.respawn_robots)  # None (the caller's protocol) is off in the world
        if len(scenario_parts(config.scenario)) > 1:
            raise ValueError(
                f"scenario {config.scenario!r} is a mix: a CrowdWorld holds one scenario; a mix trains "
                "through marl_crowd.vec_env (a WorldMix: each scenario steps its share of the worlds)"
            )
        self.scenario = build_scenario(config.scenario, config.scenario_config, self.device)
        # a recording the scenario replays: the table of its slots at this dt (None: no replay)
        self.replay: ReplayTable | None = self.scenario.table if isinstance(self.scenario, EthUcy) else None
        self.drivers = build_drivers(config.pedestrians.drivers, config.pedestrians, self.device)
        external = [group.index for group in self.drivers if group.policy is None]
        self.external_index = external[0] if external else torch.zeros(0, dtype=torch.long, device=self.device)
        self.external_pedestrians = bool(external)
        self._fused: FusedStep | None = None  # built at the first fused step (marl_crowd.fast_step)

        B, R, N = self.num_worlds, self.num_robots, self.num_agents
        zeros = lambda *shape: torch.zeros(*shape, device=self.device)  # noqa: E731
        self.positions = zeros(B, N, 2)
        self.velocities = zeros(B, N, 2)
        self.headings = zeros(B, N)
        self.goals = zeros(B, N, 2)
        self.preferred_speeds = zeros(B, N)
        self.radii = torch.cat(
            [
                torch.full((B, R), config.robot.radius, device=self.device),
                torch.full((B, N - R), config.pedestrians.radius, device=self.device),
            ],
            dim=1,
        )
        self.present = torch.ones(B, N, dtype=torch.bool, device=self.device)
        self.steps = torch.zeros(B, dtype=torch.long, device=self.device)  # since the world's reset
        self.robot_steps = torch.zeros(B, R, dtype=torch.long, device=self.device)  # of each robot's episode
        # (B, R) bool: the robot has ended an episode since its world's last reset (crowd_reset "round")
        self.ended_in_round = torch.zeros(B, R, dtype=torch.bool, device=self.device)
        self.controls = zeros(B, R, 2)  # executed robot controls of the last step
        self.robot_state = zeros(B, R, self.robot_model.state_size)  # the robot model's extra state
        self.returns = zeros(B, R)
        self.discounts = zeros(B, R)
        self.min_clearance = zeros(B, R)
        self.social = zeros(B, R, SOCIAL_COLUMNS)  # the social metrics' sums (marl_crowd.rules.social)
        self.measure_disturbance = config.measure_disturbance
        # static geometry, set by the scenario at reset: (B, S, 2, 2) m segments and (B, S) bool real ones
        self.num_segments = self.scenario.max_segments
        self.static_segments = zeros(B, self.num_segments, 2, 2)
        self.static_segment_mask = torch.zeros(B, self.num_segments, dtype=torch.bool, device=self.device)
        # pedestrian routes of a scenario that plans them (Scenario.route_length W, else 0): (B, P, W, 2) m
        # waypoints after each current goal, right-aligned, the last (B, P) of them still ahead
        self.pedestrian_routes = zeros(B, N - R, self.scenario.route_length, 2)
        self.pedestrian_route_left = torch.zeros(B, N - R, dtype=torch.long, device=self.device)
        # a replay: each world's first row of the table, the id of the pedestrian its robot replaces (-1:
        # none), and (B,) long steps of each world's robot episode where the scenario sets them (else max_steps)
        self.replay_start = torch.zeros(B, dtype=torch.long, device=self.device)
        self.replay_removed = torch.full((B,), -1, dtype=torch.long, device=self.device)
        self.step_budget: Tensor | None = None

    def reconfigure(self, **kwargs: Any) -> Tensor:
        """Swap who the pedestrians are, then reset every world. Returns the observations.

        Takes the flat options of :data:`SWAPPABLE` (and ``preset``): pedestrian policy, count,
        radius, speed range, motion noise, scenario. Robot and observation settings stay, so a
        robot policy's spaces are untouched (a count above the observation's K only changes the
        world).
        """
        fixed = sorted(set(kwargs) - SWAPPABLE - {"preset"})
        if fixed:
            raise ValueError(
                f"reconfigure cannot change {fixed}: only {sorted(SWAPPABLE)} and 'preset' can be "
                "swapped without rebuilding the robot's spaces"
            )
        preset = kwargs.pop("preset", None)
        self._build(world_config(self.config, preset=preset, **kwargs))
        return self.reset()

    # ------------------------------------------------------------------ reset

    def seed(self, seed: int) -> None:
        """Restart the world batch's random stream (the next reset samples from it); ``seed`` is an
        integer from 0 to 2**64 - 1, what a torch generator holds."""
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= seed <= MAX_SEED:
            raise ValueError(f"seed must be an integer from 0 to 2**64 - 1 = {MAX_SEED}, got {seed!r}")
        self.generator.manual_seed(int(seed))

    def reset(self, mask: Tensor | None = None) -> Tensor:
        """Reset the worlds in ``mask`` ((B,) bool; None = all). Returns all robot observations (B, R, D)."""
        if mask is None:
            mask = torch.ones(self.num_worlds, dtype=torch.bool, device=self.device)
        elif mask.shape != (self.num_worlds,) or mask.dtype != torch.bool:
            raise ValueError(
                f"reset mask must be a bool tensor of shape ({self.num_worlds},), got {tuple(mask.shape)} {mask.dtype}"
            )
        worlds = mask.nonzero().squeeze(1)
        n = worlds.numel()
        if n == 0:
            return self.observations()
        R, cfg = self.num_robots, self.config
        robot_r = self.radii[worlds, :R]
        placed: ReplayPlacement | None = None
        if isinstance(self.scenario, EthUcy):
            placed = self.scenario.place_replay(self.generator, robot_r, self.radii[worlds, R:])
            positions, goals = placed.positions, placed.goals
        elif self.num_segments:
            segments, segment_mask = self.scenario.geometry(self.generator, n)
            self.static_segments[worlds], self.static_segment_mask[worlds] = segments, segment_mask
            positions, goals = self.scenario.place(
                self.generator, robot_r, self.radii[worlds, R:], geometry=(segments, segment_mask)
            )
            if self.scenario.route_length:
                P = self.num_pedestrians
                first, waypoints, left = self.scenario.plan_routes(
                    self.generator,
                    positions[:, R:].reshape(-1, 2),
                    self.radii[worlds, R:].reshape(-1),
                    torch.arange(n, device=self.device).repeat_interleave(P),
                    segments,
                    segment_mask,
                )
                goals[:, R:] = first.reshape(n, P, 2)
                self.pedestrian_routes[worlds] = waypoints.reshape(n, P, self.scenario.route_length, 2)
                self.pedestrian_route_left[worlds] = left.reshape(n, P)
        else:
            positions, goals = self.scenario.place(self.generator, robot_r, self.radii[worlds, R:])
        low, high = cfg.pedestrians.speed_range
        speeds = torch.rand(n, self.num_pedestrians, generator=self.generator, device=self.device) * (high - low) + low

        self.positions[worlds] = positions
        self.goals[worlds] = goals
        self.headings[worlds] = self.initial_headings(positions, goals)
        self.velocities[worlds] = 0.0
        self.preferred_speeds[worlds] = torch.cat([torch.full_like(robot_r, cfg.robot.v_max), speeds], dim=1)
        self.present[worlds] = True
        if placed is not None:
            self._reset_replay(worlds, placed)
        self.steps[worlds] = 0
        self.robot_steps[worlds] = 0
        self.ended_in_round[worlds] = False
        self.controls[worlds] = 0.0
        self.robot_state[worlds] = 0.0
        self.returns[worlds] = 0.0
        self.discounts[worlds] = 1.0
        self.min_clearance[worlds] = self.robot_clearance()[worlds]
        restart_social(self, mask.unsqueeze(1).expand(-1, R))
        for group in self.drivers:
            if group.policy is not None:
                group.policy.reset(mask)
        return self.observations()

    def _reset_replay(self, worlds: Tensor, placed: ReplayPlacement) -> None:
        """The replay of ``worlds`` (n,) long starts at the rows ``placed`` says, its pedestrians as
        recorded there (present, velocities, headings)."""
        R, frame = self.num_robots, placed.frame
        self.replay_start[worlds], self.replay_removed[worlds] = placed.rows, placed.removed
        if placed.budget is not None:
            if self.step_budget is None:
                self.step_budget = torch.full_like(self.replay_start, self.config.max_steps)
            self.step_budget[worlds] = placed.budget
        self.present[worlds, R:] = frame.present
        self.velocities[worlds, R:] = frame.velocities
        self.headings[worlds, R:] = frame.headings

    def initial_headings(self, starts: Tensor, goals: Tensor) -> Tensor:
        """(n, N) rad headings at reset of agents at ``starts`` (n, N, 2) heading for ``goals``: the
        scenario's, the robots' pi/2 where the single integrator reports the code's θ."""
        headings = self.scenario.initial_headings(self.generator, starts, goals, self.num_robots)
        if self.code_heading:
            headings[:, : self.num_robots] = math.pi / 2
        return headings

    def set_state(self, **fields: Tensor) -> Tensor:
        """Overwrite parts of the state of all worlds, as at the start of an episode.

        Keyword arguments: any of ``positions``, ``velocities``, ``goals`` (B, N, 2),
        ``headings``, ``preferred_speeds`` (B, N), ``robot_state`` (B, R, S) (the robot model's
        extra state, e.g. the speed of ``unicycle_dynamic``). Step counters and episode records restart, every
        agent is present (a replaying world's recorded pedestrians: as recorded at its window's start, where the
        replay restarts). Used to script situations (tests, replays). Returns the observations.
        """
        allowed = {"positions", "velocities", "goals", "headings", "preferred_speeds", "robot_state"}
        unknown = sorted(set(fields) - allowed)
        if unknown:
            raise TypeError(f"set_state got unknown field(s) {unknown}; allowed: {sorted(allowed)}")
        for name, value in fields.items():
            current = getattr(self, name)
            value = torch.as_tensor(value, dtype=current.dtype, device=self.device)
            if value.shape != current.shape:
                raise ValueError(f"{name} must have shape {tuple(current.shape)}, got {tuple(value.shape)}")
            current.copy_(value)
        self.present[:] = True
        self.pedestrian_route_left[:] = 0  # scripted goals are walked to straight
        self.steps[:] = 0
        if self.replay is not None:  # recorded pedestrians are present as recorded, from the window's start
            self.present[:, self.num_robots :] = self.replay_frame(self.steps).present
        self.robot_steps[:] = 0
        self.ended_in_round[:] = False
        self.returns[:] = 0.0
        self.discounts[:] = 1.0
        self.min_clearance = self.robot_clearance()
        restart_social(self)
        return self.observations()

    # ------------------------------------------------------------------ queries

    def observations(self) -> Tensor:
        """(B, R, layout.size) robot observations of the current state."""
        return robot_observations(
            self.positions,
            self.velocities,
            self.headings,
            self.radii,
            self.goals,
            self.present,
            self.num_robots,
            self.layout,
            self.config.observation.sensing_radius,
            self.static_segments,
            self.static_segment_mask,
        )

    def pedestrian_observations(self) -> Tensor:
        """(B, P, 8 + 6 K_p) pedestrian observations of the current state."""
        cfg, R = self.config, self.num_robots
        return pedestrian_observations(
            self.positions,
            self.velocities,
            self.radii,
            self.present,
            self.goals[:, R:],
            self.preferred_speeds[:, R:],
            R,
            cfg.observation.pedestrian_neighbors,
            cfg.pedestrians.react_to_robots,
            cfg.observation.sensing_radius,
        )

    def robot_clearance(self) -> Tensor:
        """(B, R) metres between each robot's disc and the nearest other present agent's disc
        (inf when there is none); <= 0 is a collision."""
        return self._clearance(slice(0, self.num_robots))

    def robot_clearances(self) -> tuple[Tensor, Tensor, Tensor]:
        """(B, R) metres from each robot's disc to the nearest other present agent's disc, to the
        nearest other robot's and to the nearest pedestrian's (inf when there is none)."""
        gap, R = self._gaps(slice(0, self.num_robots)), self.num_robots
        to_pedestrians = gap[..., R:].amin(dim=-1) if self.num_pedestrians else torch.full_like(gap[..., 0], math.inf)
        return gap.amin(dim=-1), gap[..., :R].amin(dim=-1), to_pedestrians

    def _clearance(self, agents: slice) -> Tensor:
        return self._gaps(agents).amin(dim=-1)

    def _gaps(self, agents: slice) -> Tensor:
        """(B, A, N) metres between the discs of ``agents`` and of every other present agent (inf otherwise)."""
        dist, others = distances_to_others(self.positions, self.present, agents)
        gap = dist - self.radii[:, agents].unsqueeze(-1) - self.radii.unsqueeze(1)
        return gap.masked_fill(~others, float("inf"))

    def crowd_state(self) -> CrowdState:
        """The snapshot pedestrian models are driven with."""
        R = self.num_robots
        return CrowdState(
            self.positions,
            self.velocities,
            self.radii,
            self.present,
            self.goals[:, R:],
            self.preferred_speeds[:, R:],
            R,
            self.config.dt,
            self.static_segments if self.num_segments else None,
            self.static_segment_mask if self.num_segments else None,
        )

    # ------------------------------------------------------------------ replay

    def _replay_table(self) -> ReplayTable:
        if self.replay is None:
            raise ValueError(
                f"this world replays no recording (scenario {self.config.scenario!r}); a replaying world has "
                "scenario 'eth_ucy[scene=...]' and pedestrian_policy 'replay'"
            )
        return self.replay

    def replay_frame(self, steps: Tensor) -> ReplayFrame:
        """The recorded pedestrians of every world ``steps`` (B,) long steps after its reset: its
        first row plus the steps, held at its recording's empty last row once the recording ends."""
        table = self._replay_table()
        rows = torch.minimum(self.replay_start + steps, table.block_end[self.replay_start])
        return table.frame(rows, self.replay_removed, self.num_pedestrians)

    @property
    def replay_ids(self) -> Tensor:
        """(B, P) long: the id (in its file) of the recorded pedestrian each slot holds now, -1 for an
        empty slot (and for the pedestrian the robot replaces)."""
        return self.replay_frame(self.steps).ids

    @property
    def replay_time(self) -> Tensor:
        """(B,) float64 seconds since the first frame of each world's recording (its file)."""
        table = self._replay_table()
        return table.times[self.replay_start] + self.steps.double() * self.config.dt

    @property
    def replay_recording(self) -> Tensor:
        """(B,) long: which recording of the scene each world replays (an index of
        ``world.replay.scene.recordings``: univ has two files)."""
        return self._replay_table().recording[self.replay_start]

    # ------------------------------------------------------------------ rules
    # A world option left None follows the scenario's rule. They are resolved when read, never
    # written into the config, because ``reconfigure`` may swap the scenario.

    @property
    def pedestrian_goal_tolerance(self) -> Tensor:
        """(B, P) metres from its goal at which each pedestrian has arrived."""
        given, radii = self.config.pedestrians.goal_tolerance, self.radii[:, self.num_robots :]
        return self.scenario.arrival_tolerance(radii) if given is None else torch.full_like(radii, given)

    @property
    def wall_half_extent(self) -> float | None:
        """Metres: positions are clamped per axis to +/- this after each step (None: no walls)."""
        given = self.config.wall_half_extent
        return self.scenario.wall_half_extent if given is None else given

    @property
    def noise_goal_gate(self) -> float | None:
        """Pedestrian radii from its goal below which a pedestrian is not perturbed (None: no gate)."""
        given = self.config.motion_noise.goal_gate
        return self.scenario.noise_goal_gate if given is None else given

    @property
    def clip_noise_to_preferred_speed(self) -> bool:
        """Whether perturbed pedestrian velocities are clipped to the pedestrian's preferred speed."""
        given = self.config.motion_noise.clip_to_preferred_speed
        return self.scenario.clip_noise_to_preferred_speed if given is None else given

    # ------------------------------------------------------------------ step

    def step(self, robot_actions: Tensor, pedestrian_actions: Tensor | None = None) -> StepResult:
        """Advance all worlds by one ``dt``.

        Args:
            robot_actions: (B, R, 2) controls of the robot model (``self.robot_model``): [vx, vy]
                m/s (single integrator), [v m/s, omega rad/s] (unicycle), [a m/s^2, omega rad/s]
                (unicycle_dynamic); they saturate at the robot's limits, however large (a
                velocity at v_max in its direction). NaN or inf is a ValueError naming its index,
                and no agent moves.
            pedestrian_actions: (B, P_ext, 2) velocities m/s of the externally driven
                pedestrians (``external_index``, in order; they saturate at each pedestrian's
                preferred speed), or None when there are none.

        The step is the rules of :data:`marl_crowd.rules.RULES`, in order: their torch versions here,
        their numba twins on the fused step (:mod:`marl_crowd.fast_step`), which small batches of
        supported worlds take, equal bit for bit; ``config.step_path`` chooses.
        """
        if self._fused_path(robot_actions, pedestrian_actions):
            if self._fused is None:
                self._fused = FusedStep(self)
            return self._fused.step(robot_actions)
        step = Step(self.check_actions("robot_actions", robot_actions, self.num_robots), pedestrian_actions)
        for rule in RULES:
            rule.torch(self, step)
        return StepResult(
            observations=step.observations,
            rewards=step.rewards,
            terminated=step.terminated,
            truncated=step.timeout,
            world_done=step.world_done,
            episodes=step.episodes,
            clearance=step.clearance,
            pedestrian_observations=step.pedestrian_observations,
            pedestrian_rewards=step.pedestrian_rewards,
        )

    def _fused_path(self, robot_actions: Tensor, pedestrian_actions: Tensor | None) -> bool:
        """Whether this step takes the fused path: ``config.step_path`` and the world's support decide."""
        path = self.config.step_path
        if path == "batched" or pedestrian_actions is not None:
            return False
        if isinstance(robot_actions, Tensor) and robot_actions.requires_grad and torch.is_grad_enabled():
            if path == "fused":
                raise ValueError("step_path='fused' cannot step controls that need gradients; use 'auto'")
            return False
        if path == "fused":
            return True  # FusedStep raises, naming why, where it cannot
        return self.num_worlds <= FUSED_MAX_WORLDS and (self._fused is not None or unsupported(self) is None)

    def external_pedestrian_gaps(self) -> tuple[Tensor, Tensor]:
        """(B, P_ext) metres from each external pedestrian's disc to the nearest present robot's and
        to the nearest other pedestrian's (inf when there is none)."""
        gap, R = self._gaps(slice(self.num_robots, self.num_agents))[:, self.external_index], self.num_robots
        return gap[..., :R].amin(dim=-1), gap[..., R:].amin(dim=-1)

    def check_actions(self, name: str, actions: Tensor, count: int) -> Tensor:
        """``actions`` (B, count, 2) of the agents ``name`` names, on the world's device and dtype; a
        TypeError or ValueError naming ``name`` for another type, shape, dtype or a NaN / inf entry."""
        expected = (self.num_worlds, count, 2)
        if not isinstance(actions, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of shape {expected}, got {type(actions).__name__}")
        if tuple(actions.shape) != expected:
            agents = "num_robots" if name == "robot_actions" else "num_pedestrians"
            raise ValueError(
                f"{name} must have shape (num_worlds, {agents}, 2) = {expected}, got {tuple(actions.shape)}"
            )
        if not actions.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {actions.dtype}")
        if not bool(torch.isfinite(actions).all()):
            where = tuple(torch.nonzero(~torch.isfinite(actions))[0].tolist())
            raise ValueError(f"{name} must be finite; got NaN or inf at index {where}")
        return actions.to(device=self.device, dtype=self.positions.dtype)
