"""The option lists derived from field metadata (marl_crowd.config.option, FilterConfig's ``option``)
are the lists that were written out by hand before: the same names, the same sets. Literal values,
copied from the hand-kept lists, as a regression reference."""

import dataclasses

from marl_crowd.config import FLAT_FIELDS, SWAPPABLE, WorldConfig, option, world_options
from marl_crowd.controllers import LAYOUT_OPTIONS, POLICY_WORLD_OPTIONS
from marl_crowd.policies.robots import adaptive_cvar, filtered

HAND_FLAT_FIELDS = {
    "num_robots": "num_robots",
    "scenario": "scenario",
    "arena_size": "arena_size",
    "dt": "dt",
    "max_steps": "max_steps",
    "discount": "discount",
    "wall_half_extent": "wall_half_extent",
    "respawn_robots": "respawn_robots",
    "crowd_reset": "crowd_reset",
    "step_path": "step_path",
    "measure_disturbance": "measure_disturbance",
    "robot_model": "robot.model",
    "robot_radius": "robot.radius",
    "v_max": "robot.v_max",
    "omega_max": "robot.omega_max",
    "lookahead": "robot.lookahead",
    "acceleration_max": "robot.acceleration_max",
    "goal_tolerance": "robot.goal_tolerance",
    "min_start_goal_distance": "robot.min_start_goal_distance",
    "robot_heading": "robot.heading",
    "num_pedestrians": "pedestrians.num",
    "pedestrian_radius": "pedestrians.radius",
    "pedestrian_speed_range": "pedestrians.speed_range",
    "pedestrian_policy": "pedestrians.policy",
    "pedestrians_react_to_robots": "pedestrians.react_to_robots",
    "pedestrian_goal_tolerance": "pedestrians.goal_tolerance",
    "sfm_ki": "pedestrians.sfm.ki",
    "sfm_a": "pedestrians.sfm.a",
    "sfm_b": "pedestrians.sfm.b",
    "sfm_walls": "pedestrians.sfm.walls",
    "sfm_wall_a": "pedestrians.sfm.wall_a",
    "sfm_wall_b": "pedestrians.sfm.wall_b",
    "sfm_wall_range": "pedestrians.sfm.wall_range",
    "orca_neighbor_dist": "pedestrians.orca.neighbor_dist",
    "orca_max_neighbors": "pedestrians.orca.max_neighbors",
    "orca_time_horizon": "pedestrians.orca.time_horizon",
    "orca_safety_space": "pedestrians.orca.safety_space",
    "orca_robot_responsibility": "pedestrians.orca.robot_responsibility",
    "orca_time_horizon_obst": "pedestrians.orca.time_horizon_obst",
    "motion_noise": "motion_noise.enabled",
    "gmm_weights": "motion_noise.weights",
    "gmm_stds": "motion_noise.stds",
    "gmm_lateral_ratio": "motion_noise.lateral_ratio",
    "gmm_goal_gate": "motion_noise.goal_gate",
    "gmm_clip_to_preferred_speed": "motion_noise.clip_to_preferred_speed",
    "reward_set": "reward.set",
    "reward_scale": "reward.scale",
    "rotation_weight": "reward.rotation_weight",
    "backward_weight": "reward.backward_weight",
    "discomfort_distance": "reward.discomfort_distance",
    "discomfort_weight": "reward.discomfort_weight",
    "future_intrusion_steps": "reward.future_intrusion_steps",
    "pedestrian_objective": "reward.pedestrian_objective",
    "num_obstacles": "observation.num_obstacles",
    "sensing_radius": "observation.sensing_radius",
    "observation_frame": "observation.frame",
    "pedestrian_neighbors": "observation.pedestrian_neighbors",
    "num_robot_obstacles": "observation.num_robot_obstacles",
    "num_segment_points": "observation.num_segment_points",
    "scan_beams": "observation.scan_beams",
    "robot_intent": "observation.robot_intent",
    "robot_gmm_weights": "robot_gmm.weights",
    "robot_gmm_stds": "robot_gmm.stds",
    "robot_gmm_lateral_ratio": "robot_gmm.lateral_ratio",
}
HAND_SWAPPABLE = {
    "num_pedestrians",
    "pedestrian_radius",
    "pedestrian_speed_range",
    "pedestrian_policy",
    "pedestrians_react_to_robots",
    "pedestrian_goal_tolerance",
    "motion_noise",
    "gmm_weights",
    "gmm_stds",
    "gmm_lateral_ratio",
    "gmm_goal_gate",
    "gmm_clip_to_preferred_speed",
    "scenario",
    "wall_half_extent",
}
HAND_POLICY_WORLD_OPTIONS = (
    "robot_model",
    "robot_radius",
    "v_max",
    "omega_max",
    "lookahead",
    "robot_heading",
    "num_obstacles",
    "sensing_radius",
    "observation_frame",
    "num_robot_obstacles",
    "num_segment_points",
    "scan_beams",
    "robot_intent",
)
HAND_LAYOUT_OPTIONS = {
    "robot_model": "robot_model",
    "num_obstacles": "num_obstacles",
    "frame": "observation_frame",
    "num_robot_obstacles": "num_robot_obstacles",
    "num_segment_points": "num_segment_points",
    "scan_beams": "scan_beams",
    "robot_intent": "robot_intent",
}
HAND_ROBOT_FIELDS = {"robot_model", "robot_radius", "v_max", "omega_max", "lookahead", "risk", "beta_max"}
# in FilterConfig's field order: errors list them so
HAND_FILTER_OPTIONS = (
    "alpha",
    "delta_r_max",
    "input_set",
    "polygon_sides",
    "solver",
    "deterministic_rows",
    "mode_rows",
    "static_margin",
    "deadlock_turn",
)
HAND_ADAPTIVE_FILTER_OPTIONS = ("alpha", "input_set", "polygon_sides", "solver", "static_margin")


def test_the_derived_lists_are_the_hand_kept_ones():
    assert FLAT_FIELDS == HAND_FLAT_FIELDS
    assert SWAPPABLE == HAND_SWAPPABLE
    assert POLICY_WORLD_OPTIONS == HAND_POLICY_WORLD_OPTIONS
    assert LAYOUT_OPTIONS == HAND_LAYOUT_OPTIONS and list(LAYOUT_OPTIONS) == list(HAND_LAYOUT_OPTIONS)
    assert set(filtered.ROBOT_FIELDS) == HAND_ROBOT_FIELDS and len(filtered.ROBOT_FIELDS) == len(HAND_ROBOT_FIELDS)
    assert filtered.FILTER_OPTIONS == HAND_FILTER_OPTIONS
    assert adaptive_cvar.FILTER_OPTIONS == HAND_ADAPTIVE_FILTER_OPTIONS


def test_every_leaf_of_the_world_tree_is_an_option_or_a_model_parameter_on_purpose():
    # a field added without metadata is no world option: only the reward constants and the model
    # blocks' backends are left out today, so a new field that forgets its metadata is caught here
    def leaves(cls, path=""):
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(f.default_factory):
                yield from leaves(f.default_factory, f"{path}{f.name}.")
            else:
                yield path + f.name

    unmarked = set(leaves(WorldConfig)) - {path for _, path, _ in world_options()}
    assert unmarked == {
        "reward.goal",
        "reward.collision",
        "reward.progress_weight",
        "reward.pedestrian_goal",
        "reward.pedestrian_collision",
        "reward.pedestrian_personal_space",
        "reward.pedestrian_intrusion",
        "reward.adversary_approach",
        "reward.adversary_contact",
        "pedestrians.sfm.backend",
        "pedestrians.orca.backend",
    }


def test_option_metadata():
    assert option() == {"flat": True}
    assert option("num_pedestrians", swappable=True) == {"flat": "num_pedestrians", "swappable": True}
    assert option("robot_model", policy_world=True, layout="robot_model") == {
        "flat": "robot_model",
        "policy_world": True,
        "layout": "robot_model",
    }


def test_no_flat_name_is_given_twice():
    names = [name for name, _, _ in world_options()]
    assert len(names) == len(set(names)) == len(FLAT_FIELDS)
