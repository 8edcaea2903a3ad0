"""Robots among robots (issue 29): the reciprocal robot rows and the deadlock-breaking turn of the
safety layer, by hand and on two robots head-on in a corridor."""

import math

import pytest
import torch

import marl_crowd
from marl_crowd.controllers import make_controller
from marl_crowd.policies.observation import ObservationLayout, split_observation
from marl_crowd.policies.obstacle_motion import obstacle_gmm, slot_alpha
from marl_crowd.safety.barrier import control_point
from marl_crowd.safety.filter import DEADLOCK_FRACTION, FilterConfig, deadlock_nominal


def test_deadlock_nominal_turns_only_the_rows_held_still():
    u_nom = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.05, 0.0]], dtype=torch.float64)
    u_safe = torch.tensor([[0.05, 0.0], [0.5, 0.0], [0.0, 0.0]], dtype=torch.float64)  # held, moving, nominal ~0
    g = torch.eye(2, dtype=torch.float64).expand(3, 2, 2)
    turned = deadlock_nominal(u_nom, u_safe, g, math.pi / 6)
    # clockwise by 30 degrees: (cos 30, -sin 30); the others keep their nominal
    torch.testing.assert_close(turned[0], torch.tensor([math.sqrt(3) / 2, -0.5], dtype=torch.float64))
    torch.testing.assert_close(turned[1:], u_nom[1:])
    assert deadlock_nominal(u_nom[1:], u_safe[1:], g[1:], 0.5) is None
    # a unicycle's control point velocity g u is the one turned (g is its look-ahead Jacobian)
    state = torch.tensor([[0.0, 0.0, 0.7]], dtype=torch.float64)
    _, g_u = control_point(state, "unicycle", 0.2)
    u = torch.tensor([[1.0, 0.3]], dtype=torch.float64)
    turned = deadlock_nominal(u, DEADLOCK_FRACTION * 0.5 * u, g_u, 0.4)
    velocity, wanted = (g_u @ turned.unsqueeze(-1)).squeeze(-1), (g_u @ u.unsqueeze(-1)).squeeze(-1)
    angle = math.atan2(float(velocity[0, 1]), float(velocity[0, 0])) - math.atan2(
        float(wanted[0, 1]), float(wanted[0, 0])
    )
    assert angle == pytest.approx(-0.4) and float(velocity.norm()) == pytest.approx(float(wanted.norm()))
    for bad in (-0.1, math.pi / 2, float("nan")):
        with pytest.raises(ValueError, match="deadlock_turn must be in"):
            FilterConfig(deadlock_turn=bad)


def test_reciprocal_rows_see_robots_standing_and_take_half_the_gain():
    layout = ObservationLayout(3, "world", "single_integrator", num_robot_obstacles=1)
    obs = torch.zeros(1, layout.size)
    slots = obs[:, layout.obstacles].view(1, 3, 6)
    slots[0, :, 2] = torch.tensor([1.0, -0.5, 0.8])  # v_x of two pedestrians and one robot
    slots[0, :, 5] = 1.0
    parts = split_observation(obs, layout)
    people, robots = ((1.0, 0.0, 0.0), (0.1, 0.1, 0.1), 0.3), ((1.0, 0.0, 0.0), (0.05, 0.05, 0.05), 0.3)
    predicted = obstacle_gmm(parts, people, robots).mean()
    reciprocal = obstacle_gmm(parts, people, robots, "reciprocal").mean()
    torch.testing.assert_close(predicted[0, :, 0], torch.tensor([1.0, -0.5, 0.8]))
    torch.testing.assert_close(reciprocal[0, :, 0], torch.tensor([1.0, -0.5, 0.0]))  # the robot stands
    assert slot_alpha(parts, 2.0, "predicted") is None
    torch.testing.assert_close(slot_alpha(parts, 2.0, "reciprocal"), torch.tensor([[2.0, 2.0, 1.0]]))
    with pytest.raises(ValueError, match="robot_rows must be one of"):
        slot_alpha(parts, 2.0, "halved")


def head_on(controller: str, steps: int = 300) -> tuple[int, torch.Tensor, torch.Tensor]:
    """Two single-integrator robots 6 m apart facing each other in the middle of a corridor (4 m,
    the scenario's width), goals swapped, nobody else near: the steps until both ended, and their
    episodes' success and robot-collision flags."""
    world = marl_crowd.make_world(
        1, seed=0, num_robots=2, num_pedestrians=1, scenario="corridor", num_obstacles=2,
        num_robot_obstacles=1, num_segment_points=4, respawn_robots=False, max_steps=steps,
    )  # fmt: skip
    world.set_state(
        positions=torch.tensor([[[-3.0, 0.0], [3.0, 0.0], [40.0, 40.0]]]),
        goals=torch.tensor([[[3.0, 0.0], [-3.0, 0.0], [40.0, 41.0]]]),
        velocities=torch.zeros(1, 3, 2),
    )
    policy, obs, records, taken = make_controller(controller, world), world.observations(), [], 0
    while world.present[0, :2].any() and taken < steps:
        result = world.step(policy(obs.reshape(2, -1)).reshape(1, 2, 2))
        obs, taken = result.observations, taken + 1
        records.append(result.episodes)
    ended = [r for r in records if len(r.robot)]
    success = torch.cat([r.success for r in ended])
    collision = torch.cat([r.collision_robot for r in ended])
    return taken, success, collision


@pytest.mark.parametrize("layer", ["cbf_qp", "cvar_bf_qp"])
def test_two_robots_head_on_in_a_corridor(layer):
    # predicted rows: each answers the other's last velocity, they brake and advance in turn and collide
    _, success, collision = head_on(layer)
    assert collision.all() and not success.any()
    # each its half of the pair's barrier, and the right-hand turn when held still: both pass, no time-out
    steps, success, collision = head_on(f"{layer}[robot_rows=reciprocal,deadlock_turn=0.5]")
    assert success.tolist() == [True, True] and not collision.any() and steps < 150
