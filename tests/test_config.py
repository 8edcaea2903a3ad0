"""Every wrong configuration value raises an error that names the field and what is allowed: the flat
option the user typed (``num_pedestrians``), or the dotted path when the typed config is built directly."""

import argparse
import math
import os
import re

import pytest
import torch

import marl_crowd
from marl_crowd.config import (
    FLAT_FIELDS,
    FieldError,
    PedestrianConfig,
    RobotConfig,
    WorldConfig,
    _annotation,
    add_world_arguments,
    flat_value,
    world_config,
    world_kwargs_from_args,
)
from marl_crowd.scenarios import SCENARIOS


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"pedestrian_radius": -0.1}, r"pedestrian_radius must be a number > 0"),
        ({"robot_radius": 0.0}, r"robot_radius must be a number > 0"),
        ({"gmm_weights": (0.5, 0.2, 0.2)}, r"gmm_weights must be summing to 1"),
        ({"gmm_weights": (1.2, -0.1, -0.1)}, r"gmm_weights must be non-negative"),
        ({"gmm_stds": (0.1, 0.2)}, r"gmm_stds must be 3 finite numbers"),
        ({"num_pedestrians": 400}, r"^num_pedestrians=400 with pedestrian_radius=0.4 does not fit .* at most \d+ "),
        ({"num_pedestrians": 60, "pedestrian_radius": 0.5}, r"does not fit the arena \(arena_size=12.0 m\)"),
        (
            {"num_pedestrians": -1},
            r"^num_pedestrians must be an integer >= 0, got -1 \(WorldConfig field pedestrians.num\)$",
        ),
        (
            {"scenario": "maze"},
            r"scenario must be one of \['circle_crossing', 'circle_swap', 'corridor', 'doorway', 'eth_ucy', "
            r"'intersection', 'map', 'paper', 'parallel_traffic', 'random', 'room', 'square_crossing', 'square_swap'\]",
        ),
        ({"reward_set": "paper_book"}, r"reward_set must be one of \('paper_text', 'paper_code'\)"),
        ({"wall_half_extent": 0.0}, r"wall_half_extent must be None \(the scenario's rule\) or a number > 0 metres"),
        (
            {"pedestrian_policy": "zombie"},
            r"pedestrian_policy: unknown policy 'zombie'; use one of .*'external'.*'sfm'",
        ),
        ({"pedestrian_policy": {"sfm": 0.5, "orca": 0.4}}, r"pedestrian_policy: mixture fractions must sum to 1"),
        ({"pedestrian_policy": {"sfm": 1.5}}, r"pedestrian_policy: the fraction of 'sfm' must be in \[0, 1\]"),
        ({"pedestrian_policy": ["sfm", "orca"]}, r"pedestrian_policy: 2 names for 20 pedestrians"),
        ({"pedestrian_policy": "missing/peds.pt"}, r"pedestrian_policy: no learned-pedestrian checkpoint"),
        ({"robot_model": "car"}, r"robot_model must be one of \('single_integrator', 'unicycle', 'unicycle_dynamic'\)"),
        ({"num_robots": 0}, r"num_robots must be an integer >= 1"),
        ({"max_steps": 0}, r"max_steps must be an integer >= 1"),
        ({"dt": -0.1}, r"dt must be a number > 0"),
        ({"pedestrian_speed_range": (1.5, 0.5)}, r"pedestrian_speed_range must be"),
        ({"num_obstacles": 0}, r"num_obstacles must be an integer >= 1"),
        ({"sensing_radius": 0}, r"sensing_radius must be a number > 0"),
        ({"observation_frame": "polar"}, r"observation_frame must be one of"),
        ({"sfm_b": 0.0}, r"sfm_b: SocialForceConfig.b must be > 0"),
        ({"min_start_goal_distance": 20.0}, r"min_start_goal_distance must be < 0.9 x the arena diagonal"),
        (
            {"arena_size": 5.0},
            r"min_start_goal_distance must be < 0.9 x the arena diagonal \(6.36 m with arena_size=5.0\)",
        ),
        ({"discount": 1.5}, r"discount must be a number in \(0, 1\]"),
        (
            {"robot_heading": "compass"},
            r"^robot_heading must be one of \('velocity', 'code'\) .*got 'compass' "
            r"\(WorldConfig field robot.heading\)$",
        ),
    ],
)
def test_bad_values_name_the_option(kwargs, message):
    with pytest.raises(ValueError, match=message):
        world_config(**kwargs)
    with pytest.raises(ValueError, match=message):
        marl_crowd.parallel_env(**kwargs)


#: One bad value per flat option.
BAD_VALUES = {
    "num_robots": 0,
    "scenario": "maze",
    "arena_size": -1.0,
    "dt": 0.0,
    "max_steps": 0,
    "discount": 0.0,
    "robot_model": "car",
    "robot_radius": 0.0,
    "v_max": -1.0,
    "omega_max": 0.0,
    "lookahead": -0.1,
    "acceleration_max": 0.0,
    "goal_tolerance": 0.0,
    "min_start_goal_distance": -1.0,
    "robot_heading": "north",
    "num_pedestrians": -1,
    "pedestrian_radius": 0.0,
    "pedestrian_speed_range": (0.0, 1.0),
    "pedestrian_policy": "zombie",
    "pedestrians_react_to_robots": "yes",
    "sfm_ki": 0.0,
    "sfm_a": -1.0,
    "sfm_b": 0.0,
    "sfm_walls": "yes",
    "sfm_wall_a": 0.0,
    "sfm_wall_b": -0.2,
    "sfm_wall_range": 0.0,
    "orca_neighbor_dist": 0.0,
    "orca_max_neighbors": 0,
    "orca_time_horizon": 0.0,
    "orca_safety_space": -0.1,
    "orca_robot_responsibility": 1.5,
    "orca_time_horizon_obst": 0.0,
    "motion_noise": "on",
    "gmm_weights": (0.5, 0.5),
    "gmm_stds": (0.1, -0.2, 0.2),
    "gmm_lateral_ratio": -0.3,
    "reward_scale": 0.0,
    "rotation_weight": -1.0,
    "backward_weight": -1.0,
    "discomfort_distance": -1.0,
    "discomfort_weight": -1.0,
    "future_intrusion_steps": -1,
    "pedestrian_objective": "zombie",
    "num_obstacles": 0,
    "sensing_radius": -5.0,
    "observation_frame": "polar",
    "pedestrian_neighbors": 0,
    "wall_half_extent": -1.0,
    "pedestrian_goal_tolerance": 0.0,
    "gmm_goal_gate": -1.0,
    "gmm_clip_to_preferred_speed": "yes",
    "reward_set": "paper_book",
    "respawn_robots": "yes",
    "step_path": "fast",
    "measure_disturbance": "yes",
    "crowd_reset": "sometimes",
    "num_robot_obstacles": 1,
    "num_segment_points": -1,
    "scan_beams": 2.5,
    "robot_intent": 1,
    "robot_gmm_weights": (0.5, 0.2, 0.2),
    "robot_gmm_stds": (0.1, 0.2),
    "robot_gmm_lateral_ratio": -1.0,
}
#: Flat options whose values are strings: a number is their wrong type.
STRING_OPTIONS = {
    "scenario",
    "robot_model",
    "pedestrian_policy",
    "observation_frame",
    "reward_set",
    "pedestrian_objective",
    "robot_heading",
}


def test_every_option_has_a_bad_value():
    assert set(BAD_VALUES) == set(FLAT_FIELDS)


def assert_names_option(error: pytest.ExceptionInfo, name: str) -> None:
    message = str(error.value)
    assert re.match(rf"{name}\b", message), message
    assert re.search(rf"\(WorldConfig fields? [\w., ]*\b{re.escape(FLAT_FIELDS[name])}\b", message), message


@pytest.mark.parametrize("name", sorted(FLAT_FIELDS))
def test_a_bad_value_names_the_option_typed(name):
    with pytest.raises(ValueError) as error:
        world_config(**{name: BAD_VALUES[name]})
    assert_names_option(error, name)


@pytest.mark.parametrize("name", sorted(FLAT_FIELDS))
def test_a_value_of_the_wrong_type_names_the_option(name):
    value = 3 if name in STRING_OPTIONS else "fast"
    with pytest.raises(ValueError) as error:  # not a TypeError from a comparison
        world_config(**{name: value})
    assert_names_option(error, name)
    assert repr(value) in str(error.value)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"num_pedestrians": "x"}, r"^num_pedestrians must be an integer >= 0, got 'x'"),
        ({"num_pedestrians": 2.0}, r"^num_pedestrians must be an integer >= 0, got 2.0"),
        ({"v_max": "fast"}, r"^v_max must be a number > 0 m/s \(finite\), got 'fast'"),
        ({"sfm_ki": "fast"}, r"^sfm_ki must be a number, got 'fast'"),
        ({"motion_noise": 1}, r"^motion_noise must be True or False, got 1"),
        ({"pedestrian_speed_range": 1.0}, r"^pedestrian_speed_range must be \(low, high\) m/s"),
        ({"pedestrian_policy": 3}, r"^pedestrian_policy: must be a name, a mixture"),
        ({"scenario": ["random"]}, r"^scenario must be one of"),
    ],
)
def test_wrong_types_are_refused_by_name(kwargs, message):
    with pytest.raises(ValueError, match=message):
        marl_crowd.make_world(1, **kwargs)


def test_the_typed_config_names_the_dotted_path():
    with pytest.raises(FieldError, match=r"^robot.v_max must be a number > 0 m/s \(finite\), got -1$") as error:
        RobotConfig(v_max=-1)
    assert error.value.paths == ("robot.v_max",)
    with pytest.raises(ValueError, match=r"^pedestrians.num=400 with pedestrians.radius=0.4 does not fit"):
        WorldConfig(pedestrians=PedestrianConfig(num=400))
    with pytest.raises(
        ValueError,
        match=r"^robot.min_start_goal_distance must be < 0.9 x the arena diagonal "
        r"\(6.36 m with arena_size=5.0\), got 8.0$",
    ):
        WorldConfig(arena_size=5.0)
    with pytest.raises(ValueError, match=r"^pedestrians.policy: unknown policy 'zombie'"):
        PedestrianConfig(policy="zombie")
    with pytest.raises(FieldError, match=r"^robot.heading must be one of \('velocity', 'code'\)") as error:
        RobotConfig(heading="code ")
    assert error.value.paths == ("robot.heading",)


def test_reset_options_name_the_option():
    env = marl_crowd.parallel_env()
    with pytest.raises(ValueError, match=r"^num_pedestrians must be an integer >= 0"):
        env.reset(seed=0, options={"num_pedestrians": -1})


def test_unknown_option_lists_the_allowed_ones_and_suggests_one():
    with pytest.raises(
        TypeError,
        match=r"unknown world option\(s\) \['num_peds'\] \(did you mean 'num_pedestrians' "
        r"for 'num_peds'\?\); allowed: .*num_pedestrians",
    ):
        marl_crowd.make_world(2, num_peds=3)
    with pytest.raises(TypeError, match=r"unknown world option\(s\) \['zzz'\]; allowed: "):
        world_config(zzz=3)


def test_defaults_are_the_papers():
    cfg = world_config()
    assert (cfg.scenario, cfg.arena_size, cfg.dt, cfg.max_steps) == ("paper", 12.0, 0.1, 400)
    assert cfg.observation.sensing_radius == 20.0 and cfg.reward.set == "paper_text"
    # left None: the scenario's rule (tests/test_paper_world.py)
    assert cfg.wall_half_extent is None and cfg.pedestrians.goal_tolerance is None
    assert cfg.motion_noise.goal_gate is None and cfg.motion_noise.clip_to_preferred_speed is None
    assert (cfg.pedestrians.num, cfg.pedestrians.radius, cfg.pedestrians.speed_range) == (20, 0.4, (0.5, 1.5))
    assert (cfg.pedestrians.sfm.ki, cfg.pedestrians.sfm.a, cfg.pedestrians.sfm.b) == (3.0, 8.0, 0.2)
    assert (cfg.robot.radius, cfg.robot.v_max, cfg.robot.goal_radius, cfg.robot.start_goal_distance) == (
        0.3,
        1.5,
        0.3,
        8.0,
    )
    unicycle = world_config(robot_model="unicycle").robot
    assert (unicycle.goal_radius, unicycle.start_goal_distance, unicycle.omega_max) == (0.6, 6.0, math.pi / 2)
    assert world_config(robot_model="unicycle", goal_tolerance=0.4).robot.goal_radius == 0.4
    assert cfg.motion_noise.weights == (0.6, 0.2, 0.2) and cfg.motion_noise.stds == (0.1, 0.2, 0.2)


def test_command_line_overrides_use_the_same_names():
    parser = argparse.ArgumentParser()
    add_world_arguments(parser)
    args = parser.parse_args(
        [
            "--num-pedestrians",
            "30",
            "--robot-model",
            "unicycle",
            "--motion-noise",
            "false",
            "--pedestrian-speed-range",
            "0.5",
            "2.0",
        ]
    )
    kwargs = world_kwargs_from_args(args)
    assert kwargs == {
        "num_pedestrians": 30,
        "robot_model": "unicycle",
        "motion_noise": False,
        "pedestrian_speed_range": [0.5, 2.0],
    }
    cfg = world_config(**kwargs)
    assert cfg.pedestrians.num == 30 and cfg.pedestrians.speed_range == (0.5, 2.0) and not cfg.motion_noise.enabled
    with pytest.raises(SystemExit):
        parser.parse_args(["--motion-noise", "maybe"])
    # a flag whose default is None (the scenario's rule) still parses as one
    args = parser.parse_args(["--gmm-clip-to-preferred-speed", "off", "--wall-half-extent", "inf"])
    assert world_kwargs_from_args(args) == {"gmm_clip_to_preferred_speed": False, "wall_half_extent": math.inf}
    args = parser.parse_args(["--robot-heading", "code"])
    assert world_config(**world_kwargs_from_args(args)).robot.heading == "code"


def test_policy_files_record_the_robot_heading_and_older_ones_read_as_velocity(tmp_path):
    """A policy trained with robot_heading="code" is evaluated with it; a file made before the option
    existed was trained on the velocity's heading, whatever the default is now (docs/fidelity.md)."""
    from marl_crowd.controllers import POLICY_WORLD_OPTIONS, policy_world_options
    from marl_crowd.evaluation import controller_world_options
    from marl_crowd.policies.actors.export import read_policy_file
    from marl_crowd.policies.files import save_torch_file
    from marl_crowd.training import TrainConfig, run_world_options

    assert "robot_heading" in POLICY_WORLD_OPTIONS
    assert run_world_options(TrainConfig(world={"robot_heading": "code"}))["robot_heading"] == "code"
    assert run_world_options(TrainConfig())["robot_heading"] == "velocity"
    shipped = os.path.join(
        os.path.dirname(__file__), "..", "docs", "reproduction", "policies", "ppo_single_integrator_s0.pt"
    )
    data = read_policy_file(shipped)  # re-made with the code's heading (issue 25)
    assert data["metadata"]["world_options"]["robot_heading"] == "code"
    assert policy_world_options(shipped)["robot_heading"] == "code"
    for recorded in (data["metadata"]["world_options"], data["metadata"]["train_config"]["world"]):
        del recorded["robot_heading"]  # what a file made before the option holds
    older = str(tmp_path / "older.pt")
    save_torch_file(data, older)
    assert policy_world_options(older)["robot_heading"] == "velocity"
    assert controller_world_options(older, {})["robot_heading"] == "velocity"
    data["metadata"]["world_options"]["robot_heading"] = "code"
    trained = str(tmp_path / "code_heading.pt")
    save_torch_file(data, trained)
    assert policy_world_options(trained)["robot_heading"] == "code"
    assert controller_world_options(trained, {})["robot_heading"] == "code"
    flagged = controller_world_options(trained, {"robot_heading": "velocity"})  # a flag the user gives wins
    assert flagged["robot_heading"] == "velocity"


# ---------------------------------------------------------------------------- impossible worlds

#: Flat options that take inf on purpose: no walls, an unlimited sensing radius, every agent an ORCA neighbour.
INF_MEANS_SOMETHING = {"wall_half_extent", "sensing_radius", "orca_neighbor_dist"}


def _numeric_options() -> list[str]:
    defaults = WorldConfig()
    numeric = []
    for name in FLAT_FIELDS:
        value = flat_value(defaults, name)
        annotation = _annotation(FLAT_FIELDS[name])
        if isinstance(value, list) or "float" in annotation:
            numeric.append(name)
    return numeric


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
@pytest.mark.parametrize("name", sorted(set(_numeric_options()) - INF_MEANS_SOMETHING))
def test_non_finite_numbers_are_refused_by_name(name, bad):
    default = flat_value(WorldConfig(), name)
    value = [bad] * len(default) if isinstance(default, list) else bad
    with pytest.raises(ValueError) as error:
        world_config(**{name: value})
    assert_names_option(error, name)


@pytest.mark.parametrize("name", sorted(INF_MEANS_SOMETHING))
def test_inf_is_accepted_where_it_means_something(name):
    assert flat_value(world_config(**{name: math.inf}), name) == math.inf
    with pytest.raises(ValueError) as error:
        world_config(**{name: math.nan})
    assert_names_option(error, name)


def test_v_max_inf_is_refused_before_it_teleports_the_robot():
    with pytest.raises(FieldError, match=r"^v_max must be a number > 0 m/s \(finite\), got inf") as error:
        marl_crowd.make_world(1, v_max=math.inf)
    assert error.value.paths == ("robot.v_max",)


def test_dt_is_bounded_by_the_diameter_an_agent_may_move_in_a_step():
    # 2 r / v: robot 2 x 0.3 / 1.5 = 0.4 s, pedestrians 2 x 0.4 / 1.5 = 0.533 s
    world_config(dt=0.4)
    for dt in (0.41, 1e6):
        with pytest.raises(FieldError, match=r"^dt must be <= 2 robot_radius / v_max = 2 x 0.3 / 1.5 = 0.4 s") as error:
            world_config(dt=dt)
        assert error.value.paths == ("dt", "robot.radius", "robot.v_max") and f"got {dt!r}" in str(error.value)
    # a slower robot leaves the pedestrians as the bound, which goes with them
    with pytest.raises(
        FieldError,
        match=r"^dt must be <= 2 pedestrian_radius / the top of pedestrian_speed_range "
        r"= 2 x 0.4 / 1.5 = 0.533 s",
    ) as error:
        world_config(dt=0.55, v_max=1.0)
    assert error.value.paths == ("dt", "pedestrians.radius", "pedestrians.speed_range")
    world_config(dt=0.55, v_max=1.0, num_pedestrians=0)
    with pytest.raises(FieldError, match=r"^dt must be <= 2 robot_radius / v_max = 2 x 0.3 / 1.5 = 0.4 s"):
        world_config(dt=1e6, num_pedestrians=0)
    with pytest.raises(FieldError, match=r"^dt must be <= 2 robot_radius / v_max = 2 x 0.3 / 1000.0 = 0.0006 s"):
        world_config(v_max=1000.0)  # an absurd speed is bounded with the step


def test_the_step_bound_stops_agents_passing_through_each_other():
    # at the bound a robot and a pedestrian closing head-on at full speed cannot skip their contact
    world = marl_crowd.make_world(1, dt=0.4, num_pedestrians=1, pedestrian_policy="external", motion_noise=False)
    for gap in torch.linspace(0.0, 1.5, 61).tolist():  # every phase of the approach
        positions = torch.tensor([[[0.0, 0.0], [0.7 + gap, 0.0]]])
        world.set_state(
            positions=positions,
            goals=torch.tensor([[[9.0, 0.0], [-9.0, 0.0]]]),
            preferred_speeds=torch.tensor([[1.5, 1.5]]),
        )
        hit = False
        for _ in range(6):
            result = world.step(torch.tensor([[[1.5, 0.0]]]), torch.tensor([[[-1.5, 0.0]]]))
            hit |= bool(result.episodes.collision.any())
            if not bool(world.present[0, 0]):
                break
        assert hit, gap


# every scenario but map, which needs its file (tests/test_static_geometry.py places its agents), and eth_ucy,
# which needs its replay (tests/test_eth_ucy.py checks its extent)
@pytest.mark.parametrize("scenario", sorted(set(SCENARIOS) - {"map", "eth_ucy"}))
@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
def test_walls_must_hold_what_the_scenario_places(scenario, robot_model):
    config = world_config(scenario=scenario, robot_model=robot_model)
    extent = SCENARIOS[scenario](config.scenario_config, torch.device("cpu")).placement_extent
    # the extent bounds the starts and goals of many resets, and is reached by them
    world = marl_crowd.make_world(
        64, scenario=scenario, robot_model=robot_model, num_robots=2, num_pedestrians=12, seed=1
    )
    reach = max(float(world.positions.abs().max()), float(world.goals.abs().max()))
    assert reach <= extent + 1e-5 and reach > extent - 0.5, (reach, extent)
    world_config(scenario=scenario, robot_model=robot_model, wall_half_extent=extent)
    with pytest.raises(
        FieldError,
        match=rf"^wall_half_extent must be >= {extent:.3f} m: scenario {scenario!r} "
        rf"places starts and goals up to {extent:.3f} m from the centre per axis "
        r"with arena_size=12.0 .*, got 1.0",
    ) as error:
        world_config(scenario=scenario, robot_model=robot_model, wall_half_extent=1.0)
    assert error.value.paths == ("wall_half_extent", "scenario", "arena_size")
