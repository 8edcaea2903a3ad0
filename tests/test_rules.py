"""Each rule of the step (marl_crowd.rules) against its numba twin, bit for bit, on random and edge states.

A world gets a random state (crowded, so that agents collide, reach goals, time out and arrive; some
robots already removed), the rules before the one under test run in torch, and then the rule runs both
ways on copies: its torch version on the world and its twin on a copy of it, with the same step values
handed in as numpy arrays. Every step value the rule writes, the world's state and the generator must
come out equal (``torch.equal``: -0 and +0 are equal values, as the twins' docstrings allow).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.fast_step import FusedStep
from marl_crowd.metrics import EpisodeRecords
from marl_crowd.rules import RULES, Rule, Step

STATE = (
    "positions",
    "velocities",
    "headings",
    "goals",
    "preferred_speeds",
    "present",
    "steps",
    "robot_steps",
    "ended_in_round",
    "controls",
    "returns",
    "discounts",
    "min_clearance",
    "social",
)

CONFIGS = {
    "sfm single integrator": {"num_robots": 3},
    "orca unicycle walls": {
        "pedestrian_policy": "orca",
        "robot_model": "unicycle",
        "scenario": "random",
        "wall_half_extent": 5.7,
    },
    "code heading, gate, clip, robot frame": {
        "robot_heading": "code",
        "gmm_goal_gate": 2.0,
        "gmm_clip_to_preferred_speed": True,
        "observation_frame": "robot",
        "num_robots": 2,
        "scenario": "random",
    },
    "paper_code unicycle robot frame, robot slots": {
        "reward_set": "paper_code",
        "robot_model": "unicycle",
        "observation_frame": "robot",
        "future_intrusion_steps": 3,
        "num_robots": 3,
        "num_obstacles": 4,
        "num_robot_obstacles": 2,
        "pedestrians_react_to_robots": True,
    },
    "discomfort, respawn rounds": {
        "discomfort_distance": 0.3,
        "discomfort_weight": 2.0,
        "num_robots": 2,
        "respawn_robots": True,
        "scenario": "random",
    },
    "respawn for ever, orca, no noise": {
        "pedestrian_policy": "orca",
        "motion_noise": False,
        "respawn_robots": True,
        "crowd_reset": "never",
        "num_robots": 2,
    },
    "30 agents (cdist by matrix product)": {"num_pedestrians": 29, "num_obstacles": 3, "arena_size": 14.0},
    "disturbance measured, reacting pedestrians": {
        "measure_disturbance": True,
        "pedestrians_react_to_robots": True,
        "num_robots": 2,
    },
    "geometry observation in open space": {"num_segment_points": 3, "scan_beams": 8, "observation_frame": "robot"},
}


def random_world(options: dict, seed: int, num_worlds: int = 4) -> marl_crowd.CrowdWorld:
    """A batched world in a crowded random state: agents within 2.5 m of the origin (discs overlap),
    some robots at their goals, some removed, some at their last step, some pedestrians at their goals."""
    world = marl_crowd.make_world(num_worlds, seed=seed, step_path="batched", max_steps=30, **options)
    gen = torch.Generator().manual_seed(seed)
    B, N, R = world.num_worlds, world.num_agents, world.num_robots
    uniform = lambda *shape, low=-1.0, high=1.0: torch.rand(*shape, generator=gen) * (high - low) + low  # noqa: E731
    positions = uniform(B, N, 2, low=-2.5, high=2.5)
    goals = uniform(B, N, 2, low=-4.0, high=4.0)
    wall = world.wall_half_extent
    if wall is not None:  # every fourth agent just past a wall, the others inside
        positions[:, ::4, 0] = torch.where(positions[:, ::4, 0] < 0, -wall - 0.05, wall + 0.05)
    near = torch.rand(B, N, generator=gen) < 0.3
    goals = torch.where(near.unsqueeze(-1), positions + uniform(B, N, 2, low=-0.2, high=0.2), goals)
    world.set_state(
        positions=positions,
        velocities=uniform(B, N, 2, low=-1.5, high=1.5),
        goals=goals,
        headings=uniform(B, N, low=-math.pi, high=math.pi),
        preferred_speeds=uniform(B, N, low=0.5, high=1.5),
    )
    world.present[:, :R] = torch.rand(B, R, generator=gen) < 0.8
    world.robot_steps.copy_(torch.randint(25, 31, (B, R), generator=gen))
    world.ended_in_round.copy_(torch.rand(B, R, generator=gen) < 0.5)
    world.returns.copy_(uniform(B, R))
    world.discounts.copy_(uniform(B, R, low=0.5, high=1.0))
    world.controls.copy_(uniform(B, R, 2))
    return world


def random_actions(world: marl_crowd.CrowdWorld, seed: int) -> torch.Tensor:
    """Controls over twice the robot's limits (they saturate), one of them huge (shrink_huge)."""
    gen = torch.Generator().manual_seed(seed + 1)
    actions = (torch.rand(world.num_worlds, world.num_robots, 2, generator=gen) * 2 - 1) * 2 * world.config.robot.v_max
    actions[0, 0] = torch.tensor([3e38, -1e30])
    return actions


def as_array(value):
    return value.numpy().copy() if isinstance(value, torch.Tensor) else copy.deepcopy(value)


def fused_step_of(world: marl_crowd.CrowdWorld, step: Step, driver: FusedStep) -> Step:
    """The fused path's Step with the values of the torch ``step``: numpy copies, and the new state's
    blocks (B, N, ...) the fused motion rules write, filled from the torch rules' halves where known."""
    fused = Step(step.robot_actions.numpy().copy())
    for name, value in vars(step).items():
        if name != "robot_actions":
            setattr(fused, name, as_array(value))
    fused.arrays, fused.state = driver, driver.refresh()
    B, N, R = world.num_worlds, world.num_agents, world.num_robots
    fused.positions = np.zeros((B, N, 2), np.float32)
    fused.velocities = np.zeros((B, N, 2), np.float32)
    fused.headings = np.zeros((B, N), np.float32)
    for block, robots, pedestrians in (
        ("positions", "robot_positions", "ped_positions"),
        ("velocities", "robot_velocities", "ped_velocities"),
        ("headings", "robot_headings", "ped_headings"),
    ):
        for name, rows in ((robots, slice(0, R)), (pedestrians, slice(R, N))):
            if hasattr(step, name):
                getattr(fused, block)[:, rows] = getattr(fused, name)
    if not hasattr(step, "controls"):
        fused.controls, fused.previous_distance = np.zeros((B, R, 2), np.float32), np.zeros((B, R), np.float32)
    if hasattr(step, "ended"):
        fused.ended_count = int(step.ended.sum())
    return fused


def assert_equal(name, torch_value, fused_value):
    if isinstance(torch_value, EpisodeRecords):
        for field in vars(torch_value):
            assert_equal(f"{name}.{field}", getattr(torch_value, field), getattr(fused_value, field))
        return
    if torch_value is None:
        assert fused_value is None, name
        return
    fused_value = torch.as_tensor(fused_value)
    assert torch_value.dtype == fused_value.dtype, (name, torch_value.dtype, fused_value.dtype)
    if torch_value.is_floating_point():  # NaN (an undefined social metric of a record) equals NaN here
        assert torch.equal(torch_value.isnan(), fused_value.isnan()), (name, torch_value, fused_value)
        torch_value, fused_value = torch_value.nan_to_num(0.0), fused_value.nan_to_num(0.0)
    assert torch.equal(torch_value, fused_value), (name, torch_value, fused_value)


def check_rule(rule: Rule, world: marl_crowd.CrowdWorld, actions: torch.Tensor, earlier: bool = True) -> Step:
    """Runs the rules before ``rule`` in torch (unless not ``earlier``: a rule that reads only the world's
    state), then ``rule`` both ways; asserts equal results. Returns the torch step after ``rule``."""
    step = Step(actions)
    for before in RULES[: RULES.index(rule)] if earlier else ():
        before.torch(world, step)
    twin_world = copy.deepcopy(world)
    driver = FusedStep(twin_world)
    fused = fused_step_of(twin_world, step, driver)
    run = rule.fused(twin_world)
    rule.torch(world, step)
    if run is not None:
        run(twin_world, fused)
    R = world.num_robots
    halves = {
        "robot_positions": ("positions", slice(0, R)),
        "robot_velocities": ("velocities", slice(0, R)),
        "robot_headings": ("headings", slice(0, R)),
        "ped_positions": ("positions", slice(R, None)),
        "ped_headings": ("headings", slice(R, None)),
    }
    for name, value in vars(step).items():
        if name in halves:
            block, rows = halves[name]
            assert_equal(name, value, getattr(fused, block)[:, rows])
        elif name not in ("robot_actions", "pedestrian_actions"):
            assert_equal(name, value, getattr(fused, name))
    for name in STATE:
        assert_equal(name, getattr(world, name), getattr(twin_world, name))
    assert torch.equal(world.generator.get_state(), twin_world.generator.get_state())
    return step


@pytest.mark.parametrize("config", CONFIGS)
@pytest.mark.parametrize("rule", RULES, ids=lambda rule: rule.name)
def test_rule_matches_its_twin(rule, config):
    for seed in range(3):
        world = random_world(CONFIGS[config], seed)
        check_rule(rule, world, random_actions(world, seed))


def test_random_states_reach_the_rare_branches():
    """The states above exercise what the twins must get right: collisions, goals, timeouts, removed
    robots, arrivals and (with walls) clamped positions."""
    seen = dict.fromkeys(("hit_robot", "hit_pedestrian", "reached", "timeout", "removed", "arrived"), False)
    for config in CONFIGS:
        for seed in range(3):
            world = random_world(CONFIGS[config], seed)
            step = Step(random_actions(world, seed))
            for rule in RULES[: RULES.index(RULES[-1])]:
                rule.torch(world, step)
            for name in ("hit_robot", "hit_pedestrian", "reached", "timeout", "arrived"):
                seen[name] |= bool(getattr(step, name).any())
            seen["removed"] |= bool((~step.active).any())
    assert all(seen.values()), seen


def edge_world(options: dict) -> marl_crowd.CrowdWorld:
    """One world, robot 0 at the origin with four pedestrians at exactly 1 m (ties in the nearest
    obstacles), two more out of sensing range (empty slots), one pedestrian at its goal (arrival), a
    robot driving into the wall, and unicycle headings about to wrap past pi."""
    world = marl_crowd.make_world(1, step_path="batched", num_robots=2, num_pedestrians=6, **options)
    positions = torch.tensor(
        [[0.0, 0.0], [5.6, 0.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [30.0, 30.0], [-30.0, 30.0]]
    )[None]
    goals = torch.tensor(
        [[3.0, 3.0], [9.0, 0.0], [1.0, 0.0], [5.0, 1.0], [-5.0, 0.0], [0.0, -5.0], [30.0, 31.0], [-31.0, 30.0]]
    )[None]
    headings = torch.tensor([[math.pi - 1e-3, -math.pi + 1e-3, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5]])
    world.set_state(positions=positions, goals=goals, headings=headings)
    return world


#: robot 0 turns past +pi, robot 1 past -pi (unicycle); robot 1 drives into the wall (x = 5.7)
EDGE_ACTIONS = torch.tensor([[[1.0, 2.0], [2.0, -2.0]]])

EDGE_CONFIGS = {
    "world frame, walls": {"scenario": "random", "wall_half_extent": 5.7, "motion_noise": False, "num_obstacles": 3},
    "unicycle robot frame": {"robot_model": "unicycle", "observation_frame": "robot", "num_obstacles": 3},
    "robot slots": {"num_obstacles": 3, "num_robot_obstacles": 1, "pedestrian_policy": "orca"},
}


@pytest.mark.parametrize("config", EDGE_CONFIGS)
@pytest.mark.parametrize("rule", RULES, ids=lambda rule: rule.name)
def test_rule_matches_its_twin_on_edge_cases(rule, config):
    world = edge_world(EDGE_CONFIGS[config])
    check_rule(rule, world, EDGE_ACTIONS)


@pytest.mark.parametrize("config", ["world frame, walls", "robot slots"])
def test_observation_ties_keep_the_lower_index_and_the_same_distances(config):
    """The unmoved edge state: four pedestrians tied at 1 m from robot 0 for 3 slots, two out of range.
    On exact ties torch's ``topk`` picks in no set order, the twin the lower indices: the slots hold the
    same distances, radii and masks, and the twin's agents are the first tied ones."""
    from marl_crowd.rules.observations import OBSERVATIONS

    world = edge_world(EDGE_CONFIGS[config])
    twin = copy.deepcopy(world)
    step = Step(EDGE_ACTIONS.numpy())
    step.arrays = FusedStep(twin)
    step.state = step.arrays.refresh()
    OBSERVATIONS.fused(twin)(twin, step)
    ours, theirs = world.observations()[0, 0], torch.from_numpy(step.observations[0, 0])
    assert torch.equal(ours[:8], theirs[:8])
    ours, theirs = ours[8:].reshape(-1, 6), theirs[8:].reshape(-1, 6)
    assert torch.equal(ours[:, 4:], theirs[:, 4:]) and int(theirs[:, 5].sum()) == 3  # radii, masks: all filled
    assert torch.equal(ours[:, :2].norm(dim=-1), theirs[:, :2].norm(dim=-1))  # robot 0 is at the origin
    tied = world.positions[0, 2:6]
    first = 2 if world.config.observation.num_robot_obstacles else 3  # the last slot kept for robot 1
    assert torch.equal(theirs[:first, :2], tied[:first])


def test_edge_cases_are_what_they_claim():
    for config, options in EDGE_CONFIGS.items():
        world = edge_world(options)
        step = Step(EDGE_ACTIONS)
        for rule in RULES:
            rule.torch(world, step)
        assert bool(step.arrived[0, 0]), config
        if world.robot_model.steers:
            assert world.headings[0, 0] < 0 < world.headings[0, 1]  # both wrapped
        if config == "world frame, walls":
            assert world.positions[0, 1, 0] == torch.tensor(5.7)  # clamped


def test_a_step_value_read_before_its_rule_names_the_rules():
    with pytest.raises(AttributeError, match="Step.clearance is read before the rule that sets it"):
        _ = Step(torch.zeros(1, 1, 2)).clearance


def test_rule_names_are_unique_and_the_step_ends_with_the_observations():
    names = [rule.name for rule in RULES]
    assert len(set(names)) == len(names) and all(names)
    assert names[-1] == "observations" and names.index("advance") < names.index("collisions")


@pytest.mark.parametrize(
    "options",
    [
        {},  # the paper's world: noise gated at the goal, not clipped
        {"num_robots": 2, "scenario": "random", "pedestrian_policy": "orca", "gmm_clip_to_preferred_speed": True},
    ],
)
def test_the_batched_motion_noise_on_cpu_is_its_torch_version_bit_for_bit(options, monkeypatch):
    """The batched step runs the twin's motion-noise kernel on float32 CPU worlds; its torch version
    (devices, gradients) gives the same velocities and leaves the generator in the same state, over
    whole episodes with resets."""
    from marl_crowd.rules.motion_noise import MOTION_NOISE

    runs = []
    for kernel in (True, False):
        monkeypatch.setattr(MOTION_NOISE, "kernel_on_cpu", kernel)
        world = marl_crowd.make_world(6, seed=3, step_path="batched", max_steps=50, **options)
        noise = torch.Generator().manual_seed(2)
        world.reset()
        trace = []
        for _ in range(70):
            result = world.step((torch.rand(6, world.num_robots, 2, generator=noise) * 2 - 1) * 1.5)
            trace.append(world.velocities.clone())
            if bool(result.world_done.any()):
                world.reset(result.world_done)
        runs.append((trace, torch.rand(3, generator=world.generator)))
    (a, after_a), (b, after_b) = runs
    for step, (x, y) in enumerate(zip(a, b, strict=True)):
        assert torch.equal(x, y), step
    assert torch.equal(after_a, after_b)  # the same draws, in the same order
    assert not torch.equal(a[0], a[1])  # the world moved
