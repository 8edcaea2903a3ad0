"""The robot observation (paper §V-A): its layout, its writer and its readers, in one place.

``8 + 6 K + 3 K_s + N_b (+ 2 K_r)`` floats per robot::

    [x, y, x_g, y_g, v_x, v_y, theta, R_r]  +  K x [x_o, y_o, v_ox, v_oy, R_o, mask]
        +  K_s x [x_s, y_s, mask]  +  N_b x [range]  (+  K_r x [u_x, u_y])

over the K nearest present agents (pedestrians and other robots) whose centre is within the
sensing radius, nearest first; empty slots are zero with mask 0. With ``num_robot_obstacles``
K_r > 0 the slots are split by kind: the first K - K_r hold the nearest pedestrians, the last K_r
the nearest other robots (:attr:`ObservationLayout.pedestrian_slots`, :attr:`~ObservationLayout.robot_slots`),
each part nearest first, so that a controller knows which obstacles are robots (e.g. to predict
them with their own GMM). In the ``robot`` frame every position is taken relative to the robot and
every vector is rotated by -theta (so the robot's own x, y, theta read 0).

The static geometry (``num_segment_points`` K_s and ``scan_beams`` N_b, both 0 by default: then the
observation is the paper's): the K_s nearest points on the world's segments within the sensing
radius, nearest first, one per segment (empty slots zero with mask 0), positioned as the obstacles
are in the frame; and a range scan of N_b beams from the robot's centre, beam ``j`` at ``2 pi j /
N_b`` rad from the robot's heading (``robot`` frame) or from the world's x axis (``world`` frame),
each the distance in metres to the first segment it meets, capped at the sensing radius
(:mod:`marl_crowd.policies.observation.segments`). The scan is measured from the robot's centre; the
segment points are the ones nearest to the point ``segment_lookahead`` m ahead of the centre along
the heading (the unicycle's control point, whose distance to a wall its static barrier rows bound:
held fixed, a point nearest the centre over-counts what the control point gains by moving), the
centre when it is 0. Either way they are positioned relative to the centre in the ``robot`` frame.

With ``robot_intent`` the K_r robot slots' intents follow, in slot order: the unit vector from the
slot's robot to its goal (rotated into the ``robot`` frame there), zero where the slot is empty or
that robot stands on its goal. Every other part of the vector is where it is without them.

The writer (:func:`robot_observations`, used by the world) and the reader
(:func:`split_observation`, used by every controller and actor) index the vector through the same
slices below, so the layout cannot drift between them. An :class:`ObservationLayout` travels as
data (``to_dict`` / ``from_dict``, e.g. in the env's metadata and in policy files), so ``policies/``
never imports the world.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor

from marl_crowd.policies.geometry import rotate
from marl_crowd.policies.observation.neighbours import NEIGHBOUR_DIM, gather, nearest_neighbours
from marl_crowd.policies.observation.segments import beam_directions, nearest_segment_points, range_scan
from marl_crowd.policies.robot_models import ROBOT_MODELS as ROBOT_MODEL_CLASSES

ROBOT_STATE_DIM = 8
OBSTACLE_DIM = NEIGHBOUR_DIM
SEGMENT_POINT_DIM = 3  #: floats per nearest segment point: ``[x_s, y_s, mask]``
OBSERVATION_FRAMES = ("world", "robot")
ROBOT_MODELS = tuple(ROBOT_MODEL_CLASSES)  #: the robot models an observation may describe

# Where each value sits: in the robot part, and in each obstacle slot.
POSITION, GOAL, VELOCITY, HEADING, RADIUS = slice(0, 2), slice(2, 4), slice(4, 6), 6, 7
OBSTACLE_POSITION, OBSTACLE_VELOCITY, OBSTACLE_RADIUS, OBSTACLE_MASK = slice(0, 2), slice(2, 4), 4, 5
SEGMENT_POSITION, SEGMENT_MASK = slice(0, 2), 2


@dataclass(frozen=True)
class ObservationLayout:
    """What a controller must know about the robot observation: ``num_obstacles`` (K) slots, the
    last ``num_robot_obstacles`` (K_r, 0 <= K_r < K) of them kept for robots, the ``frame``
    (``"world"`` or ``"robot"``), the ``robot_model`` it describes, ``num_segment_points`` (K_s >= 0)
    nearest points on the static segments, found from the point ``segment_lookahead`` m (>= 0) ahead
    of the robot's centre, ``scan_beams`` (N_b >= 0) range-scan beams, and whether the robot slots'
    ``robot_intent`` follows (K_r >= 1). A layout dict without ``num_robot_obstacles``,
    ``num_segment_points``, ``segment_lookahead``, ``scan_beams`` or ``robot_intent`` (policy files
    written before they existed) means 0 (False)."""

    num_obstacles: int
    frame: str
    robot_model: str
    robot_state_dim: int = ROBOT_STATE_DIM
    obstacle_dim: int = OBSTACLE_DIM
    num_robot_obstacles: int = 0
    num_segment_points: int = 0
    scan_beams: int = 0
    segment_lookahead: float = 0.0
    robot_intent: bool = False

    def __post_init__(self) -> None:
        if not (isinstance(self.num_obstacles, int) and self.num_obstacles >= 1):
            raise ValueError(f"num_obstacles must be an integer >= 1, got {self.num_obstacles!r}")
        if not (isinstance(self.num_robot_obstacles, int) and 0 <= self.num_robot_obstacles < self.num_obstacles):
            raise ValueError(
                f"num_robot_obstacles must be an integer in [0, num_obstacles - 1] = "
                f"[0, {self.num_obstacles - 1}], got {self.num_robot_obstacles!r}"
            )
        for name in ("num_segment_points", "scan_beams"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 0):
                raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
        lookahead = self.segment_lookahead
        if not (isinstance(lookahead, (int, float)) and not isinstance(lookahead, bool) and 0 <= lookahead < math.inf):
            raise ValueError(f"segment_lookahead must be a finite number of metres >= 0, got {lookahead!r}")
        if not isinstance(self.robot_intent, bool) or (self.robot_intent and not self.num_robot_obstacles):
            raise ValueError(
                f"robot_intent must be a bool, True only with num_robot_obstacles >= 1, got {self.robot_intent!r} "
                f"with num_robot_obstacles={self.num_robot_obstacles}"
            )
        if self.frame not in OBSERVATION_FRAMES:
            raise ValueError(f"frame must be one of {OBSERVATION_FRAMES}, got {self.frame!r}")
        if self.robot_model not in ROBOT_MODELS:
            raise ValueError(f"robot_model must be one of {ROBOT_MODELS}, got {self.robot_model!r}")
        if (self.robot_state_dim, self.obstacle_dim) != (ROBOT_STATE_DIM, OBSTACLE_DIM):
            raise ValueError(
                f"this code reads robot observations of {ROBOT_STATE_DIM} + K x {OBSTACLE_DIM} floats, "
                f"the layout says {self.robot_state_dim} + K x {self.obstacle_dim}"
            )

    def check_segment_origin(self, velocity_model: str, lookahead: float) -> None:
        """Raise unless the segment points (if any) are nearest to the point the static barrier rows
        of a ``velocity_model`` robot hold off the walls: the look-ahead point ``lookahead`` m ahead
        (unicycle), the centre (single integrator)."""
        expected = segment_lookahead_for(velocity_model, lookahead)
        if self.num_segment_points and self.segment_lookahead != expected:
            raise ValueError(
                f"the static rows of a {velocity_model} with lookahead {lookahead} m need the segment points "
                f"nearest to the point {expected} m ahead of the robot's centre; these observations give "
                f"segment_lookahead={self.segment_lookahead} m (a policy trained on other observations, or "
                "a world with another robot.lookahead)"
            )

    @property
    def size(self) -> int:
        """Floats per robot observation."""
        return self.intent.stop

    @property
    def obstacles(self) -> slice:
        """Where the K obstacle slots sit in the observation."""
        return slice(self.robot_state_dim, self.robot_state_dim + self.num_obstacles * self.obstacle_dim)

    @property
    def segment_points(self) -> slice:
        """Where the K_s segment-point slots sit in the observation (empty when K_s = 0)."""
        start = self.obstacles.stop
        return slice(start, start + self.num_segment_points * SEGMENT_POINT_DIM)

    @property
    def scan(self) -> slice:
        """Where the N_b ranges of the scan sit in the observation (empty when N_b = 0)."""
        start = self.segment_points.stop
        return slice(start, start + self.scan_beams)

    @property
    def intent(self) -> slice:
        """Where the K_r robot slots' intents (2 floats each) sit (empty without ``robot_intent``)."""
        start = self.scan.stop
        return slice(start, start + 2 * self.num_robot_obstacles * self.robot_intent)

    @property
    def robot_slots(self) -> slice:
        """The obstacle slots kept for other robots (empty when K_r = 0)."""
        return slice(self.num_obstacles - self.num_robot_obstacles, self.num_obstacles)

    @property
    def pedestrian_slots(self) -> slice:
        """The obstacle slots of pedestrians only (K_r > 0) or of agents of either kind (K_r = 0)."""
        return slice(0, self.num_obstacles - self.num_robot_obstacles)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, layout: ObservationLayout | dict[str, Any]) -> ObservationLayout:
        """The layout itself, or one rebuilt from :meth:`to_dict`'s dict."""
        return layout if isinstance(layout, ObservationLayout) else cls(**layout)


def segment_lookahead_for(velocity_model: str, lookahead: float) -> float:
    """m ahead of the robot's centre from which a ``velocity_model`` robot's segment points must be
    found for its static barrier rows: its look-ahead ``lookahead`` (unicycle: the rows bound the
    control point's distance to the walls), 0 (single integrator: the centre)."""
    return lookahead if velocity_model == "unicycle" else 0.0


def segment_origins(positions: Tensor, headings: Tensor, lookahead: float) -> Tensor:
    """(B, R, 2) metres: the points the segment points are nearest to, ``lookahead`` m ahead of the
    robots' centres ``positions`` (B, R, 2) m along ``headings`` (B, R) rad (the centres when 0)."""
    if not lookahead:
        return positions
    return positions + lookahead * torch.stack((torch.cos(headings), torch.sin(headings)), dim=-1)


def robot_observations(
    positions: Tensor,
    velocities: Tensor,
    headings: Tensor,
    radii: Tensor,
    goals: Tensor,
    present: Tensor,
    num_robots: int,
    layout: ObservationLayout,
    sensing_radius: float,
    segments: Tensor | None = None,
    segment_mask: Tensor | None = None,
) -> Tensor:
    """(B, R, layout.size) float observations of the R robots (agents ``0..R-1``).

    Args: positions, velocities (B, N, 2) m, m/s; headings (B, N) rad; radii (B, N) m; goals
    (B, N, 2) m; present (B, N) bool; sensing_radius m; the static geometry ``segments`` (B, S, 2, 2)
    m and ``segment_mask`` (B, S) bool, or None for open space (read only with K_s or N_b > 0).
    """
    robots = slice(0, num_robots)
    index, mask = _observed(positions, present, num_robots, layout, sensing_radius)
    own_pos, own_vel, own_goal = positions[:, robots], velocities[:, robots], goals[:, robots]
    theta = headings[:, robots]
    obs_pos, obs_vel = gather(positions, index), gather(velocities, index)
    K_s = layout.num_segment_points
    if K_s:
        origin = segment_origins(own_pos, theta, layout.segment_lookahead)
        segment_pos, segment_valid = nearest_segment_points(origin, segments, segment_mask, K_s, sensing_radius)
    if layout.scan_beams:
        directions = beam_directions(theta, layout.scan_beams, relative=layout.frame == "robot")
        ranges = range_scan(own_pos, directions, segments, segment_mask, sensing_radius)
    if layout.robot_intent:
        teammates = index[..., layout.robot_slots]
        intent = goal_directions(gather(goals, teammates) - gather(positions, teammates))

    if layout.frame == "robot":
        cos, sin = torch.cos(-theta), torch.sin(-theta)
        obs_pos = rotate(obs_pos - own_pos.unsqueeze(2), cos.unsqueeze(2), sin.unsqueeze(2))
        obs_vel = rotate(obs_vel, cos.unsqueeze(2), sin.unsqueeze(2))
        if K_s:
            segment_pos = rotate(segment_pos - own_pos.unsqueeze(2), cos.unsqueeze(2), sin.unsqueeze(2))
        if layout.robot_intent:
            intent = rotate(intent, cos.unsqueeze(2), sin.unsqueeze(2))
        own_goal = rotate(own_goal - own_pos, cos, sin)
        own_vel = rotate(own_vel, cos, sin)
        own_pos, theta = torch.zeros_like(own_pos), torch.zeros_like(theta)

    B, R = own_pos.shape[:2]
    out = positions.new_zeros(B, R, layout.size)
    out[..., POSITION], out[..., GOAL], out[..., VELOCITY] = own_pos, own_goal, own_vel
    out[..., HEADING], out[..., RADIUS] = theta, radii[:, robots]
    slots = out[..., layout.obstacles].view(B, R, layout.num_obstacles, layout.obstacle_dim)
    m = mask.to(positions.dtype)
    slots[..., OBSTACLE_POSITION] = obs_pos * m.unsqueeze(-1)
    slots[..., OBSTACLE_VELOCITY] = obs_vel * m.unsqueeze(-1)
    slots[..., OBSTACLE_RADIUS] = gather(radii, index) * m
    slots[..., OBSTACLE_MASK] = m
    if K_s:
        points = out[..., layout.segment_points].view(B, R, K_s, SEGMENT_POINT_DIM)
        valid = segment_valid.to(positions.dtype)
        points[..., SEGMENT_POSITION], points[..., SEGMENT_MASK] = segment_pos * valid.unsqueeze(-1), valid
    if layout.scan_beams:
        out[..., layout.scan] = ranges
    if layout.robot_intent:
        intent = intent * m[..., layout.robot_slots].unsqueeze(-1)
        out[..., layout.intent] = intent.reshape(B, R, 2 * layout.num_robot_obstacles)
    return out


def goal_directions(offsets: Tensor) -> Tensor:
    """(..., 2) unit vectors along ``offsets`` (..., 2) m (agent to goal), zero where an offset is
    shorter than 1e-6 m (an agent on its goal)."""
    length = offsets.norm(dim=-1)
    far = length > 1e-6
    return torch.where(far.unsqueeze(-1), offsets / torch.where(far, length, 1.0).unsqueeze(-1), 0.0)


def _observed(
    positions: Tensor, present: Tensor, num_robots: int, layout: ObservationLayout, sensing_radius: float
) -> tuple[Tensor, Tensor]:
    """Index (B, R, K) into the N agents and mask (B, R, K) bool of each robot's obstacle slots."""
    robots = slice(0, num_robots)
    if layout.num_robot_obstacles == 0:
        return nearest_neighbours(positions, present, robots, layout.num_obstacles, sensing_radius)
    is_robot = (torch.arange(positions.shape[1], device=positions.device) < num_robots).expand_as(present)
    parts = [
        nearest_neighbours(positions, present, robots, part.stop - part.start, sensing_radius, visible=kind)
        for part, kind in ((layout.pedestrian_slots, ~is_robot), (layout.robot_slots, is_robot))
    ]
    return torch.cat([parts[0][0], parts[1][0]], dim=-1), torch.cat([parts[0][1], parts[1][1]], dim=-1)


@dataclass
class RobotObservation:
    """Parts of a batch of robot observations (N robots, K obstacle slots)."""

    state: Tensor  # (N, 3) [x, y, theta] m, m, rad
    goal: Tensor  # (N, 2) m
    velocity: Tensor  # (N, 2) m/s
    radius: Tensor  # (N,) m
    obstacle_pos: Tensor  # (N, K, 2) m
    obstacle_vel: Tensor  # (N, K, 2) m/s
    obstacle_radius: Tensor  # (N, K) m
    obstacle_mask: Tensor  # (N, K) bool
    robot_slots: slice = field(default_factory=lambda: slice(0, 0))  # the slots of K holding other robots
    segment_points: Tensor | None = None  # (N, K_s, 2) m, nearest first; None when K_s = 0
    segment_mask: Tensor | None = None  # (N, K_s) bool
    scan: Tensor | None = None  # (N, N_b) m; None when N_b = 0
    robot_intent: Tensor | None = None  # (N, K_r, 2) unit vectors; None without robot_intent

    @property
    def position(self) -> Tensor:
        """(N, 2) m."""
        return self.state[..., :2]

    @property
    def heading(self) -> Tensor:
        """(N,) rad."""
        return self.state[..., 2]


def split_observation(observations: Tensor, layout: ObservationLayout | dict[str, Any]) -> RobotObservation:
    """observations (N, D) -> :class:`RobotObservation`; checks D against the layout."""
    layout = ObservationLayout.from_dict(layout)
    if observations.shape[-1] != layout.size:
        raise ValueError(
            f"observations have {observations.shape[-1]} features, the layout {layout.to_dict()} needs {layout.size}"
        )
    robot = observations[..., : layout.robot_state_dim]
    slots = observations[..., layout.obstacles].reshape(
        *observations.shape[:-1], layout.num_obstacles, layout.obstacle_dim
    )
    segment_points = segment_mask = scan = None
    if layout.num_segment_points:
        points = observations[..., layout.segment_points].reshape(
            *observations.shape[:-1], layout.num_segment_points, SEGMENT_POINT_DIM
        )
        segment_points, segment_mask = points[..., SEGMENT_POSITION], points[..., SEGMENT_MASK] > 0.5
    if layout.scan_beams:
        scan = observations[..., layout.scan]
    intent = None
    if layout.robot_intent:
        intent = observations[..., layout.intent].reshape(*observations.shape[:-1], layout.num_robot_obstacles, 2)
    return RobotObservation(
        state=torch.cat([robot[..., POSITION], robot[..., HEADING, None]], dim=-1),
        goal=robot[..., GOAL],
        velocity=robot[..., VELOCITY],
        radius=robot[..., RADIUS],
        obstacle_pos=slots[..., OBSTACLE_POSITION],
        obstacle_vel=slots[..., OBSTACLE_VELOCITY],
        obstacle_radius=slots[..., OBSTACLE_RADIUS],
        obstacle_mask=slots[..., OBSTACLE_MASK] > 0.5,
        robot_slots=layout.robot_slots,
        segment_points=segment_points,
        segment_mask=segment_mask,
        scan=scan,
        robot_intent=intent,
    )
