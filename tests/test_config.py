"""Every wrong configuration value raises an error that names the field and what is allowed."""

import argparse

import pytest

import marl_crowd
from marl_crowd.config import add_world_arguments, world_config, world_kwargs_from_args


@pytest.mark.parametrize("kwargs, message", [
    ({"pedestrian_radius": -0.1}, r"pedestrians.radius must be > 0"),
    ({"robot_radius": 0.0}, r"robot.radius must be > 0"),
    ({"gmm_weights": (0.5, 0.2, 0.2)}, r"motion_noise.weights must be summing to 1"),
    ({"gmm_weights": (1.2, -0.1, -0.1)}, r"motion_noise.weights must be non-negative"),
    ({"gmm_stds": (0.1, 0.2)}, r"motion_noise.stds must be 3 values"),
    ({"num_pedestrians": 400}, r"pedestrians.num=400 .* at most \d+ pedestrians"),
    ({"num_pedestrians": 60, "pedestrian_radius": 0.5}, r"does not fit"),
    ({"num_pedestrians": -1}, r"pedestrians.num must be an integer >= 0"),
    ({"scenario": "maze"}, r"scenario must be one of \['circle_crossing', 'random', 'square_crossing'\]"),
    ({"pedestrian_policy": "zombie"}, r"pedestrians.policy must be one of .*'external'.*'sfm'"),
    ({"robot_model": "car"}, r"robot.model must be one of \('single_integrator', 'unicycle'\)"),
    ({"num_robots": 0}, r"num_robots must be an integer >= 1"),
    ({"max_steps": 0}, r"max_steps must be an integer >= 1"),
    ({"dt": -0.1}, r"dt must be > 0"),
    ({"pedestrian_speed_range": (1.5, 0.5)}, r"pedestrians.speed_range must be"),
    ({"num_obstacles": 0}, r"observation.num_obstacles must be an integer >= 1"),
    ({"observation_frame": "polar"}, r"observation.frame must be one of"),
    ({"sfm_b": 0.0}, r"SocialForceConfig.b must be > 0"),
    ({"min_start_goal_distance": 20.0}, r"robot.min_start_goal_distance must be < 0.9 x the arena diagonal"),
    ({"discount": 1.5}, r"discount must be in \(0, 1\]"),
])
def test_bad_values_name_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        world_config(**kwargs)
    with pytest.raises(ValueError, match=message):
        marl_crowd.parallel_env(**kwargs)


def test_unknown_option_lists_the_allowed_ones():
    with pytest.raises(TypeError, match=r"unknown world option\(s\) \['num_peds'\]; allowed: .*num_pedestrians"):
        marl_crowd.make_world(2, num_peds=3)


def test_defaults_are_the_papers():
    cfg = world_config()
    assert (cfg.arena_size, cfg.dt, cfg.max_steps) == (12.0, 0.1, 400)
    assert (cfg.pedestrians.num, cfg.pedestrians.radius, cfg.pedestrians.speed_range) == (20, 0.4, (0.5, 1.5))
    assert (cfg.pedestrians.sfm.ki, cfg.pedestrians.sfm.a, cfg.pedestrians.sfm.b) == (3.0, 8.0, 0.2)
    assert (cfg.robot.radius, cfg.robot.v_max, cfg.robot.goal_radius, cfg.robot.start_goal_distance) == (
        0.3, 1.5, 0.3, 8.0)
    unicycle = world_config(robot_model="unicycle").robot
    assert (unicycle.goal_radius, unicycle.start_goal_distance, unicycle.omega_max) == (0.6, 6.0, 1.5)
    assert world_config(robot_model="unicycle", goal_tolerance=0.4).robot.goal_radius == 0.4
    assert cfg.motion_noise.weights == (0.6, 0.2, 0.2) and cfg.motion_noise.stds == (0.1, 0.2, 0.2)


def test_command_line_overrides_use_the_same_names():
    parser = argparse.ArgumentParser()
    add_world_arguments(parser)
    args = parser.parse_args(["--num-pedestrians", "30", "--robot-model", "unicycle", "--motion-noise", "false",
                              "--pedestrian-speed-range", "0.5", "2.0"])
    kwargs = world_kwargs_from_args(args)
    assert kwargs == {"num_pedestrians": 30, "robot_model": "unicycle", "motion_noise": False,
                      "pedestrian_speed_range": [0.5, 2.0]}
    cfg = world_config(**kwargs)
    assert cfg.pedestrians.num == 30 and cfg.pedestrians.speed_range == (0.5, 2.0) and not cfg.motion_noise.enabled
    with pytest.raises(SystemExit):
        parser.parse_args(["--motion-noise", "maybe"])
