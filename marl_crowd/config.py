"""Typed configuration of a crowd world, with the paper's defaults (DESIGN.md, paper §V-A).

A world is configured by one :class:`WorldConfig` tree. ``make_world`` and ``parallel_env`` take
the same flat keyword arguments (``num_pedestrians=30``, ``robot_model="unicycle"``...), mapped
onto the tree by :data:`FLAT_FIELDS`; the same table generates the command-line options of the
scripts, so a knob has one name everywhere. Every value is validated where it is set, and an
error names the field and what is allowed.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from policies.pedestrians.orca import ORCAConfig
from policies.pedestrians.sfm import SocialForceConfig

ROBOT_MODELS = ("single_integrator", "unicycle")
OBSERVATION_FRAMES = ("world", "robot")


def _require(condition: bool, name: str, allowed: str, value: Any) -> None:
    if not condition:
        raise ValueError(f"{name} must be {allowed}, got {value!r}")


@dataclass
class RobotConfig:
    """A robot: ``single_integrator`` (u = [vx, vy]) or ``unicycle`` (u = [v, omega]).

    ``goal_tolerance`` and ``min_start_goal_distance`` default (None) to the paper's per-model
    values: 0.3 m / 8 m for the single integrator, 0.6 m / 6 m for the unicycle; read the values
    in force from :attr:`goal_radius` and :attr:`start_goal_distance`.
    """

    model: str = "single_integrator"
    radius: float = 0.3
    v_max: float = 1.5
    omega_max: float = 1.5
    lookahead: float = 0.2
    goal_tolerance: float | None = None
    min_start_goal_distance: float | None = None

    def __post_init__(self) -> None:
        _require(self.model in ROBOT_MODELS, "robot.model", f"one of {ROBOT_MODELS}", self.model)
        _require(self.radius > 0, "robot.radius", "> 0 metres", self.radius)
        _require(self.v_max > 0, "robot.v_max", "> 0 m/s", self.v_max)
        _require(self.omega_max > 0, "robot.omega_max", "> 0 rad/s", self.omega_max)
        _require(self.lookahead >= 0, "robot.lookahead", ">= 0 metres", self.lookahead)
        _require(self.goal_radius > 0, "robot.goal_tolerance", "> 0 metres", self.goal_tolerance)
        _require(self.start_goal_distance >= 0, "robot.min_start_goal_distance", ">= 0 metres",
                 self.min_start_goal_distance)

    @property
    def goal_radius(self) -> float:
        """Metres from the goal at which the robot has arrived."""
        if self.goal_tolerance is not None:
            return self.goal_tolerance
        return 0.3 if self.model == "single_integrator" else 0.6

    @property
    def start_goal_distance(self) -> float:
        """Smallest start-goal distance of a robot at reset (metres)."""
        if self.min_start_goal_distance is not None:
            return self.min_start_goal_distance
        return 8.0 if self.model == "single_integrator" else 6.0


@dataclass
class MotionNoiseConfig:
    """The 3-mode GMM that perturbs every executed pedestrian velocity (and the safety oracle).

    Mode 0 keeps the nominal direction; modes 1 and 2 rotate it by +/- atan(lateral_ratio),
    keeping the speed; each mode adds isotropic Gaussian noise of its std (m/s).
    """

    enabled: bool = True
    weights: tuple[float, ...] = (0.6, 0.2, 0.2)
    stds: tuple[float, ...] = (0.1, 0.2, 0.2)
    lateral_ratio: float = 0.3

    def __post_init__(self) -> None:
        self.weights, self.stds = tuple(self.weights), tuple(self.stds)
        _require(len(self.weights) == 3, "motion_noise.weights", "3 values (forward, left, right)", self.weights)
        _require(len(self.stds) == 3, "motion_noise.stds", "3 values (forward, left, right)", self.stds)
        _require(all(w >= 0 for w in self.weights), "motion_noise.weights", "non-negative", self.weights)
        _require(abs(sum(self.weights) - 1.0) < 1e-6, "motion_noise.weights", "summing to 1", self.weights)
        _require(all(s >= 0 for s in self.stds), "motion_noise.stds", "non-negative m/s", self.stds)
        _require(self.lateral_ratio >= 0, "motion_noise.lateral_ratio", ">= 0", self.lateral_ratio)

    @property
    def mode_angles(self) -> tuple[float, float, float]:
        """Rotation of each mode's mean from the nominal direction (rad)."""
        angle = math.atan(self.lateral_ratio)
        return (0.0, angle, -angle)


@dataclass
class PedestrianConfig:
    """Pedestrians: count, size, speed range and the model that drives them.

    ``policy`` names the driver of every pedestrian: ``"sfm"`` (Social Force), ``"external"``
    (actions come through the env's ``step``, so a MARL library can learn them), another
    registered model, a learned-pedestrian checkpoint path, a mixture ``{"sfm": 0.5, "orca":
    0.5}`` or one name per pedestrian (see :mod:`marl_crowd.drivers`); :attr:`drivers` lists the
    driver of each pedestrian.
    """

    num: int = 20
    radius: float = 0.4
    speed_range: tuple[float, float] = (0.5, 1.5)
    policy: str | dict[str, float] | tuple[str, ...] = "sfm"
    react_to_robots: bool = False
    goal_tolerance: float = 0.3
    sfm: SocialForceConfig = field(default_factory=SocialForceConfig)
    orca: ORCAConfig = field(default_factory=ORCAConfig)

    def __post_init__(self) -> None:
        from marl_crowd.drivers import assignment  # the driver registry imports this module's users

        self.speed_range = tuple(self.speed_range)
        _require(isinstance(self.num, int) and self.num >= 0, "pedestrians.num", "an integer >= 0", self.num)
        _require(self.radius > 0, "pedestrians.radius", "> 0 metres", self.radius)
        lo, hi = self.speed_range
        _require(0 < lo <= hi, "pedestrians.speed_range", "(low, high) m/s with 0 < low <= high", self.speed_range)
        if isinstance(self.policy, list):
            self.policy = tuple(self.policy)
        self.drivers = assignment(self.policy, self.num)
        _require(self.goal_tolerance > 0, "pedestrians.goal_tolerance", "> 0 metres", self.goal_tolerance)


@dataclass
class RewardConfig:
    """The paper's reward: +10 goal, -20 collision, otherwise 2 (d_{k-1} - d_k).

    The unicycle adds ``-rotation_weight (omega dt)^2`` and ``-backward_weight |v|`` for v < 0
    (the paper's alpha_s, alpha_b; their values are not given there). ``scale`` multiplies the
    whole robot reward (the paper's code uses 0.1); ``discomfort_*`` add the code's penalty
    ``discomfort_weight * (clearance - discomfort_distance) * dt`` when a pedestrian is closer
    than ``discomfort_distance`` (off by default). Pedestrian rewards (for learned pedestrians):
    the same progress term, a bonus at each goal, a penalty per step in contact.
    """

    goal: float = 10.0
    collision: float = -20.0
    progress_weight: float = 2.0
    rotation_weight: float = 1.0
    backward_weight: float = 0.5
    scale: float = 1.0
    discomfort_distance: float = 0.0
    discomfort_weight: float = 0.0
    pedestrian_goal: float = 1.0
    pedestrian_collision: float = -1.0

    def __post_init__(self) -> None:
        _require(self.rotation_weight >= 0, "reward.rotation_weight", ">= 0", self.rotation_weight)
        _require(self.backward_weight >= 0, "reward.backward_weight", ">= 0", self.backward_weight)
        _require(self.scale > 0, "reward.scale", "> 0", self.scale)
        _require(self.discomfort_distance >= 0, "reward.discomfort_distance", ">= 0 metres", self.discomfort_distance)
        _require(self.discomfort_weight >= 0, "reward.discomfort_weight", ">= 0", self.discomfort_weight)


@dataclass
class ObservationConfig:
    """The robot sees the K nearest present agents within ``sensing_radius`` (paper: K = 1).

    ``frame="robot"`` expresses obstacle positions and velocities relative to the robot, rotated
    by its heading; ``"world"`` (the paper's) keeps world coordinates. Pedestrians (when learned)
    see ``pedestrian_neighbors`` nearest agents in their own frame.
    """

    num_obstacles: int = 1
    sensing_radius: float = 5.0
    frame: str = "world"
    pedestrian_neighbors: int = 4

    def __post_init__(self) -> None:
        _require(isinstance(self.num_obstacles, int) and self.num_obstacles >= 1, "observation.num_obstacles",
                 "an integer >= 1", self.num_obstacles)
        _require(self.sensing_radius > 0, "observation.sensing_radius", "> 0 metres", self.sensing_radius)
        _require(self.frame in OBSERVATION_FRAMES, "observation.frame", f"one of {OBSERVATION_FRAMES}", self.frame)
        _require(isinstance(self.pedestrian_neighbors, int) and self.pedestrian_neighbors >= 1,
                 "observation.pedestrian_neighbors", "an integer >= 1", self.pedestrian_neighbors)


@dataclass
class WorldConfig:
    """A crowd world: ``arena_size`` x ``arena_size`` metres centred on the origin."""

    num_robots: int = 1
    scenario: str = "random"
    arena_size: float = 12.0
    dt: float = 0.1
    max_steps: int = 400
    discount: float = 0.99
    robot: RobotConfig = field(default_factory=RobotConfig)
    pedestrians: PedestrianConfig = field(default_factory=PedestrianConfig)
    motion_noise: MotionNoiseConfig = field(default_factory=MotionNoiseConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)

    def __post_init__(self) -> None:
        from marl_crowd.scenarios import SCENARIOS

        _require(isinstance(self.num_robots, int) and self.num_robots >= 1, "num_robots", "an integer >= 1",
                 self.num_robots)
        _require(self.scenario in SCENARIOS, "scenario", f"one of {sorted(SCENARIOS)}", self.scenario)
        _require(self.arena_size > 0, "arena_size", "> 0 metres", self.arena_size)
        _require(self.dt > 0, "dt", "> 0 seconds", self.dt)
        _require(isinstance(self.max_steps, int) and self.max_steps >= 1, "max_steps", "an integer >= 1",
                 self.max_steps)
        _require(0 < self.discount <= 1, "discount", "in (0, 1]", self.discount)
        diagonal = self.arena_size * math.sqrt(2.0)
        _require(self.robot.start_goal_distance < 0.9 * diagonal, "robot.min_start_goal_distance",
                 f"< 0.9 x the arena diagonal ({0.9 * diagonal:.2f} m)", self.robot.start_goal_distance)
        self._check_density()

    def _check_density(self) -> None:
        # Random sequential placement of discs jams at ~55 % coverage; stay well under it so that
        # placement succeeds in a few draws instead of failing deep inside a reset.
        gap = PLACEMENT_GAP
        disc = lambda r: math.pi * (r + gap / 2) ** 2  # noqa: E731
        covered = self.pedestrians.num * disc(self.pedestrians.radius) + self.num_robots * disc(self.robot.radius)
        limit = 0.35 * self.arena_size**2
        if covered > limit:
            max_peds = int((limit - self.num_robots * disc(self.robot.radius)) / disc(self.pedestrians.radius))
            raise ValueError(
                f"pedestrians.num={self.pedestrians.num} with pedestrians.radius={self.pedestrians.radius} does not "
                f"fit a {self.arena_size} m arena: at most {max(max_peds, 0)} pedestrians of that radius can be placed "
                f"(agents may cover at most 35 % of the arena)"
            )


#: Free space kept between agents when they are placed at reset (metres).
PLACEMENT_GAP = 0.1

#: Flat keyword argument -> (path in WorldConfig). Shared by make_world, parallel_env and the CLI.
FLAT_FIELDS: dict[str, str] = {
    "num_robots": "num_robots",
    "scenario": "scenario",
    "arena_size": "arena_size",
    "dt": "dt",
    "max_steps": "max_steps",
    "discount": "discount",
    "robot_model": "robot.model",
    "robot_radius": "robot.radius",
    "v_max": "robot.v_max",
    "omega_max": "robot.omega_max",
    "lookahead": "robot.lookahead",
    "goal_tolerance": "robot.goal_tolerance",
    "min_start_goal_distance": "robot.min_start_goal_distance",
    "num_pedestrians": "pedestrians.num",
    "pedestrian_radius": "pedestrians.radius",
    "pedestrian_speed_range": "pedestrians.speed_range",
    "pedestrian_policy": "pedestrians.policy",
    "pedestrians_react_to_robots": "pedestrians.react_to_robots",
    "sfm_ki": "pedestrians.sfm.ki",
    "sfm_a": "pedestrians.sfm.a",
    "sfm_b": "pedestrians.sfm.b",
    "orca_neighbor_dist": "pedestrians.orca.neighbor_dist",
    "orca_max_neighbors": "pedestrians.orca.max_neighbors",
    "orca_time_horizon": "pedestrians.orca.time_horizon",
    "orca_safety_space": "pedestrians.orca.safety_space",
    "orca_robot_responsibility": "pedestrians.orca.robot_responsibility",
    "motion_noise": "motion_noise.enabled",
    "gmm_weights": "motion_noise.weights",
    "gmm_stds": "motion_noise.stds",
    "gmm_lateral_ratio": "motion_noise.lateral_ratio",
    "reward_scale": "reward.scale",
    "rotation_weight": "reward.rotation_weight",
    "backward_weight": "reward.backward_weight",
    "discomfort_distance": "reward.discomfort_distance",
    "discomfort_weight": "reward.discomfort_weight",
    "num_obstacles": "observation.num_obstacles",
    "sensing_radius": "observation.sensing_radius",
    "observation_frame": "observation.frame",
    "pedestrian_neighbors": "observation.pedestrian_neighbors",
}


#: Flat options that can change between episodes without touching the robot's spaces.
SWAPPABLE = frozenset({"num_pedestrians", "pedestrian_radius", "pedestrian_speed_range", "pedestrian_policy",
                       "pedestrians_react_to_robots", "motion_noise", "gmm_weights", "gmm_stds", "gmm_lateral_ratio",
                       "scenario"})


def world_config(config: WorldConfig | None = None, preset: str | None = None, **kwargs: Any) -> WorldConfig:
    """Build a validated :class:`WorldConfig` from an optional base, an optional named preset
    (:data:`marl_crowd.presets.PRESETS`) and flat keyword arguments (which win over the preset)."""
    if preset is not None:
        from marl_crowd.presets import preset_options

        kwargs = {**preset_options(preset), **kwargs}
    unknown = sorted(set(kwargs) - set(FLAT_FIELDS))
    if unknown:
        raise TypeError(f"unknown world option(s) {unknown}; allowed: {sorted(FLAT_FIELDS)}")
    tree = dataclasses.asdict(config or WorldConfig())
    for key, value in kwargs.items():
        *parents, leaf = FLAT_FIELDS[key].split(".")
        node = tree
        for parent in parents:
            node = node[parent]
        node[leaf] = value
    return _build(WorldConfig, tree)


def _build(cls: type, values: dict) -> Any:
    # Rebuild nested dataclasses bottom-up so every __post_init__ validates the final values.
    kwargs = {}
    for f in dataclasses.fields(cls):
        value = values[f.name]
        if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory):
            value = _build(f.default_factory, value)
        kwargs[f.name] = value
    return cls(**kwargs)


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """Add one ``--flat-name`` option per entry of :data:`FLAT_FIELDS` (defaults: the paper's)."""
    defaults = dataclasses.asdict(WorldConfig())
    group = parser.add_argument_group("world")
    for key, path in FLAT_FIELDS.items():
        default = defaults
        for part in path.split("."):
            default = default[part]
        option = "--" + key.replace("_", "-")
        if isinstance(default, bool):
            group.add_argument(option, dest=key, type=parse_bool, default=None, metavar="{true,false}",
                               help=f"default {default}")
        elif isinstance(default, tuple):
            group.add_argument(option, dest=key, type=float, nargs=len(default), default=None,
                               help=f"default {' '.join(map(str, default))}")
        else:
            kind = type(default) if default is not None else float
            group.add_argument(option, dest=key, type=kind, default=None, help=f"default {default}")


def world_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The flat world options the user set on the command line (unset ones keep the defaults)."""
    return {k: v for k, v in vars(args).items() if k in FLAT_FIELDS and v is not None}


def parse_bool(text: str) -> bool:
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
