"""Drawing one world's :class:`~marl_crowd.viewer.recording.Frame` into a viser scene.

The scene is seen from above (+z up, metres): the arena floor, the world's static segments as walls
(thin boxes, one batched mesh), agents as instanced cylinders (one batched mesh), robot goals,
trajectories, every running robot's safety radius R_r + R_o + ΔR around it for each of its
observed obstacle slots and its risk level Σβ as a label above it, and the GMM's predicted mode
velocities of the observed obstacles as arrows (where each mode would carry the obstacle in
:data:`PREDICTION_HORIZON` seconds).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import viser

from marl_crowd.safety.gmm import constant_velocity_gmm
from marl_crowd.viewer.recording import COLLISION, RUNNING, SUCCESS, TIMEOUT, Frame, recorded_segments

RGB = tuple[int, int, int]
#: RGB colours, chosen far apart in hue so a screenshot can be checked pixel by pixel.
COLOURS: dict[str, RGB] = {
    "robot": (20, 90, 255),
    "pedestrian": (255, 140, 0),
    "collision": (230, 20, 20),
    "success": (20, 190, 60),
    "timeout": (120, 120, 120),
    "goal": (170, 40, 230),
    "floor": (250, 250, 250),
    "border": (60, 60, 60),
    "robot_trail": (60, 120, 255),
    "pedestrian_trail": (255, 190, 120),
    "safety": (0, 170, 170),
    "safety_infeasible": (230, 20, 20),
    "wall": (50, 50, 50),
}
#: Colours of the predicted GMM modes: forward, left, right.
MODE_COLOURS: tuple[RGB, RGB, RGB] = ((40, 40, 40), (200, 0, 140), (0, 140, 200))
OVERLAYS = ("trajectories", "goals", "safety_radius", "predictions")
STATUS_COLOURS = {SUCCESS: "success", COLLISION: "collision", TIMEOUT: "timeout"}
AGENT_HEIGHT = 0.3  # m, cylinder height
WALL_HEIGHT = 0.4  # m: above the agents, so a disc pressed on a wall is seen against it
WALL_THICKNESS = 0.1  # m, drawn centred on the segment
PREDICTION_HORIZON = 1.0  # s
PEDESTRIAN_TRAIL = 30  # frames of pedestrian trajectory drawn
RING_SEGMENTS = 48


def cylinder_mesh(segments: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A closed unit cylinder (radius 1, z in [0, 1]): vertices (2S + 2, 3), faces (4S, 3)."""
    angle = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    vertices = np.concatenate(
        [np.c_[ring, np.zeros(segments)], np.c_[ring, np.ones(segments)], [[0, 0, 0], [0, 0, 1]]]
    ).astype(np.float32)
    i = np.arange(segments)
    j = (i + 1) % segments
    bottom, top = np.full(segments, 2 * segments), np.full(segments, 2 * segments + 1)
    faces = np.concatenate(
        [
            np.stack([i, j, segments + j], 1),
            np.stack([i, segments + j, segments + i], 1),
            np.stack([bottom, j, i], 1),
            np.stack([top, segments + i, segments + j], 1),
        ]
    )
    return vertices, faces.astype(np.uint32)


def box_mesh() -> tuple[np.ndarray, np.ndarray]:
    """A closed unit box (x, y in [-1/2, 1/2], z in [0, 1]): vertices (8, 3), faces (12, 3) facing out."""
    vertices = np.array(
        [[x, y, z] for z in (0.0, 1.0) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=np.float32
    )  # vertex index = x + 2 y + 4 z (each 0 or 1)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    faces = [tri for a, b, c, d in quads for tri in ((a, b, c), (a, c, d))]
    return vertices, np.array(faces, dtype=np.uint32)


def wall_boxes(segments: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Instances of :func:`box_mesh` drawing ``segments`` (S, 2, 2) m as walls: positions (S, 3) m,
    rotations about z as wxyz quaternions (S, 4) and scales (S, 3). Each box runs
    ``WALL_THICKNESS / 2`` past both ends of its segment, so the walls of a polygon close its corners
    (and a zero-length segment is a post)."""
    a, b = segments[:, 0].astype(np.float64), segments[:, 1].astype(np.float64)
    d = b - a
    half_angle = np.arctan2(d[:, 1], d[:, 0]) / 2
    zeros = np.zeros(len(segments))
    wxyzs = np.stack([np.cos(half_angle), zeros, zeros, np.sin(half_angle)], axis=1)
    length = np.hypot(d[:, 0], d[:, 1]) + WALL_THICKNESS
    scales = np.stack([length, np.full(len(segments), WALL_THICKNESS), np.full(len(segments), WALL_HEIGHT)], axis=1)
    positions = np.concatenate([(a + b) / 2, zeros[:, None]], axis=1)
    return positions.astype(np.float32), wxyzs.astype(np.float32), scales.astype(np.float32)


def ring_segments(centres: np.ndarray, radii: np.ndarray, z: float) -> np.ndarray:
    """Circles of ``radii`` (C,) m around ``centres`` (C, 2) as line segments (C * RING_SEGMENTS, 2, 3)."""
    angle = np.linspace(0.0, 2 * np.pi, RING_SEGMENTS + 1)
    unit = np.stack([np.cos(angle), np.sin(angle)], axis=1)  # (S + 1, 2)
    points = centres[:, None] + radii[:, None, None] * unit  # (C, S + 1, 2)
    segments = np.stack([points[:, :-1], points[:, 1:]], axis=2).reshape(-1, 2, 2)
    return _lift(segments, z)


def _lift(points: np.ndarray, z: float) -> np.ndarray:
    """(..., 2) -> (..., 3) at height ``z``."""
    return np.concatenate([points, np.full(points.shape[:-1] + (1,), z)], axis=-1).astype(np.float32)


def agent_colours(frame: Frame) -> np.ndarray:
    """(N, 3) uint8: robots by status (running, success, collision, timeout), pedestrians orange."""
    colours = np.tile(np.array(COLOURS["pedestrian"], np.uint8), (len(frame.radii), 1))
    for r, status in enumerate(frame.status):
        colours[r] = COLOURS[STATUS_COLOURS.get(int(status), "robot")]
    return colours


def observed_obstacles(frame: Frame) -> tuple[np.ndarray, ...]:
    """The S observed obstacle slots of all robots: robot index (S,), position (S, 2) m,
    velocity (S, 2) m/s, radius (S,) m and slot index (S,), read back from the observation
    (layout ``[8 robot values] + K x [x, y, vx, vy, R, mask]``)."""
    obs = frame.observations
    slots = obs[:, 8:].reshape(obs.shape[0], -1, 6)
    robot, k = np.nonzero(slots[..., 5] > 0.5)
    chosen = slots[robot, k]
    return robot, chosen[:, 0:2], chosen[:, 2:4], chosen[:, 4], k


def predicted_mode_velocities(velocity: np.ndarray, slot: np.ndarray, meta: dict[str, Any]) -> np.ndarray:
    """(S, 3, 2) m/s mode means of the observed obstacles' velocities (S, 2) in observation slots
    ``slot`` (S,): the robots' GMM (``meta["robot_gmm"]``) in the robot slots, the pedestrians'
    (``meta["gmm"]``) in the others, as the safety layers predict them."""

    def means(gmm: dict[str, Any], v: np.ndarray) -> np.ndarray:
        return (
            constant_velocity_gmm(
                torch.as_tensor(v, dtype=torch.float32).reshape(1, -1, 2),
                gmm["weights"],
                gmm["stds"],
                gmm["lateral_ratio"],
            )
            .means[0]
            .numpy()
        )

    out = means(meta["gmm"], velocity)
    start, stop = meta.get("robot_slots", (0, 0))
    robots = (slot >= start) & (slot < stop)
    if robots.any():
        out[robots] = means(meta["robot_gmm"], velocity[robots])
    return out


def robot_betas(frame: Frame) -> np.ndarray:
    """(R,) Σβ of each robot over its observed obstacle slots (NaN without a risk level or obstacle)."""
    obs = frame.observations
    observed = obs[:, 8:].reshape(obs.shape[0], -1, 6)[..., 5] > 0.5
    total = np.where(observed, frame.beta, 0.0).sum(axis=1)
    return np.where(observed.any(axis=1), total, np.nan)


class SceneView:
    """One world drawn under the scene node ``/{name}``, shifted by ``offset`` (x, y) m."""

    def __init__(
        self,
        scene: viser.SceneApi,
        name: str,
        arena_size: float,
        offset: tuple[float, float] = (0.0, 0.0),
        title: str | None = None,
    ) -> None:
        self.scene, self.root = scene, f"/{name}"
        self.arena_size = arena_size
        self._nodes: dict[str, Any] = {}
        self._walls: list[Any] | None = None  # the meta's segments the walls node draws
        root = scene.add_frame(self.root, show_axes=False, position=(offset[0], offset[1], 0.0))
        half = arena_size / 2
        floor = scene.add_box(
            f"{self.root}/floor",
            color=COLOURS["floor"],
            dimensions=(arena_size, arena_size, 0.02),
            position=(0.0, 0.0, -0.02),
            cast_shadow=False,
            receive_shadow=False,
        )
        corners = np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
        border = np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)
        self._static = [
            floor,
            scene.add_line_segments(f"{self.root}/border", _lift(border, 0.005), COLOURS["border"], thickness=0.05),
        ]
        if title:
            self._static.append(
                scene.add_label(
                    f"{self.root}/title",
                    title,
                    position=(-half, half + 0.3, 0.0),
                    anchor="bottom-left",
                    font_screen_scale=1.2,
                )
            )
        self._static.append(root)

    def remove(self) -> None:
        """Take this world out of the scene."""
        for node in [*self._nodes.values(), *self._static]:
            node.remove()
        self._nodes.clear()
        self._static.clear()

    def draw(
        self, frame: Frame, trail: np.ndarray, meta: dict[str, Any], overlays: dict[str, bool], goal_radius: float = 0.3
    ) -> None:
        """Show ``frame``; ``trail`` (T, N, 2) m are the positions up to it; ``meta`` the recording's
        (its motion models: ``gmm``, ``robot_gmm``, ``robot_slots``; its static ``segments``);
        ``overlays`` which of :data:`OVERLAYS` to show."""
        self._draw_walls(meta.get("segments", []))
        R = len(frame.status)
        n = len(frame.radii)
        scales = np.stack([frame.radii, frame.radii, np.full(n, AGENT_HEIGHT)], axis=1)
        self._mesh("agents", _lift(frame.positions, 0.0), scales, agent_colours(frame), True)
        self._mesh(
            "goals",
            _lift(frame.goals[:R], 0.0),
            np.tile([goal_radius, goal_radius, 0.03], (R, 1)),
            np.tile(np.array(COLOURS["goal"], np.uint8), (R, 1)),
            overlays["goals"],
        )
        robot_steps = np.stack([trail[:-1, :R], trail[1:, :R]], axis=2).reshape(-1, 2, 2)
        recent = trail[-PEDESTRIAN_TRAIL:, R:]
        ped_steps = np.stack([recent[:-1], recent[1:]], axis=2).reshape(-1, 2, 2)
        self._segments("robot_trail", _lift(robot_steps, 0.01), COLOURS["robot_trail"], overlays["trajectories"], 0.06)
        self._segments(
            "pedestrian_trail", _lift(ped_steps, 0.005), COLOURS["pedestrian_trail"], overlays["trajectories"], 0.03
        )
        self._draw_safety(frame, meta, overlays)

    def _draw_walls(self, segments: list[Any]) -> None:
        """The walls of ``segments`` (a meta's list), built when they differ from those drawn: once
        per recording, and again in a live world only when a reset or swap changed its geometry."""
        if segments == self._walls:
            return
        self._walls = segments
        node = self._nodes.pop("walls", None)
        if node is not None:
            node.remove()
        boxes = recorded_segments({"segments": segments})
        if len(boxes) == 0:
            return  # open space (and viser's batched meshes need an instance)
        positions, wxyzs, scales = wall_boxes(boxes)
        vertices, faces = box_mesh()
        self._nodes["walls"] = self.scene.add_batched_meshes_simple(
            f"{self.root}/walls",
            vertices,
            faces,
            batched_wxyzs=wxyzs,
            batched_positions=positions,
            batched_scales=scales,
            batched_colors=np.tile(np.array(COLOURS["wall"], np.uint8), (len(boxes), 1)),
            lod="off",
            cast_shadow=False,
            receive_shadow=False,
        )

    def _draw_safety(self, frame: Frame, meta: dict[str, Any], overlays: dict[str, bool]) -> None:
        """Safety rings and predicted mode velocities of the running robots' observed obstacles."""
        robot, position, velocity, radius, k = observed_obstacles(frame)
        running = frame.status[robot] == RUNNING  # ended robots have left the world
        robot, position, velocity, radius, k = (x[running] for x in (robot, position, velocity, radius, k))
        safety = frame.radii[robot] + radius + np.nan_to_num(frame.delta_r[robot, k])  # robots are agents 0..R-1
        infeasible = frame.infeasible[robot]
        for key, chosen in (("safety", ~infeasible), ("safety_infeasible", infeasible)):
            rings = ring_segments(frame.positions[robot][chosen], safety[chosen], AGENT_HEIGHT + 0.02)
            self._segments(key, rings, COLOURS[key], overlays["safety_radius"], 0.04)
        self._draw_betas(frame, overlays["safety_radius"])
        means = predicted_mode_velocities(velocity, k, meta)
        for m, colour in enumerate(MODE_COLOURS):
            arrows = np.stack([position, position + PREDICTION_HORIZON * means[:, m]], axis=1)
            self._arrows(f"mode_{m}", _lift(arrows, AGENT_HEIGHT + 0.05), colour, overlays["predictions"])

    def _draw_betas(self, frame: Frame, visible: bool) -> None:
        """A label ``β = Σβ`` above each running robot with a risk level (its safety layer's)."""
        betas = robot_betas(frame)
        for r, beta in enumerate(betas):
            key, shown = f"beta_{r}", visible and frame.status[r] == RUNNING and not np.isnan(beta)
            node = self._nodes.get(key)
            if not shown:
                if node is not None:
                    node.visible = False
                continue
            x, y = frame.positions[r]
            text, position = f"β = {beta:.3f}", (float(x), float(y), AGENT_HEIGHT + 0.1)
            if node is None:
                self._nodes[key] = self.scene.add_label(
                    f"{self.root}/{key}", text, position=position, anchor="bottom-center"
                )
                continue
            node.text, node.position, node.visible = text, position, True

    # ------------------------------------------------------------------ nodes

    def _mesh(self, key: str, positions: np.ndarray, scales: np.ndarray, colours: np.ndarray, visible: bool) -> None:
        node = self._nodes.get(key)
        if node is not None and len(node.batched_positions) != len(positions):
            # a batched mesh's instance count is fixed at creation: a swapped crowd gets a new node
            self._nodes.pop(key).remove()
            node = None
        if node is None:
            vertices, faces = cylinder_mesh()
            self._nodes[key] = self.scene.add_batched_meshes_simple(
                f"{self.root}/{key}",
                vertices,
                faces,
                batched_wxyzs=np.tile([1.0, 0, 0, 0], (len(positions), 1)),
                batched_positions=positions,
                batched_scales=scales,
                batched_colors=colours,
                lod="off",
                cast_shadow=False,
                receive_shadow=False,
                visible=visible,
            )
            return
        node.batched_positions, node.batched_scales, node.batched_colors = positions, scales, colours
        node.visible = visible

    def _segments(
        self, key: str, points: np.ndarray, colour: tuple[int, int, int], visible: bool, thickness: float
    ) -> None:
        self._lines(
            key,
            points,
            colour,
            visible,
            lambda name: self.scene.add_line_segments(name, points, colour, thickness=thickness),
        )

    def _arrows(self, key: str, points: np.ndarray, colour: tuple[int, int, int], visible: bool) -> None:
        self._lines(
            key,
            points,
            colour,
            visible,
            lambda name: self.scene.add_arrows(
                name, points, colour, shaft_radius=0.03, head_radius=0.08, head_length=0.15
            ),
        )

    def _lines(self, key: str, points: np.ndarray, colour: tuple[int, int, int], visible: bool, create) -> None:
        node = self._nodes.get(key)
        if len(points) == 0 or not visible:
            if node is not None:
                node.visible = False  # viser's line nodes need at least one segment: hide, do not empty
            return
        if node is None:
            self._nodes[key] = create(f"{self.root}/{key}")
            return
        node.points = points
        node.visible = True
