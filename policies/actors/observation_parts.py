"""Read the robot observation back into its parts, given its layout (as data, from the env).

Layout (``ObservationLayout.to_dict()``): ``[x, y, x_g, y_g, v_x, v_y, theta, R_r]`` then
``num_obstacles`` x ``[x_o, y_o, v_ox, v_oy, R_o, mask]``.
"""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor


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


def split_observation(observations: Tensor, layout: dict) -> RobotObservation:
    """observations (N, D) -> :class:`RobotObservation`; checks D against the layout."""
    k, robot_dim, obstacle_dim = layout["num_obstacles"], layout["robot_state_dim"], layout["obstacle_dim"]
    expected = robot_dim + k * obstacle_dim
    if observations.shape[-1] != expected:
        raise ValueError(f"observations have {observations.shape[-1]} features, the layout {layout} needs {expected}")
    obstacles = observations[..., robot_dim:].reshape(*observations.shape[:-1], k, obstacle_dim)
    return RobotObservation(
        state=observations[..., [0, 1, 6]],
        goal=observations[..., 2:4],
        velocity=observations[..., 4:6],
        radius=observations[..., 7],
        obstacle_pos=obstacles[..., 0:2],
        obstacle_vel=obstacles[..., 2:4],
        obstacle_radius=obstacles[..., 4],
        obstacle_mask=obstacles[..., 5] > 0.5,
    )
