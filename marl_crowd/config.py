"""Typed configuration of a crowd world, with the defaults of the paper's code (docs/design.md).

The default world is the one the paper's code simulates, the world that produced the paper's
Table I (:class:`~marl_crowd.scenarios.PaperScenario`; robot limits and sensing of that code). The
former uniform world stays by name: ``preset="uniform"``.

A world is configured by one :class:`WorldConfig` tree. ``make_world`` and ``parallel_env`` take
the same flat keyword arguments (``num_pedestrians=30``, ``robot_model="unicycle"``...), mapped
onto the tree by :data:`FLAT_FIELDS`; the same table generates the command-line options of the
scripts, so a knob has one name everywhere. Every value is validated where it is set, and an
error (:class:`FieldError`) names the field and what is allowed: by its dotted path when the tree
is built directly, by the flat option the user typed when it comes through :func:`world_config`.

The registries the config validates against (:mod:`marl_crowd.scenarios`,
:mod:`marl_crowd.pedestrians`, :mod:`marl_crowd.drivers`) do not import this module.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, cast

import torch

from marl_crowd.drivers import assignment
from marl_crowd.policies.observation import OBSERVATION_FRAMES
from marl_crowd.policies.obstacle_motion import ROBOT_GMM_STDS
from marl_crowd.policies.pedestrians.orca import ORCAConfig
from marl_crowd.policies.pedestrians.sfm import SocialForceConfig
from marl_crowd.policies.registry import split_options
from marl_crowd.policies.robot_models import ROBOT_MODELS, RobotLimits
from marl_crowd.presets import preset_options
from marl_crowd.safety.gmm import PAPER_GMM_LATERAL_RATIO, PAPER_GMM_STDS, PAPER_GMM_WEIGHTS
from marl_crowd.scenarios import (
    PLACEMENT_GAP,
    SCENARIOS,
    EthUcy,
    Scenario,
    ScenarioConfig,
    build_scenario,
    scenario_name,
    scenario_parts,
)


class FieldError(ValueError):
    """A bad value of the WorldConfig fields ``paths`` (dotted, e.g. ``"pedestrians.num"``).

    ``describe(*names)`` writes the message with each field called by the name given: its path
    by default; with ``names`` (path -> flat option), the name the user typed, the paths then
    following in parentheses.
    """

    def __init__(
        self, paths: tuple[str, ...], describe: Callable[..., str], names: Mapping[str, str] | None = None
    ) -> None:
        self.paths, self.describe = paths, describe
        if names is None:
            message = describe(*paths)
        else:
            fields = "field" if len(paths) == 1 else "fields"
            message = f"{describe(*(names.get(p, p) for p in paths))} (WorldConfig {fields} {', '.join(paths)})"
        super().__init__(message)

    def named(self, names: Mapping[str, str]) -> FieldError:
        """The same error, calling each field ``names[path]`` where it has one."""
        return FieldError(self.paths, self.describe, names)


def _require(condition: bool, path: str, allowed: str, value: Any) -> None:
    if not condition:
        raise FieldError((path,), lambda name: f"{name} must be {allowed}, got {value!r}")


# Type checks come first in each condition (``_real(x) and x > 0``), so that a value of the wrong
# type is refused by name instead of failing inside a comparison.
def _real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)  # a bool is a flag


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _finite(value: Any) -> bool:
    # inf passes every comparison with a bound (inf > 0), so each number is checked finite by name
    return _real(value) and math.isfinite(value)


def _reals(value: Any, count: int) -> bool:
    """``count`` finite numbers."""
    return isinstance(value, (tuple, list)) and len(value) == count and all(_finite(v) for v in value)


def option(
    name: str | None = None, *, swappable: bool = False, policy_world: bool = False, layout: str | None = None
) -> dict[str, Any]:
    """The ``metadata`` of a WorldConfig field that is a world option (:data:`FLAT_FIELDS`): its flat
    name (default: the field's own), whether it is :data:`SWAPPABLE` between episodes, whether a
    trained policy depends on it (``policy_world``, :data:`marl_crowd.controllers.POLICY_WORLD_OPTIONS`)
    and the key of the observation layout it sets (``layout``,
    :data:`marl_crowd.controllers.LAYOUT_OPTIONS`). The model blocks of ``policies/`` (which cannot
    import this module) mark theirs ``{"flat": True}``: the block's ``flat_prefix`` plus the field's name."""
    metadata: dict[str, Any] = {"flat": name or True}
    if swappable:
        metadata["swappable"] = True
    if policy_world:
        metadata["policy_world"] = True
    if layout is not None:
        metadata["layout"] = layout
    return metadata


def _scenario_known(spec: str) -> bool:
    """Whether ``spec`` names a scenario of :data:`SCENARIOS`, or a mix of them separated by commas
    (their options are checked by building them)."""
    try:
        return all(scenario_name(part) in SCENARIOS for part in scenario_parts(spec))
    except ValueError:  # brackets that are no options
        return False


#: What a single-integrator robot reports as its heading θ (``RobotConfig.heading``, docs/fidelity.md).
ROBOT_HEADINGS = ("velocity", "code")


@dataclass
class RobotConfig:
    """A robot of a model of :data:`marl_crowd.policies.robot_models.ROBOT_MODELS`:
    ``single_integrator`` (u = [vx, vy]), ``unicycle`` (u = [v, omega]) or ``unicycle_dynamic``
    (u = [a, omega], the speed kept between steps, ``|a| <= acceleration_max`` m/s^2).

    ``goal_tolerance`` and ``min_start_goal_distance`` default (None) to the model's values (the
    paper's): 0.3 m / 8 m for the single integrator, 0.6 m / 6 m for the unicycles; read the values
    in force from :attr:`goal_radius` and :attr:`start_goal_distance`.

    ``heading`` (:data:`ROBOT_HEADINGS`): the heading θ a single integrator has, and shows in its
    observation. ``"velocity"`` (the default for now): the direction of the executed velocity,
    kept while the robot stands still, from the scenario's heading at reset. ``"code"``: what the
    authors' simulator reports (``crowd_sim/env/social_nav.py``, ``_update_robot_state``), π/2 at
    reset and 0.0 after every step. θ moves nothing (a single integrator's dynamics ignore it); it
    changes the observation only (and, with ``observation_frame="robot"``, the frame). The
    unicycle integrates its heading either way. The default becomes ``"code"`` once the learned
    single-integrator results are re-made with it (issue 25; docs/fidelity.md).
    """

    model: str = field(
        default="single_integrator", metadata=option("robot_model", policy_world=True, layout="robot_model")
    )
    radius: float = field(default=0.3, metadata=option("robot_radius", policy_world=True))
    v_max: float = field(default=1.5, metadata=option("v_max", policy_world=True))
    omega_max: float = field(default=math.pi / 2, metadata=option("omega_max", policy_world=True))
    lookahead: float = field(default=0.2, metadata=option("lookahead", policy_world=True))
    acceleration_max: float = field(default=3.0, metadata=option("acceleration_max"))
    goal_tolerance: float | None = field(default=None, metadata=option("goal_tolerance"))
    min_start_goal_distance: float | None = field(default=None, metadata=option("min_start_goal_distance"))
    heading: str = field(default="velocity", metadata=option("robot_heading", policy_world=True))

    def __post_init__(self) -> None:
        _require(
            isinstance(self.model, str) and self.model in ROBOT_MODELS,
            "robot.model",
            f"one of {tuple(ROBOT_MODELS)}",
            self.model,
        )
        _require(
            isinstance(self.heading, str) and self.heading in ROBOT_HEADINGS,
            "robot.heading",
            f"one of {ROBOT_HEADINGS} (the single integrator's theta: the velocity's direction, or the authors' "
            "code's pi/2 at reset and 0 after each step)",
            self.heading,
        )
        _require(_finite(self.radius) and self.radius > 0, "robot.radius", "a number > 0 metres (finite)", self.radius)
        _require(_finite(self.v_max) and self.v_max > 0, "robot.v_max", "a number > 0 m/s (finite)", self.v_max)
        _require(
            _finite(self.omega_max) and self.omega_max > 0,
            "robot.omega_max",
            "a number > 0 rad/s (finite)",
            self.omega_max,
        )
        _require(
            _finite(self.lookahead) and self.lookahead >= 0,
            "robot.lookahead",
            "a number >= 0 metres (finite)",
            self.lookahead,
        )
        _require(
            _finite(self.acceleration_max) and self.acceleration_max > 0,
            "robot.acceleration_max",
            "a number > 0 m/s^2 (finite)",
            self.acceleration_max,
        )
        _require(
            self.goal_tolerance is None or (_finite(self.goal_tolerance) and self.goal_tolerance > 0),
            "robot.goal_tolerance",
            "None (the model's default) or a number > 0 metres (finite)",
            self.goal_tolerance,
        )
        _require(
            self.min_start_goal_distance is None
            or (_finite(self.min_start_goal_distance) and self.min_start_goal_distance >= 0),
            "robot.min_start_goal_distance",
            "None (the model's default) or a number >= 0 metres (finite)",
            self.min_start_goal_distance,
        )

    @property
    def goal_radius(self) -> float:
        """Metres from the goal at which the robot has arrived."""
        if self.goal_tolerance is not None:
            return self.goal_tolerance
        return ROBOT_MODELS[self.model].goal_radius

    @property
    def start_goal_distance(self) -> float:
        """Smallest start-goal distance of a robot at reset (metres)."""
        if self.min_start_goal_distance is not None:
            return self.min_start_goal_distance
        return ROBOT_MODELS[self.model].start_goal_distance

    @property
    def limits(self) -> RobotLimits:
        """The limits the robot model and the controllers read."""
        return RobotLimits(self.model, self.radius, self.v_max, self.omega_max, self.lookahead, self.acceleration_max)


def _check_gmm(gmm: Any, path: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Check the ``weights``, ``stds`` and ``lateral_ratio`` of a 3-mode GMM config at ``path``;
    returns its weights and stds as tuples."""
    _require(_reals(gmm.weights, 3), f"{path}.weights", "3 finite numbers (forward, left, right)", gmm.weights)
    _require(_reals(gmm.stds, 3), f"{path}.stds", "3 finite numbers (forward, left, right)", gmm.stds)
    weights, stds = tuple(gmm.weights), tuple(gmm.stds)
    _require(all(w >= 0 for w in weights), f"{path}.weights", "non-negative", weights)
    _require(abs(sum(weights) - 1.0) < 1e-6, f"{path}.weights", "summing to 1", weights)
    _require(all(s >= 0 for s in stds), f"{path}.stds", "non-negative m/s", stds)
    _require(
        _finite(gmm.lateral_ratio) and gmm.lateral_ratio >= 0,
        f"{path}.lateral_ratio",
        "a number >= 0 (finite)",
        gmm.lateral_ratio,
    )
    return weights, stds


@dataclass
class MotionNoiseConfig:
    """The 3-mode GMM that perturbs every executed pedestrian velocity (and the safety oracle).

    Mode 0 keeps the nominal direction; modes 1 and 2 rotate it by +/- atan(lateral_ratio),
    keeping the speed; each mode adds isotropic Gaussian noise of its std (m/s).

    ``goal_gate`` (in pedestrian radii: only pedestrians at least that far from their goal are
    perturbed, the others walk their nominal velocity) and ``clip_to_preferred_speed`` default
    (None) to the scenario's rule: the paper scenario gates at 2 radii and clips, the others
    perturb everyone and do not clip.
    """

    enabled: bool = field(default=True, metadata=option("motion_noise", swappable=True))
    weights: tuple[float, ...] = field(default=PAPER_GMM_WEIGHTS, metadata=option("gmm_weights", swappable=True))
    stds: tuple[float, ...] = field(default=PAPER_GMM_STDS, metadata=option("gmm_stds", swappable=True))
    lateral_ratio: float = field(default=PAPER_GMM_LATERAL_RATIO, metadata=option("gmm_lateral_ratio", swappable=True))
    goal_gate: float | None = field(default=None, metadata=option("gmm_goal_gate", swappable=True))
    clip_to_preferred_speed: bool | None = field(
        default=None, metadata=option("gmm_clip_to_preferred_speed", swappable=True)
    )

    def __post_init__(self) -> None:
        _require(isinstance(self.enabled, bool), "motion_noise.enabled", "True or False", self.enabled)
        self.weights, self.stds = _check_gmm(self, "motion_noise")
        _require(
            self.goal_gate is None or (_finite(self.goal_gate) and self.goal_gate >= 0),
            "motion_noise.goal_gate",
            "None (the scenario's rule) or a number >= 0 (pedestrian radii, finite)",
            self.goal_gate,
        )
        _require(
            self.clip_to_preferred_speed is None or isinstance(self.clip_to_preferred_speed, bool),
            "motion_noise.clip_to_preferred_speed",
            "None (the scenario's rule), True or False",
            self.clip_to_preferred_speed,
        )

    @property
    def mode_angles(self) -> tuple[float, float, float]:
        """Rotation of each mode's mean from the nominal direction (rad)."""
        angle = math.atan(self.lateral_ratio)
        return (0.0, angle, -angle)


@dataclass
class RobotGMMConfig:
    """The constant-velocity GMM a robot's safety layer predicts *another robot* with (the
    observation's robot slots, ``observation.num_robot_obstacles``): the modes of
    :class:`MotionNoiseConfig` (forward, left, right), by default the paper's pedestrian GMM with
    its stds scaled by :data:`marl_crowd.policies.obstacle_motion.ROBOT_GMM_STD_SCALE` (0.5). A model of the
    safety layer only: robots are not perturbed in the world."""

    weights: tuple[float, ...] = field(default=PAPER_GMM_WEIGHTS, metadata=option("robot_gmm_weights"))
    stds: tuple[float, ...] = field(default=ROBOT_GMM_STDS, metadata=option("robot_gmm_stds"))
    lateral_ratio: float = field(default=PAPER_GMM_LATERAL_RATIO, metadata=option("robot_gmm_lateral_ratio"))

    def __post_init__(self) -> None:
        self.weights, self.stds = _check_gmm(self, "robot_gmm")


@dataclass
class PedestrianConfig:
    """Pedestrians: count, size, speed range and the model that drives them.

    ``policy`` names the driver of every pedestrian: ``"sfm"`` (Social Force), ``"external"``
    (actions come through the env's ``step``, so a MARL library can learn them), another
    registered model, a learned-pedestrian checkpoint path, a mixture ``{"sfm": 0.5, "orca":
    0.5}`` or one name per pedestrian (see :mod:`marl_crowd.drivers`); :attr:`drivers` lists the
    driver of each pedestrian. ``goal_tolerance`` (metres from its goal at which a pedestrian has
    arrived and gets a new one) defaults (None) to the scenario's rule: r_h + 0.1 m in the paper
    scenario, 0.3 m in the others.
    """

    num: int = field(default=20, metadata=option("num_pedestrians", swappable=True))
    radius: float = field(default=0.4, metadata=option("pedestrian_radius", swappable=True))
    speed_range: tuple[float, float] = field(
        default=(0.5, 1.5), metadata=option("pedestrian_speed_range", swappable=True)
    )
    policy: str | dict[str, float] | tuple[str, ...] = field(
        default="sfm", metadata=option("pedestrian_policy", swappable=True)
    )
    react_to_robots: bool = field(default=False, metadata=option("pedestrians_react_to_robots", swappable=True))
    goal_tolerance: float | None = field(default=None, metadata=option("pedestrian_goal_tolerance", swappable=True))
    sfm: SocialForceConfig = field(default_factory=SocialForceConfig, metadata={"flat_prefix": "sfm_"})
    orca: ORCAConfig = field(default_factory=ORCAConfig, metadata={"flat_prefix": "orca_"})

    def __post_init__(self) -> None:
        _require(_integer(self.num) and self.num >= 0, "pedestrians.num", "an integer >= 0", self.num)
        _require(
            _finite(self.radius) and self.radius > 0, "pedestrians.radius", "a number > 0 metres (finite)", self.radius
        )
        _require(
            _reals(self.speed_range, 2) and 0 < self.speed_range[0] <= self.speed_range[1],
            "pedestrians.speed_range",
            "(low, high) m/s with 0 < low <= high (finite)",
            self.speed_range,
        )
        self.speed_range = (self.speed_range[0], self.speed_range[1])  # a tuple of the two checked above
        _require(
            isinstance(self.react_to_robots, bool), "pedestrians.react_to_robots", "True or False", self.react_to_robots
        )
        if isinstance(self.policy, list):
            self.policy = tuple(self.policy)
        try:
            self.drivers = assignment(self.policy, self.num)
        except ValueError as error:
            reason = str(error)  # the name ``error`` is unbound when the except clause ends
            raise FieldError(("pedestrians.policy",), lambda name: f"{name}: {reason}") from None
        _require(
            self.goal_tolerance is None or (_finite(self.goal_tolerance) and self.goal_tolerance > 0),
            "pedestrians.goal_tolerance",
            "None (the scenario's rule) or a number > 0 metres (finite)",
            self.goal_tolerance,
        )
        # The model blocks check their ranges themselves, and inf passes them; only ORCA's neighbour
        # distance means something at inf (every agent is a neighbour).
        for block, model in (("sfm", self.sfm), ("orca", self.orca)):
            for f in dataclasses.fields(model):
                value = getattr(model, f.name)
                if f.type == "float" and (block, f.name) != ("orca", "neighbor_dist"):
                    _require(_finite(value), f"pedestrians.{block}.{f.name}", "finite", value)


#: The robot reward sets (``RewardConfig.set``).
REWARD_SETS = ("paper_text", "paper_code")
#: What external pedestrians are rewarded for (``RewardConfig.pedestrian_objective``).
PEDESTRIAN_OBJECTIVES = ("social", "adversarial")


@dataclass
class RewardConfig:
    """The robot reward, by ``set``, and the pedestrians' (for learned pedestrians).

    ``"paper_text"`` (the default: the method follows the paper's text, §V-A): +10 goal, -20
    collision, otherwise 2 (d_{k-1} - d_k). The unicycle adds ``-rotation_weight (omega dt)^2``
    and ``-backward_weight |v|`` for v < 0 (the paper's alpha_s, alpha_b; their values are not
    given there). ``scale`` multiplies the whole robot reward (the paper's code uses 0.1);
    ``discomfort_*`` add the code's penalty ``discomfort_weight * (clearance -
    discomfort_distance) * dt`` when a pedestrian is closer than ``discomfort_distance`` (off by
    default). ``future_intrusion_steps`` H > 0 adds CrowdNav++'s intrusion penalty on predicted
    positions (:func:`marl_crowd.rewards.intrusion_penalty`; 0, the default, is off), in either set.

    ``"paper_code"``: the reward of the paper's code, with that code's constants
    (:func:`marl_crowd.rewards.paper_code_reward`); the robot fields above do not apply to it.

    Pedestrian rewards (external pedestrians, :func:`marl_crowd.rewards.pedestrian_reward`), by
    ``pedestrian_objective``: ``"social"`` -- the progress term, ``pedestrian_goal`` at each goal,
    ``pedestrian_collision`` per step in contact with anyone and up to ``pedestrian_intrusion`` per
    step inside ``pedestrian_personal_space`` metres of clearance; ``"adversarial"`` -- the stress
    test of a robot policy: ``adversary_approach`` per metre of closing on the nearest robot,
    ``adversary_contact`` per step touching a robot, ``pedestrian_collision`` per step touching
    another pedestrian (the world bounds the speed at v_pref).
    """

    set: str = field(default="paper_text", metadata=option("reward_set"))
    goal: float = 10.0
    collision: float = -20.0
    progress_weight: float = 2.0
    rotation_weight: float = field(default=1.0, metadata=option())
    backward_weight: float = field(default=0.5, metadata=option())
    scale: float = field(default=1.0, metadata=option("reward_scale"))
    discomfort_distance: float = field(default=0.0, metadata=option())
    discomfort_weight: float = field(default=0.0, metadata=option())
    future_intrusion_steps: int = field(default=0, metadata=option())
    pedestrian_goal: float = 1.0
    pedestrian_collision: float = -1.0
    pedestrian_objective: str = field(default="social", metadata=option())
    pedestrian_personal_space: float = 0.2
    pedestrian_intrusion: float = -0.1
    adversary_approach: float = 1.0
    adversary_contact: float = 5.0

    def __post_init__(self) -> None:
        _require(isinstance(self.set, str) and self.set in REWARD_SETS, "reward.set", f"one of {REWARD_SETS}", self.set)
        _require(
            _real(self.rotation_weight) and self.rotation_weight >= 0,
            "reward.rotation_weight",
            "a number >= 0",
            self.rotation_weight,
        )
        _require(
            _real(self.backward_weight) and self.backward_weight >= 0,
            "reward.backward_weight",
            "a number >= 0",
            self.backward_weight,
        )
        _require(_real(self.scale) and self.scale > 0, "reward.scale", "a number > 0", self.scale)
        _require(
            _real(self.discomfort_distance) and self.discomfort_distance >= 0,
            "reward.discomfort_distance",
            "a number >= 0 metres",
            self.discomfort_distance,
        )
        _require(
            _real(self.discomfort_weight) and self.discomfort_weight >= 0,
            "reward.discomfort_weight",
            "a number >= 0",
            self.discomfort_weight,
        )
        _require(
            _integer(self.future_intrusion_steps) and self.future_intrusion_steps >= 0,
            "reward.future_intrusion_steps",
            "an integer >= 0 (predicted steps; 0: off)",
            self.future_intrusion_steps,
        )
        _require(
            isinstance(self.pedestrian_objective, str) and self.pedestrian_objective in PEDESTRIAN_OBJECTIVES,
            "reward.pedestrian_objective",
            f"one of {PEDESTRIAN_OBJECTIVES}",
            self.pedestrian_objective,
        )
        _require(
            _real(self.pedestrian_personal_space) and self.pedestrian_personal_space >= 0,
            "reward.pedestrian_personal_space",
            "a number >= 0 metres of clearance",
            self.pedestrian_personal_space,
        )
        _require(
            _real(self.pedestrian_intrusion) and self.pedestrian_intrusion <= 0,
            "reward.pedestrian_intrusion",
            "a number <= 0 (a penalty)",
            self.pedestrian_intrusion,
        )
        for name in ("adversary_approach", "adversary_contact"):
            _require(
                _real(getattr(self, name)) and getattr(self, name) >= 0,
                f"reward.{name}",
                "a number >= 0",
                getattr(self, name),
            )
        for f in dataclasses.fields(self):  # every weight, the signed ones (goal, collision...) too
            if f.type == "float":
                _require(_finite(getattr(self, f.name)), f"reward.{f.name}", "a finite number", getattr(self, f.name))


@dataclass
class ObservationConfig:
    """The robot sees the K nearest present agents within ``sensing_radius`` (paper: K = 1).

    ``frame="robot"`` expresses obstacle positions and velocities relative to the robot, rotated
    by its heading; ``"world"`` (the paper's) keeps world coordinates. Pedestrians (when learned)
    see ``pedestrian_neighbors`` nearest agents in their own frame.

    ``num_robot_obstacles`` (K_r, default 0) reserves the last K_r of the K slots for the nearest
    other robots, the first K - K_r then holding the nearest pedestrians only, so that a policy and
    its safety layer know which obstacles are robots; with 0 the K slots hold the nearest agents of
    either kind (the paper's single-robot layout).

    The static geometry (:mod:`marl_crowd.policies.observation.robot`): ``num_segment_points`` (K_s,
    default 0) slots hold the K_s nearest points on the world's segments within ``sensing_radius``
    (one per segment, nearest first, each with a mask), which the safety layers keep clear of; and
    ``scan_beams`` (N_b, default 0) ranges of a 2-D scan to the segments, capped at
    ``sensing_radius``. With both 0 the observation is the paper's.

    ``robot_intent`` (default False; needs K_r >= 1) adds each robot slot's intent: the direction from
    that robot to its goal, a unit vector (zero in an empty slot), so that a robot sees where its
    teammates are heading as well as their velocity.
    """

    num_obstacles: int = field(default=1, metadata=option(policy_world=True, layout="num_obstacles"))
    sensing_radius: float = field(default=20.0, metadata=option(policy_world=True))
    frame: str = field(default="world", metadata=option("observation_frame", policy_world=True, layout="frame"))
    pedestrian_neighbors: int = field(default=4, metadata=option())
    num_robot_obstacles: int = field(default=0, metadata=option(policy_world=True, layout="num_robot_obstacles"))
    num_segment_points: int = field(default=0, metadata=option(policy_world=True, layout="num_segment_points"))
    scan_beams: int = field(default=0, metadata=option(policy_world=True, layout="scan_beams"))
    robot_intent: bool = field(default=False, metadata=option(policy_world=True, layout="robot_intent"))

    def __post_init__(self) -> None:
        _require(
            _integer(self.num_obstacles) and self.num_obstacles >= 1,
            "observation.num_obstacles",
            "an integer >= 1",
            self.num_obstacles,
        )
        _require(
            _real(self.sensing_radius) and self.sensing_radius > 0,
            "observation.sensing_radius",
            "a number > 0 metres",
            self.sensing_radius,
        )
        _require(
            isinstance(self.frame, str) and self.frame in OBSERVATION_FRAMES,
            "observation.frame",
            f"one of {OBSERVATION_FRAMES}",
            self.frame,
        )
        _require(
            _integer(self.pedestrian_neighbors) and self.pedestrian_neighbors >= 1,
            "observation.pedestrian_neighbors",
            "an integer >= 1",
            self.pedestrian_neighbors,
        )
        if _integer(self.num_obstacles):
            _require(
                _integer(self.num_robot_obstacles) and 0 <= self.num_robot_obstacles < self.num_obstacles,
                "observation.num_robot_obstacles",
                f"an integer in [0, num_obstacles - 1] = [0, {self.num_obstacles - 1}] (the slots of "
                "num_obstacles kept for robots; at least one stays for pedestrians)",
                self.num_robot_obstacles,
            )
        for name in ("num_segment_points", "scan_beams"):
            value = getattr(self, name)
            _require(_integer(value) and value >= 0, f"observation.{name}", "an integer >= 0", value)
        _require(isinstance(self.robot_intent, bool), "observation.robot_intent", "a bool", self.robot_intent)
        _require(
            not self.robot_intent or self.num_robot_obstacles != 0,
            "observation.robot_intent",
            "False unless num_robot_obstacles >= 1 (the intent is the robot slots')",
            self.robot_intent,
        )


#: How a world steps (``WorldConfig.step_path``): the fused kernels for small batches, or always / never.
STEP_PATHS = ("auto", "fused", "batched")
CROWD_RESETS = ("round", "never")


@dataclass
class WorldConfig:
    """A crowd world: ``arena_size`` x ``arena_size`` metres centred on the origin.

    ``wall_half_extent`` (metres: robot and pedestrian positions are clamped per axis to
    +/- that after each step; ``math.inf`` for no walls) defaults (None) to the scenario's rule:
    sqrt(2) arena_size / 2 + 2 m in the paper scenario, no walls in the others. Walls must hold
    every start and goal the scenario places (:attr:`~marl_crowd.scenarios.Scenario.placement_extent`).

    ``dt`` is at most the time in which the fastest agent relative to its size moves its own
    diameter (2 radius / top speed; 0.4 s at the defaults): beyond it, agents could pass through
    each other between two collision checks.

    ``respawn_robots``: a robot whose episode ends (goal, collision, timeout) gets a new start and
    goal from the scenario at once while its world goes on (True), or leaves its world until the
    world is reset (False, the paper's one episode per robot). None (the default) leaves it to
    the caller: off in the world and the evaluation protocol, on in the training VecEnv when
    ``num_robots > 1`` (:func:`marl_crowd.rl_env.vec_env`).

    ``crowd_reset`` (:data:`CROWD_RESETS`, with ``respawn_robots`` only): ``"round"`` (the default)
    resets a world as a whole -- a new crowd and a new start for every robot -- once each of its
    robots has ended an episode since the world's last reset; a robot then on a later
    (respawned) episode is cut off, reported truncated like a timeout (PPO bootstraps it) and
    without an episode record. So every robot's first episode of a round starts, like the
    protocol's, with the whole crowd converging, and no robot idles. ``"never"``: the world goes
    on for ever, and respawned robots meet a crowd that has spread out -- an easier distribution
    than the protocol evaluates (docs/multi_robot.md).

    ``step_path`` (:data:`STEP_PATHS`): ``"auto"`` steps batches of at most
    :data:`~marl_crowd.fast_step.FUSED_MAX_WORLDS` worlds with the fused kernels of
    :mod:`marl_crowd.fast_step` where they cover the world, the batched torch step otherwise;
    ``"fused"`` always the kernels (an error where they cannot), ``"batched"`` always torch. The
    results are the same bit for bit; only the speed differs.

    ``measure_disturbance``: measure the pedestrian disturbance of the episode records (a copy of the
    world without its robots steps beside it, about a second world step each step;
    :mod:`marl_crowd.rules.disturbance`, ``docs/metrics.md``); off: the records' disturbance is NaN.
    """

    num_robots: int = field(default=1, metadata=option())
    scenario: str = field(default="paper", metadata=option(swappable=True))
    arena_size: float = field(default=12.0, metadata=option())
    dt: float = field(default=0.1, metadata=option())
    max_steps: int = field(default=400, metadata=option())
    discount: float = field(default=0.99, metadata=option())
    wall_half_extent: float | None = field(default=None, metadata=option(swappable=True))
    respawn_robots: bool | None = field(default=None, metadata=option())
    crowd_reset: str = field(default="round", metadata=option())
    step_path: str = field(default="auto", metadata=option())
    measure_disturbance: bool = field(default=False, metadata=option())
    robot: RobotConfig = field(default_factory=RobotConfig)
    pedestrians: PedestrianConfig = field(default_factory=PedestrianConfig)
    motion_noise: MotionNoiseConfig = field(default_factory=MotionNoiseConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    robot_gmm: RobotGMMConfig = field(default_factory=RobotGMMConfig)

    def __post_init__(self) -> None:
        _require(_integer(self.num_robots) and self.num_robots >= 1, "num_robots", "an integer >= 1", self.num_robots)
        _require(
            isinstance(self.scenario, str) and _scenario_known(self.scenario),
            "scenario",
            f"one of {sorted(SCENARIOS)} (with its options in brackets, if any: 'circle_crossing[jitter=0.1]'), "
            "or several separated by commas (a mix, for training: 'corridor,doorway')",
            self.scenario,
        )
        _require(
            _finite(self.arena_size) and self.arena_size > 0,
            "arena_size",
            "a number > 0 metres (finite)",
            self.arena_size,
        )
        _require(_finite(self.dt) and self.dt > 0, "dt", "a number > 0 seconds (finite)", self.dt)
        _require(_integer(self.max_steps) and self.max_steps >= 1, "max_steps", "an integer >= 1", self.max_steps)
        _require(_real(self.discount) and 0 < self.discount <= 1, "discount", "a number in (0, 1]", self.discount)
        _require(
            self.wall_half_extent is None or (_real(self.wall_half_extent) and self.wall_half_extent > 0),
            "wall_half_extent",
            "None (the scenario's rule) or a number > 0 metres (inf: no walls)",
            self.wall_half_extent,
        )
        _require(
            self.respawn_robots is None or isinstance(self.respawn_robots, bool),
            "respawn_robots",
            "None (the caller's protocol), True or False",
            self.respawn_robots,
        )
        _require(self.crowd_reset in CROWD_RESETS, "crowd_reset", f"one of {CROWD_RESETS}", self.crowd_reset)
        _require(self.step_path in STEP_PATHS, "step_path", f"one of {STEP_PATHS}", self.step_path)
        _require(
            isinstance(self.measure_disturbance, bool),
            "measure_disturbance",
            "True or False",
            self.measure_disturbance,
        )
        self._check_start_goal_distance()
        self._check_step_length()
        self._check_scenario()

    @property
    def scenario_config(self) -> ScenarioConfig:
        """What the scenario of this world reads of it."""
        return ScenarioConfig(
            self.arena_size,
            self.robot.radius,
            self.pedestrians.radius,
            self.robot.model,
            self.robot.start_goal_distance,
            self.dt,
            self.max_steps,
        )

    def _check_start_goal_distance(self) -> None:
        limit, distance = 0.9 * self.arena_size * math.sqrt(2.0), self.robot.start_goal_distance
        if distance >= limit:
            raise FieldError(
                ("robot.min_start_goal_distance", "arena_size"),
                lambda name, size: (
                    f"{name} must be < 0.9 x the arena diagonal ({limit:.2f} m with {size}={self.arena_size}), "
                    f"got {distance!r}"
                ),
            )

    def _check_step_length(self) -> None:
        # Contacts are checked at the end of each step only: two discs closing at v_a + v_b m/s
        # overlap while they close 2 (r_a + r_b) metres, and a step that closes them by more can
        # carry them through each other unseen (no collision, no clearance below zero). A step in
        # which no agent moves more than its own diameter, v dt <= 2 r, closes no pair by more than
        # that, so every contact is seen: this bounds dt (0.4 s at the defaults, where the paper's code
        # steps 0.1 s and CrowdNav 0.25 s) and, with it, v_max and the pedestrians' speeds.
        limits = [
            (
                2 * self.robot.radius / self.robot.v_max,
                "robot.v_max",
                self.robot.v_max,
                "robot.radius",
                self.robot.radius,
            )
        ]
        if self.pedestrians.num:
            top = self.pedestrians.speed_range[1]
            limits.append(
                (
                    2 * self.pedestrians.radius / top,
                    "pedestrians.speed_range",
                    top,
                    "pedestrians.radius",
                    self.pedestrians.radius,
                )
            )
        limit, speed_path, speed, radius_path, radius = min(limits)
        if self.dt > limit * (1 + 1e-9):  # 2 x 0.3 / 1.5 is 0.39999999999999997
            top_of = "the top of " if speed_path == "pedestrians.speed_range" else ""
            raise FieldError(
                ("dt", radius_path, speed_path),
                lambda dt, r, v: (
                    f"{dt} must be <= 2 {r} / {top_of}{v} = 2 x {radius} / {speed} = {limit:.3g} s: in a longer "
                    f"step an agent moves more than its diameter, and agents can pass through each other between two "
                    f"collision checks; got {self.dt!r}"
                ),
            )

    def _check_scenario(self) -> None:
        # the scenario's options, by building it (cheap: placement runs at reset), then the walls
        try:
            scenarios = [
                build_scenario(part, self.scenario_config, torch.device("cpu"))
                for part in scenario_parts(self.scenario)
            ]
        except ValueError as error:
            reason = str(error)  # the name ``error`` is unbound when the except clause ends
            raise FieldError(("scenario",), lambda name: f"{name}: {reason}") from None
        if not self._check_replay(scenarios):
            self._check_density()  # a replay's pedestrians are the recording's, placed by no one
        wall = self.wall_half_extent
        if wall is None:
            return  # the scenario's own walls hold what it places
        extent = max(scenario.placement_extent for scenario in scenarios)
        if wall < extent - 1e-9:  # a wall at the extent itself clamps no start or goal
            raise FieldError(
                ("wall_half_extent", "scenario", "arena_size"),
                lambda name, scenario, size: (
                    f"{name} must be >= {extent:.3f} m: {scenario} {self.scenario!r} places starts and goals up to "
                    f"{extent:.3f} m from the centre per axis with {size}={self.arena_size} (walls closer in would "
                    f"move agents onto them; None: the scenario's rule, inf: no walls), got {wall!r}"
                ),
            )

    def _check_replay(self, scenarios: list[Scenario]) -> bool:
        """Whether the world replays a recording (checked: a recorded crowd and its replay model come
        together, and the world's pedestrian slots hold the recording)."""
        replaying = [s for s in scenarios if isinstance(s, EthUcy)]
        replayed = [
            name for name in self.pedestrians.drivers if split_options(name, "pedestrian policy")[0] == "replay"
        ]
        if not replaying:
            if replayed:
                raise FieldError(
                    ("pedestrians.policy", "scenario"),
                    lambda name, scenario: (
                        f"{name} 'replay' moves recorded pedestrians: {scenario} must replay a recording "
                        f"('eth_ucy[scene=...]'), got {self.scenario!r}"
                    ),
                )
            return False
        if len(scenarios) > 1:
            raise FieldError(("scenario",), lambda name: f"{name}: eth_ucy cannot be mixed with other scenarios")
        scenario = replaying[0]
        if len(replayed) != len(self.pedestrians.drivers):
            raise FieldError(
                ("pedestrians.policy", "scenario"),
                lambda name, scen: (
                    f"{scen} {self.scenario!r} replays a recording: {name} must be 'replay', "
                    f"got {self.pedestrians.policy!r}"
                ),
            )
        if self.pedestrians.react_to_robots:
            raise FieldError(
                ("pedestrians.react_to_robots",),
                lambda name: f"{name} must be False: recorded pedestrians (pedestrian_policy 'replay') do not react",
            )
        need = scenario.num_slots
        if self.pedestrians.num < need:
            raise FieldError(
                ("pedestrians.num", "scenario"),
                lambda name, scen: (
                    f"{name} must be >= {need}, the most pedestrians present at once in {scen} "
                    f"{self.scenario!r}, got {self.pedestrians.num}"
                ),
            )
        if scenario.options.robot == "replace" and (self.num_robots != 1 or self.respawn_robots):
            raise FieldError(
                ("num_robots", "respawn_robots", "scenario"),
                lambda robots, respawn, scen: (
                    f"{scen} {self.scenario!r} (a robot replaces a recorded pedestrian) "
                    f"takes {robots}=1 and {respawn} off, got {self.num_robots} and {self.respawn_robots}"
                ),
            )
        return True

    def _check_density(self) -> None:
        # Random sequential placement of discs jams at ~55 % coverage; stay well under it so that
        # placement succeeds in a few draws instead of failing deep inside a reset.
        gap = PLACEMENT_GAP
        disc = lambda r: math.pi * (r + gap / 2) ** 2  # noqa: E731
        num, radius = self.pedestrians.num, self.pedestrians.radius
        covered = num * disc(radius) + self.num_robots * disc(self.robot.radius)
        limit = 0.35 * self.arena_size**2
        if covered > limit:
            max_peds = max(int((limit - self.num_robots * disc(self.robot.radius)) / disc(radius)), 0)
            raise FieldError(
                ("pedestrians.num", "pedestrians.radius", "arena_size"),
                lambda n, r, size: (
                    f"{n}={num} with {r}={radius} does not fit the arena ({size}={self.arena_size} m): at most "
                    f"{max_peds} pedestrians of that radius can be placed (agents may cover at most 35 % of the arena)"
                ),
            )


def world_options(
    cls: type | None = None, path: str = "", prefix: str = ""
) -> list[tuple[str, str, Mapping[str, Any]]]:
    """``(flat name, dotted path, field metadata)`` of every world option of the WorldConfig tree (or
    of its block ``cls`` at ``path``, flat names after ``prefix``), in the order of the fields:
    the fields marked with :func:`option` (``"flat"`` in their metadata), through the nested blocks."""
    found: list[tuple[str, str, Mapping[str, Any]]] = []
    for f in dataclasses.fields(cls or WorldConfig):
        if dataclasses.is_dataclass(f.default_factory):
            found += world_options(f.default_factory, f"{path}{f.name}.", prefix + f.metadata.get("flat_prefix", ""))
        elif "flat" in f.metadata:
            name = f.metadata["flat"]
            found.append((prefix + f.name if name is True else name, path + f.name, f.metadata))
    return found


#: Flat keyword argument -> (path in WorldConfig). Shared by make_world, parallel_env and the CLI;
#: derived from the fields' metadata (:func:`option`).
FLAT_FIELDS: dict[str, str] = {name: path for name, path, _ in world_options()}

#: Flat options that can change between episodes without touching the robot's spaces.
SWAPPABLE = frozenset(name for name, _, metadata in world_options() if metadata.get("swappable"))


#: The flat option of each WorldConfig path, the inverse of :data:`FLAT_FIELDS`: errors name these.
FLAT_NAMES: dict[str, str] = {path: name for name, path in FLAT_FIELDS.items()}


def world_config(config: WorldConfig | None = None, preset: str | None = None, **kwargs: Any) -> WorldConfig:
    """Build a validated :class:`WorldConfig` from an optional base, an optional named preset
    (:data:`marl_crowd.presets.PRESETS`) and flat keyword arguments (which win over the preset).

    Raises:
        TypeError for an unknown option; :class:`FieldError` (a ValueError) naming the flat
        options of the bad values.
    """
    if preset is not None:
        kwargs = {**preset_options(preset), **kwargs}
    unknown = sorted(set(kwargs) - set(FLAT_FIELDS))
    if unknown:
        close = {name: difflib.get_close_matches(name, FLAT_FIELDS, n=1) for name in unknown}
        hints = [f"{match[0]!r} for {name!r}" for name, match in close.items() if match]
        hint = f" (did you mean {', '.join(hints)}?)" if hints else ""
        raise TypeError(f"unknown world option(s) {unknown}{hint}; allowed: {sorted(FLAT_FIELDS)}")
    tree = dataclasses.asdict(config or WorldConfig())
    for key, value in kwargs.items():
        *parents, leaf = FLAT_FIELDS[key].split(".")
        node = tree
        for parent in parents:
            node = node[parent]
        node[leaf] = value
    try:
        return _build(WorldConfig, tree)
    except FieldError as error:
        raise error.named(FLAT_NAMES) from None


def _build(cls: type, values: dict, prefix: str = "") -> Any:
    # Rebuild nested dataclasses bottom-up so every __post_init__ validates the final values;
    # ``prefix`` is the dotted path of ``cls`` in the WorldConfig tree ("pedestrians.sfm.").
    kwargs = {}
    for f in dataclasses.fields(cls):
        value = values[f.name]
        if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory):
            value = _build(f.default_factory, value, f"{prefix}{f.name}.")
        kwargs[f.name] = value
    try:
        return cls(**kwargs)
    except FieldError:
        raise
    except (ValueError, TypeError) as error:
        # The model parameter blocks (SocialForceConfig, ORCAConfig, in policies/) check each of
        # their fields alone and in their own words; building them one field at a time finds the
        # field to name.
        for name, given in kwargs.items():
            try:
                cls(**{name: given})
            except ValueError as field_error:
                reason = str(field_error)
                raise FieldError((prefix + name,), lambda flat, reason=reason: f"{flat}: {reason}") from error
            except TypeError:  # they compare numbers: this value is of another type
                message = f"must be a number, got {given!r}"
                raise FieldError((prefix + name,), lambda flat, message=message: f"{flat} {message}") from error
        raise


def flat_value(config: WorldConfig, key: str) -> Any:
    """The value of flat option ``key`` in ``config`` (tuples as lists, as JSON keeps them)."""
    value: Any = config
    for part in FLAT_FIELDS[key].split("."):
        value = getattr(value, part)
    return list(value) if isinstance(value, tuple) else value


def add_world_arguments(parser: argparse.ArgumentParser) -> None:
    """Add one ``--flat-name`` option per entry of :data:`FLAT_FIELDS` (defaults: the paper's)."""
    defaults = WorldConfig()
    group = parser.add_argument_group("world")
    for key, path in FLAT_FIELDS.items():
        default = flat_value(defaults, key)
        option = "--" + key.replace("_", "-")
        if _annotation(path).startswith("bool"):  # also the flags whose default is None (the scenario's rule)
            group.add_argument(
                option, dest=key, type=parse_bool, default=None, metavar="{true,false}", help=f"default {default}"
            )
        elif isinstance(default, list):
            group.add_argument(
                option,
                dest=key,
                type=float,
                nargs=len(default),
                default=None,
                help=f"default {' '.join(map(str, default))}",
            )
        else:
            kind = type(default) if default is not None else float
            group.add_argument(option, dest=key, type=kind, default=None, help=f"default {default}")


def _annotation(path: str) -> str:
    """The type annotation, as text, of the WorldConfig field at the dotted ``path``."""
    cls: type = WorldConfig
    *parents, leaf = path.split(".")
    for parent in parents:
        # a parent on an option's path is a nested block, whose default factory is its dataclass;
        # mypy cannot know that of a field
        cls = cast(type, {f.name: f for f in dataclasses.fields(cls)}[parent].default_factory)
    annotation = {f.name: f for f in dataclasses.fields(cls)}[leaf].type
    # a string in the modules with postponed annotations (this one), a type in the others
    return annotation if isinstance(annotation, str) else annotation.__name__


def world_kwargs_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The flat world options the user set on the command line (unset ones keep the defaults)."""
    return {k: v for k, v in vars(args).items() if k in FLAT_FIELDS and v is not None}


def parse_bool(text: str) -> bool:
    """A command-line flag: true/false, yes/no, on/off or 1/0, in any case."""
    lowered = text.lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
