"""Robot models: each one's step against hand-computed cases, the acceleration-limited unicycle's
limits and state, its configuration errors, and worlds and controllers that drive it."""

import math

import pytest
import torch

import marl_crowd
from marl_crowd.evaluation import evaluate
from marl_crowd.fast_step import unsupported
from marl_crowd.policies.robot_models import (
    ROBOT_MODELS,
    RobotLimits,
    SingleIntegrator,
    Unicycle,
    UnicycleDynamic,
    robot_model,
)
from marl_crowd.policies.robots.tracking import VelocityTracking

DT = 0.1


def one_step(model, control, position=(0.0, 0.0), heading=0.0, speed=None):
    """One step of one robot; ``speed`` is the dynamic unicycle's state (None: no extra state)."""
    state = torch.zeros(1, 0) if speed is None else torch.tensor([[speed]])
    return model.step(torch.tensor([position]), torch.tensor([heading]), state, torch.tensor([control]), DT)


def close(actual, expected):
    torch.testing.assert_close(actual, torch.tensor(expected, dtype=torch.float32), atol=1e-6, rtol=0)


def test_the_registry_holds_the_three_models_by_name():
    expected = {"single_integrator": SingleIntegrator, "unicycle": Unicycle, "unicycle_dynamic": UnicycleDynamic}
    assert expected == ROBOT_MODELS
    assert [cls.state_names for cls in ROBOT_MODELS.values()] == [(), (), ("speed",)]
    with pytest.raises(ValueError, match="describe a unicycle"):
        UnicycleDynamic(RobotLimits(model="unicycle"))


def test_single_integrator_saturates_along_the_command_and_keeps_its_heading_at_rest():
    model = robot_model(RobotLimits("single_integrator", v_max=1.5))
    motion = one_step(model, [3.0, 4.0])  # speed 5 -> 1.5 along (0.6, 0.8)
    close(motion.position, [[0.09, 0.12]])
    close(motion.velocity, [[0.9, 1.2]])
    close(motion.control, [[0.9, 1.2]])
    close(motion.heading, [math.atan2(0.8, 0.6)])
    close(one_step(model, [0.0, 0.0], heading=1.0).heading, [1.0])
    assert model.action_bounds() == ((-1.5, -1.5), (1.5, 1.5))


def test_unicycle_moves_along_its_heading_and_wraps_it():
    model = robot_model(RobotLimits("unicycle", v_max=1.5, omega_max=math.pi / 2))
    motion = one_step(model, [1.0, 0.5], heading=math.pi / 2)
    close(motion.position, [[0.0, 0.1]])
    close(motion.heading, [math.pi / 2 + 0.05])
    close(motion.velocity, [[0.0, 1.0]])
    close(one_step(model, [3.0, -4.0]).control, [[1.5, -math.pi / 2]])
    # 3.1 + 0.1 pi/2 = 3.257 > pi: wrapped to 3.257 - 2 pi
    close(one_step(model, [0.0, 4.0], heading=3.1).heading, [3.1 + 0.1 * math.pi / 2 - 2 * math.pi])
    assert model.action_bounds() == ((-1.5, -math.pi / 2), (1.5, math.pi / 2))


def test_unicycle_dynamic_moves_with_the_speed_it_had_then_accelerates():
    model = robot_model(RobotLimits("unicycle_dynamic", v_max=1.5, omega_max=math.pi / 2, acceleration_max=3.0))
    motion = one_step(model, [2.0, 1.0], speed=1.0)  # a = 2 m/s^2, omega = 1 rad/s, heading 0
    close(motion.position, [[0.1, 0.0]])  # moved at 1 m/s along the old heading
    close(motion.state, [[1.2]])  # v' = 1 + 0.1 * 2
    close(motion.heading, [0.1])
    close(motion.velocity, [[1.2 * math.cos(0.1), 1.2 * math.sin(0.1)]])  # the state's velocity
    close(motion.control, [[2.0, 1.0]])
    close(motion.drive, [[1.0, 1.0]])  # [v, omega] it moved with: what the rewards penalise
    assert model.action_bounds() == ((-3.0, -math.pi / 2), (3.0, math.pi / 2))


@pytest.mark.parametrize(
    "speed, control, executed, new_speed",
    [
        (1.0, [10.0, 10.0], [3.0, math.pi / 2], 1.3),  # |a| <= acceleration_max, |omega| <= omega_max
        (1.0, [-10.0, -10.0], [-3.0, -math.pi / 2], 0.7),
        (1.4, [3.0, 0.0], [3.0, 0.0], 1.5),  # v <= v_max
        (0.1, [-3.0, 0.0], [-3.0, 0.0], 0.0),  # forward only: v >= 0, as the authors'
    ],
)
def test_unicycle_dynamic_saturates_acceleration_turn_rate_and_speed(speed, control, executed, new_speed):
    model = robot_model(RobotLimits("unicycle_dynamic", v_max=1.5, omega_max=math.pi / 2, acceleration_max=3.0))
    motion = one_step(model, control, speed=speed)
    close(motion.control, [executed])
    close(motion.state, [[new_speed]])


def test_unicycle_dynamic_speeds_up_at_its_acceleration_limit_from_rest():
    world = marl_crowd.make_world(1, robot_model="unicycle_dynamic", num_pedestrians=1, motion_noise=False)
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [9.0, 9.0]]]),
        goals=torch.tensor([[[8.0, 0.0], [9.0, -9.0]]]),
        headings=torch.zeros(1, 2),
        velocities=torch.zeros(1, 2, 2),
        robot_state=torch.zeros(1, 1, 1),
    )
    for _ in range(7):
        world.step(torch.tensor([[[100.0, 0.0]]]))
    # speeds 0, 0.3, ..., 1.5 (v_max), 1.5: it moved 0.1 * (0 + 0.3 + 0.6 + 0.9 + 1.2 + 1.5 + 1.5) m
    close(world.robot_state[0, 0], [1.5])
    close(world.positions[0, 0], [0.6, 0.0])
    close(world.velocities[0, 0], [1.5, 0.0])


def test_from_velocity_control_reaches_the_asked_speed_in_one_step():
    model = robot_model(RobotLimits("unicycle_dynamic"))
    heading = torch.tensor([0.7])
    velocity = 1.0 * torch.stack([heading.cos(), heading.sin()], dim=-1)  # observed at 1 m/s
    control = model.from_velocity_control(torch.tensor([[1.2, 0.3]]), velocity, heading, DT)
    close(control, [[2.0, 0.3]])  # (1.2 - 1) / 0.1
    close(one_step(model, control[0].tolist(), heading=0.7, speed=1.0).state, [[1.2]])
    for name in ("single_integrator", "unicycle"):  # the velocity-level models' control is that one
        u = torch.tensor([[0.4, -0.2]])
        assert robot_model(RobotLimits(name)).from_velocity_control(u, velocity, heading, DT) is u


@pytest.mark.parametrize(
    "options, field, allowed",
    [
        ({"acceleration_max": 0.0}, "acceleration_max", "> 0 m/s^2"),
        ({"acceleration_max": float("inf")}, "acceleration_max", "> 0 m/s^2"),
        ({"robot_model": "bicycle"}, "robot_model", "'unicycle_dynamic'"),
    ],
)
def test_bad_robot_options_name_the_field_and_the_allowed_values(options, field, allowed):
    with pytest.raises(ValueError, match=field) as error:
        marl_crowd.make_world(1, **options)
    assert allowed in str(error.value)


def test_a_dynamic_world_resets_its_speed_and_reports_the_state_velocity():
    world = marl_crowd.make_world(3, robot_model="unicycle_dynamic", seed=4)
    assert world.robot_state.shape == (3, 1, 1) and world.config.robot.goal_radius == 0.6
    for _ in range(10):
        world.step(torch.tensor([3.0, 0.2]).expand(3, 1, 2))
    speed, heading = world.robot_state[..., 0], world.headings[:, :1]
    close(world.velocities[:, :1], torch.stack([speed * heading.cos(), speed * heading.sin()], -1).tolist())
    assert bool((speed > 0).all())
    world.reset()
    assert bool((world.robot_state == 0).all()) and bool((world.velocities == 0).all())
    assert "unicycle_dynamic" in unsupported(world)
    with pytest.raises(ValueError, match="no twin of the unicycle_dynamic"):
        marl_crowd.make_world(1, robot_model="unicycle_dynamic", step_path="fused").step(torch.zeros(1, 1, 2))


def test_the_pettingzoo_action_space_is_the_models():
    env = marl_crowd.parallel_env(robot_model="unicycle_dynamic", acceleration_max=2.0)
    space = env.action_space("robot_0")
    assert space.low.tolist() == pytest.approx([-2.0, -math.pi / 2])
    assert space.high.tolist() == pytest.approx([2.0, math.pi / 2])


@pytest.mark.parametrize("name", ["goal_seeking", "cbf_qp", "cvar_bf_qp", "p_control", "goal_seeking+sf"])
def test_velocity_level_controllers_drive_the_dynamic_unicycle_through_its_twin(name):
    world = marl_crowd.make_world(2, robot_model="unicycle_dynamic", seed=1)
    controller = marl_crowd.make_controller(name, world)
    assert isinstance(controller, VelocityTracking)
    assert controller.inner.layout.robot_model == "unicycle"
    flat = world.observations().reshape(2, -1)
    controls = controller(flat)
    assert controller.safety_pass is controller.inner.safety_pass  # the filter's log, in [v, omega]
    assert (controller.safety_pass is None) == (name in ("goal_seeking", "p_control"))
    twin = controller.inner(flat)  # the unicycle's [v, omega]; the robot stands, so a = v / dt
    torch.testing.assert_close(controls, torch.stack([twin[:, 0] / DT, twin[:, 1]], dim=-1))


def test_the_oracle_refuses_the_dynamic_unicycle_naming_the_models_it_plans_for():
    world = marl_crowd.make_world(1, robot_model="unicycle_dynamic")
    for name in ("oracle", "oracle+sf"):
        with pytest.raises(ValueError, match=r"oracle plans for the robot models \('single_integrator', 'unicycle'\)"):
            marl_crowd.make_controller(name, world)


def head_on(controller_name):
    """A dynamic unicycle at full speed toward a standing pedestrian 3 m ahead, on the way to its
    goal; returns the smallest clearance over 60 steps and whether it collided."""
    world = marl_crowd.make_world(
        1, robot_model="unicycle_dynamic", num_pedestrians=1, pedestrian_policy="external", motion_noise=False
    )
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [3.0, 0.0]]]),
        goals=torch.tensor([[[8.0, 0.0], [3.0, 0.0]]]),
        headings=torch.zeros(1, 2),
        velocities=torch.tensor([[[1.5, 0.0], [0.0, 0.0]]]),
        robot_state=torch.full((1, 1, 1), 1.5),
    )
    controller = marl_crowd.make_controller(controller_name, world)
    observations, collided = world.observations(), False
    for _ in range(60):
        if not bool(world.present[0, 0]):
            break
        result = world.step(controller(observations[0]).unsqueeze(0), torch.zeros(1, 1, 2))
        observations, collided = result.observations, collided or bool(result.episodes.collision.any())
    return world.min_clearance[0, 0].item(), collided


def test_the_cbf_qp_keeps_the_dynamic_unicycle_clear_where_goal_seeking_hits():
    assert head_on("goal_seeking")[1]
    clearance, collided = head_on("cbf_qp")
    assert not collided and clearance > 0


def test_dynamic_unicycle_episodes_run_and_repeat_with_a_seed():
    options = {"seeds": 2, "episodes": 4, "robot_model": "unicycle_dynamic", "max_steps": 60, "num_pedestrians": 8}
    first, again = evaluate("cvar_bf_qp", **options), evaluate("cvar_bf_qp", **options)
    assert first["runs"] == again["runs"]
    total = sum(run[key] for run in first["runs"] for key in ("success_rate", "collision_rate", "timeout_rate"))
    assert total == pytest.approx(200.0)  # every episode ended one way, in each of the two runs


def test_the_control_point_and_its_map_are_the_unicycles_for_the_dynamic_unicycle():
    limits = {"v_max": 1.5, "omega_max": math.pi / 2, "lookahead": 0.2}
    dynamic = robot_model(RobotLimits("unicycle_dynamic", **limits))
    kinematic = robot_model(RobotLimits("unicycle", **limits))
    state = torch.tensor([[1.0, 2.0, math.pi / 2]])
    point, g = dynamic.control_point(state)
    close(point, [[1.0, 2.2]])  # 0.2 m ahead along the heading
    close(g, [[[0.0, -0.2], [1.0, 0.0]]])  # p_dot = v [cos, sin] + l omega [-sin, cos]
    wanted = torch.tensor([[0.02, 0.5]])  # m/s at the point: 0.5 along the heading, 0.02 to its right
    control = dynamic.from_point_velocity(wanted, state[:, 2])
    close(control, [[0.5, -0.1]])  # omega = -0.02 / 0.2
    torch.testing.assert_close(control, kinematic.from_point_velocity(wanted, state[:, 2]))
    close(torch.bmm(g, control.unsqueeze(-1)).squeeze(-1), wanted.tolist())
    holonomic = robot_model(RobotLimits("single_integrator"))
    assert holonomic.from_point_velocity(wanted, state[:, 2]) is wanted
    close(holonomic.control_point(state)[0], [[1.0, 2.0]])


def test_set_state_checks_the_shape_of_the_robot_state():
    world = marl_crowd.make_world(2, robot_model="unicycle_dynamic")
    with pytest.raises(ValueError, match=r"robot_state must have shape \(2, 1, 1\)"):
        world.set_state(robot_state=torch.zeros(2, 1))
    assert marl_crowd.make_world(1).robot_state.shape == (1, 1, 0)  # the velocity-level models keep none


def test_an_ended_dynamic_unicycle_stays_where_it_ended():
    world = marl_crowd.make_world(1, robot_model="unicycle_dynamic", num_pedestrians=1, motion_noise=False)
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [9.0, 9.0]]]),
        goals=torch.tensor([[[0.7, 0.0], [9.0, -9.0]]]),  # within the 0.6 m goal radius after one move
        headings=torch.zeros(1, 2),
        velocities=torch.tensor([[[1.5, 0.0], [0.0, 0.0]]]),
        robot_state=torch.full((1, 1, 1), 1.5),
    )
    assert bool(world.step(torch.zeros(1, 1, 2)).episodes.success.all())
    arrived = world.positions[0, 0].clone()
    close(arrived, [0.15, 0.0])
    for _ in range(3):
        world.step(torch.tensor([[[3.0, 1.0]]]))
    close(world.positions[0, 0], arrived.tolist())
    close(world.robot_state[0, 0], [0.0])
