"""The default world, the one of the paper's code (:class:`marl_crowd.scenarios.PaperScenario`), against
its rules: reset sampling, new goals on arrival, gated and clipped motion noise, walls, both robot
models, the ``paper_code`` reward; and the former uniform world, kept as ``preset="uniform"``."""

import math

import pytest
import torch

import marl_crowd
from marl_crowd.config import world_config
from marl_crowd.rewards import paper_code_reward

RING = 6 * math.sqrt(2)  # the crowd's circle, arena_size / 2 * sqrt(2)
WALL = RING + 2.0
ROBOT_RADIUS, PEDESTRIAN_RADIUS = 0.3, 0.4
DISCOMFORT = 0.25


def ring_box_distance(points: torch.Tensor) -> torch.Tensor:
    """(...,) the per-axis (L-infinity) distance of points (..., 2) to the nearest point of the ring,
    on a grid of 7200 angles (0.008 m apart)."""
    angle = torch.linspace(0, 2 * math.pi, 7200)
    ring = torch.stack([angle.cos(), angle.sin()], dim=-1) * RING
    return (points[..., None, :] - ring).abs().amax(dim=-1).amin(dim=-1)


def distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(n, A, K) metres between the points a (n, A, 2) and b (n, K, 2)."""
    return (a[:, :, None] - b[:, None]).norm(dim=-1)


# ---------------------------------------------------------------------------- the uniform world

# Produced by the code before the paper world became the default (then ``make_world(8, seed=3, **options)``):
# after 30 steps of a constant action, world 2's agents 0, 1, 7, 20, every world's return, world 2's observation.
UNIFORM_PINS = {
    "single_integrator": (
        {},
        [0.5, 0.3],
        {
            "positions": [[-2.768955, -3.821019], [1.629624, 1.435301], [0.381877, 3.699878], [1.474633, -4.243397]],
            "goals": [[4.934808, -0.688986], [-3.08929, 3.759787], [-4.203072, 0.398002], [-2.23054, -0.606127]],
            "robot_heading": 0.54042,
            "returns": [3.448174, -17.722948, 3.464216, -17.929966, -18.258101, -19.426952, 0.219902, -3.387133],
            "observation": [
                -2.768955,
                -3.821019,
                4.934808,
                -0.688986,
                0.5,
                0.3,
                0.54042,
                0.3,
                -2.405136,
                -1.943687,
                0.948383,
                0.050916,
                0.4,
                1.0,
            ],
        },
    ),
    "unicycle": (
        {"robot_model": "unicycle"},
        [1.0, 0.8],
        {
            "positions": [[-4.27386, -2.390308], [1.696279, 1.794601], [0.290566, 3.640148], [1.282376, -4.212316]],
            "goals": [[4.934808, -0.688986], [-3.08929, 3.759787], [-4.203072, 0.398002], [-2.23054, -0.606127]],
            "robot_heading": 2.8129,
            "returns": [1.326319, -18.258251, 1.175404, -18.713215, 0.866965, -19.42885, 1.192717, -18.51729],
            "observation": [
                -4.27386,
                -2.390308,
                4.934808,
                -0.688986,
                -0.917641,
                0.39741,
                2.8129,
                0.3,
                -2.329271,
                -2.053741,
                0.912718,
                -0.123014,
                0.4,
                1.0,
            ],
        },
    ),
    "circle_crossing": (
        {"scenario": "circle_crossing"},
        [0.5, 0.3],
        {
            "positions": [[-2.815243, -3.420027], [-0.980518, -0.25064], [-2.670021, -0.777631], [-2.211464, 2.98954]],
            "goals": [[2.970153, 3.505952], [4.844276, 0.326762], [4.123685, 1.579651], [2.665389, -3.927548]],
            "robot_heading": 0.54042,
            "returns": [-17.651119, -17.301975, -19.226467, -2.203016, 3.36177, -19.767828, -19.697052, -19.191122],
            "observation": [
                -2.815243,
                -3.420027,
                2.970153,
                3.505952,
                0.0,
                0.0,
                0.54042,
                0.3,
                -1.404776,
                -2.328141,
                0.356502,
                0.438534,
                0.4,
                1.0,
            ],
        },
    ),
}


@pytest.mark.parametrize("case", sorted(UNIFORM_PINS))
def test_uniform_preset_is_the_former_default_world(case):
    options, action, pinned = UNIFORM_PINS[case]
    world = marl_crowd.make_world(8, seed=3, preset="uniform", **options)
    returns = torch.zeros(8)
    for _ in range(30):
        returns += world.step(torch.tensor(action).expand(8, 1, 2)).rewards[:, 0]
    close = lambda actual, expected: torch.testing.assert_close(actual, torch.tensor(expected), atol=1e-5, rtol=0)  # noqa: E731
    close(world.positions[2, [0, 1, 7, 20]], pinned["positions"])
    close(world.goals[2, [0, 1, 7, 20]], pinned["goals"])
    close(world.headings[2, 0], pinned["robot_heading"])
    close(returns, pinned["returns"])
    close(world.observations()[2, 0], pinned["observation"])


def test_uniform_preset_rules():
    cfg = world_config(preset="uniform")
    assert (cfg.scenario, cfg.robot.omega_max, cfg.observation.sensing_radius) == ("random", 1.5, 5.0)
    world = marl_crowd.make_world(2, preset="uniform")
    assert world.wall_half_extent is None and world.noise_goal_gate is None
    assert not world.clip_noise_to_preferred_speed
    assert torch.all(world.pedestrian_goal_tolerance == 0.3)
    paper = marl_crowd.make_world(2)
    assert paper.wall_half_extent == pytest.approx(WALL) and paper.noise_goal_gate == 2.0
    assert paper.clip_noise_to_preferred_speed
    torch.testing.assert_close(paper.pedestrian_goal_tolerance, torch.full((2, 20), PEDESTRIAN_RADIUS + 0.1))
    # the rules follow the scenario when reconfigure swaps it
    paper.reconfigure(scenario="circle_crossing")
    assert paper.wall_half_extent is None and torch.all(paper.pedestrian_goal_tolerance == 0.3)


# ---------------------------------------------------------------------------- reset sampling


@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
def test_pedestrians_start_on_the_ring_and_head_for_the_antipode(robot_model):
    world = marl_crowd.make_world(256, seed=0, robot_model=robot_model)
    starts, goals = world.positions[:, 1:], world.goals[:, 1:]
    box = ring_box_distance(starts)
    assert box.max() <= 1.0 + 0.01  # within the U(-1, 1) box around a point of the ring
    radial = starts.norm(dim=-1) - RING
    assert radial.min() < -1.0 and radial.max() > 1.0  # the noise spreads over the box, corners included
    assert torch.equal(goals, -starts)
    angle = torch.atan2(starts[..., 1], starts[..., 0])
    assert angle.cos().mean().abs() < 0.1 and angle.sin().mean().abs() < 0.1  # all around the ring


@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
@pytest.mark.parametrize("num_robots", [1, 2])
def test_pedestrian_starts_keep_their_distances(robot_model, num_robots):
    world = marl_crowd.make_world(128, seed=1, robot_model=robot_model, num_robots=num_robots)
    goals, robot_points, keep_out = assert_crowd_keeps_its_distances(world, robot_model, num_robots)
    if robot_model == "unicycle":
        # only the start is tested: goals (antipodes) do come within the keep-out of the robot
        assert distances(goals, robot_points).min() < keep_out


def assert_crowd_keeps_its_distances(world, robot_model: str, R: int = 1):
    """Every pedestrian start clear of the robots' starts and goals and of the other pedestrians'
    starts and goals; returns the goals, the robots' points and the keep-out around them."""
    starts, goals = world.positions[:, R:], world.goals[:, R:]
    robot_points = torch.cat([world.positions[:, :R], world.goals[:, :R]], dim=1)
    to_robots = distances(starts, robot_points)
    # every robot's start and goal: r_h + R + 0.25 (single integrator), 6 sqrt(2) / 2 (unicycle)
    keep_out = RING / 2 if robot_model == "unicycle" else PEDESTRIAN_RADIUS + ROBOT_RADIUS + DISCOMFORT
    assert to_robots.min() >= keep_out - 1e-5
    # the other pedestrians' starts and goals (|s_i - g_j| = |s_j - g_i|: every pair is tested one way)
    others = torch.cat([distances(starts, starts), distances(starts, goals)], dim=-1)
    others = others + torch.eye(world.num_pedestrians).repeat(1, 2) * 1e9
    assert others.min() >= 2 * PEDESTRIAN_RADIUS + DISCOMFORT - 1e-5
    return goals, robot_points, keep_out


def test_a_jammed_ring_gets_a_fresh_crowd(monkeypatch):
    """A few crowds in a thousand of 35 pedestrians around a unicycle jam (no room left for the last
    one): seed 1000's first reset of 50 worlds has one; that world is placed again, validly, and the
    compiled first round places the same crowds as the torch rounds."""
    from marl_crowd import scenarios

    crowds, place_crowd = [], scenarios.PaperScenario._place_crowd

    def spied(self, gen, radii, *rest):
        starts, jammed = place_crowd(self, gen, radii, *rest)
        crowds.append((radii.shape[0], int(jammed.sum())))
        return starts, jammed

    monkeypatch.setattr(scenarios.PaperScenario, "_place_crowd", spied)
    placed = []
    for compiled in (True, False):
        monkeypatch.setattr(scenarios, "COMPILED_PLACEMENT", compiled)
        crowds.clear()
        world = marl_crowd.make_world(50, seed=1000, robot_model="unicycle", num_pedestrians=35)
        world.reset()
        assert crowds == [(50, 0), (50, 1), (1, 0)]  # one world jammed, its second crowd placed
        assert_crowd_keeps_its_distances(world, "unicycle")
        assert torch.equal(world.goals[:, 1:], -world.positions[:, 1:])
        placed.append(world.positions)
    assert torch.equal(*placed)


def test_a_ring_that_always_jams_fails_naming_the_redraws():
    from marl_crowd import scenarios

    with pytest.raises(
        RuntimeError,
        match=f"could not place 60 pedestrians in 2 world.*jammed.*"
        f"{scenarios.CROWD_REDRAWS + 1} crowds in a row; lower the number",
    ):
        marl_crowd.make_world(2, seed=0, robot_model="unicycle", num_pedestrians=60)


def test_single_integrator_robot_start_goal_and_heading():
    world = marl_crowd.make_world(512, seed=2)
    start, goal = world.positions[:, 0], world.goals[:, 0]
    for points in (start, goal):
        assert points.abs().max() <= 6.0 and points.abs().max() > 5.9  # uniform in [-6, 6]^2, no inset
    assert (start - goal).norm(dim=-1).min() >= 8.0
    assert torch.all(world.headings[:, 0] == torch.tensor(math.pi / 2))


def test_unicycle_robot_start_goal_and_heading():
    world = marl_crowd.make_world(512, seed=2, robot_model="unicycle")
    start, goal = world.positions[:, 0], world.goals[:, 0]
    torch.testing.assert_close(start.norm(dim=-1), torch.full((512,), 6.0))  # on the circle of radius 6
    angle = torch.atan2(start[:, 1], start[:, 0])
    assert angle.cos().mean().abs() < 0.15 and angle.sin().mean().abs() < 0.15
    assert goal.abs().max() <= 6.0 and (start - goal).norm(dim=-1).min() >= 6.0
    heading = world.headings[:, 0]  # uniform, wrapped to [-pi, pi): not pointed at the goal
    assert heading.min() >= -math.pi and heading.max() < math.pi
    assert heading.std() == pytest.approx(2 * math.pi / math.sqrt(12), rel=0.1)
    to_goal = torch.atan2(goal[:, 1] - start[:, 1], goal[:, 0] - start[:, 0])
    assert (heading - to_goal).abs().min() > 0 and not torch.allclose(heading, to_goal)


# Sampled with seed 3: the same seed gives the same paper world (and a refactoring must not move an agent).
PAPER_PINS = {
    "single_integrator": {
        "robot_start": [[-2.56989, -5.676542], [-5.200251, -2.952511], [0.726953, 5.017171], [-4.053092, 3.311165]],
        "robot_goal": [[5.4856, 0.065192], [1.669191, 3.017365], [5.325541, -1.99109], [3.652283, -0.086032]],
        "robot_heading": [1.570796, 1.570796, 1.570796, 1.570796],
        "pedestrian_start": [[5.531949, -7.27967], [-8.750725, -1.635228], [-2.333616, 7.098747]],
    },
    "unicycle": {
        "robot_start": [[5.997847, 0.160712], [2.703593, 5.356359], [3.843043, 4.607713], [5.83248, -1.407895]],
        "robot_goal": [[-4.493637, -4.969499], [-4.053092, 3.311165], [-1.120401, 0.368523], [1.669191, 3.017365]],
        "robot_heading": [-2.316018, -2.645101, -2.850897, 1.123567],
        "pedestrian_start": [[6.850431, -5.381333], [7.143791, 5.049739], [-8.37771, 3.070568]],
    },
}


@pytest.mark.parametrize("robot_model", sorted(PAPER_PINS))
def test_same_seed_same_paper_world(robot_model):
    world = marl_crowd.make_world(4, seed=3, robot_model=robot_model)
    pinned = PAPER_PINS[robot_model]
    close = lambda actual, expected: torch.testing.assert_close(actual, torch.tensor(expected), atol=1e-5, rtol=0)  # noqa: E731
    close(world.positions[:, 0], pinned["robot_start"])
    close(world.goals[:, 0], pinned["robot_goal"])
    close(world.headings[:, 0], pinned["robot_heading"])
    close(world.positions[1, [1, 2, 20]], pinned["pedestrian_start"])

    def run(seed):
        world = marl_crowd.make_world(8, seed=seed, robot_model=robot_model, max_steps=60)
        trajectory = []
        for _ in range(150):  # through arrivals, new goals and resets
            result = world.step(torch.tensor([0.8, 0.4]).expand(8, 1, 2))
            if bool(result.world_done.any()):
                world.reset(result.world_done)
            trajectory.append(torch.cat([world.positions, world.goals], dim=-1))
        return torch.stack(trajectory)

    first = run(5)
    assert torch.equal(first, run(5)) and not torch.equal(first, run(6))


# ---------------------------------------------------------------------------- new goals on arrival


def scripted(positions, goals, speeds=None, num_worlds=1, **options):
    """A paper world of external, still pedestrians (motion noise off) at scripted places: positions and
    goals [[x, y], ...] of the robot then the pedestrians, and the pedestrians' preferred speeds."""
    num_peds = len(positions) - 1
    world = marl_crowd.make_world(
        num_worlds, num_pedestrians=num_peds, pedestrian_policy="external", motion_noise=False, **options
    )
    state = {
        "positions": torch.tensor([positions] * num_worlds),
        "goals": torch.tensor([goals] * num_worlds),
        "velocities": torch.zeros(num_worlds, num_peds + 1, 2),
    }
    if speeds is not None:
        state["preferred_speeds"] = torch.tensor([[1.5] + speeds] * num_worlds)
    world.set_state(**state)
    return world


def still(world, robot_action=(0.0, 0.0)):
    n = world.num_worlds
    return world.step(
        torch.tensor(robot_action).expand(n, world.num_robots, 2), torch.zeros(n, world.num_pedestrians, 2)
    )


def test_new_goal_on_arrival_on_the_ring_clear_of_the_others():
    # pedestrian 0 sits 0.3 m from its goal (within r_h + 0.1); the robot and pedestrian 1 sit on the ring
    robot, robot_goal = [RING, 0.0], [0.0, -RING]
    positions = [robot, [0.0, 0.3], [-RING, 0.0]]
    goals = [robot_goal, [0.0, 0.0], [0.0, RING]]
    world = scripted(positions, goals, speeds=[1.5, 1.0], num_worlds=512)
    result = still(world)
    assert result.pedestrian_rewards[:, 0].min() >= 1.0  # the arrival bonus: it arrived
    new = world.goals[:, 1]
    box = ring_box_distance(new)
    assert box.max() <= 0.75 + 0.01 and box.max() > 0.5  # on the ring within +/- v_pref / 2 = 0.75 per axis
    to_robot = distances(new[:, None], torch.tensor([[robot, robot_goal]] * 512))
    assert to_robot.min() >= PEDESTRIAN_RADIUS + ROBOT_RADIUS + DISCOMFORT
    to_other = distances(new[:, None], torch.tensor([[positions[2], goals[2]]] * 512))
    assert to_other.min() >= 2 * PEDESTRIAN_RADIUS + DISCOMFORT
    angle = torch.atan2(new[:, 1], new[:, 0])  # a fresh angle, not the antipode of the old goal
    assert angle.cos().mean().abs() < 0.15 and angle.sin().mean().abs() < 0.15
    assert torch.equal(world.goals[:, 2], torch.tensor([[0.0, RING]] * 512))  # the others keep theirs


def test_old_goal_kept_when_every_draw_is_rejected():
    # 16 other pedestrians stand on the ring and head for points of it: their positions and goals,
    # 2 pi / 32 apart, leave no point of the ring +/- 0.25 m (v_pref 0.5) clear of them by 1.05 m
    angle = torch.arange(32) * 2 * math.pi / 32
    points = (torch.stack([angle.cos(), angle.sin()], dim=-1) * RING).tolist()
    positions = [[0.0, 3.0], [0.0, -1.0]] + points[0::2]
    goals = [[0.0, -3.0], [0.0, -1.0]] + points[1::2]
    world = scripted(positions, goals, speeds=[0.5] + [1.0] * 16, num_worlds=16)
    for _ in range(3):  # arrived, no goal found: it stays, and tries again each step
        result = still(world)
        assert result.pedestrian_rewards[:, 0].min() >= 1.0
        assert torch.equal(world.goals[:, 1], torch.tensor([[0.0, -1.0]] * 16))
    opened = scripted(positions[:3], goals[:3], speeds=[0.5, 1.0], num_worlds=16)  # the same, one other pedestrian
    still(opened)
    assert not torch.equal(opened.goals[:, 1], torch.tensor([[0.0, -1.0]] * 16))


@pytest.mark.parametrize(
    "options, distance, arrives",
    [
        ({}, 0.45, True),  # r_h + 0.1 = 0.5
        ({}, 0.55, False),
        ({"preset": "uniform"}, 0.45, False),  # 0.3
        ({"pedestrian_goal_tolerance": 0.6}, 0.55, True),
    ],
)
def test_arrival_tolerance(options, distance, arrives):
    world = scripted([[0.0, 5.0], [0.0, 0.0]], [[0.0, -5.0], [distance, 0.0]], **options)
    still(world)
    assert bool((world.goals[0, 1] != torch.tensor([distance, 0.0])).any()) is arrives


# ---------------------------------------------------------------------------- motion noise


@pytest.mark.parametrize(
    "options, near_perturbed", [({}, False), ({"gmm_goal_gate": 0.0}, True), ({"preset": "uniform"}, True)]
)
def test_no_noise_within_two_radii_of_the_goal(options, near_perturbed):
    # pedestrian 0 is 0.7 m from its goal (< 2 r_h = 0.8, > the arrival tolerance), pedestrian 1 far
    world = marl_crowd.make_world(64, num_pedestrians=2, pedestrian_policy="external", seed=0, **options)
    positions = torch.tensor([[[0.0, 5.0], [0.0, 0.0], [3.0, 0.0]]]).repeat(64, 1, 1)
    goals = torch.tensor([[[0.0, -5.0], [0.7, 0.0], [3.0, 6.0]]]).repeat(64, 1, 1)
    world.set_state(positions=positions, goals=goals, velocities=torch.zeros(64, 3, 2))
    action = torch.tensor([[0.3, 0.0], [0.0, 0.3]]).expand(64, 2, 2)
    world.step(torch.zeros(64, 1, 2), action)
    near_exact = torch.equal(world.velocities[:, 1], action[:, 0])
    assert near_exact is not near_perturbed
    assert not torch.equal(world.velocities[:, 2], action[:, 1])  # the far one is perturbed


@pytest.mark.parametrize(
    "options, clipped", [({}, True), ({"gmm_clip_to_preferred_speed": False}, False), ({"preset": "uniform"}, False)]
)
def test_noisy_velocities_clipped_to_the_preferred_speed(options, clipped):
    world = marl_crowd.make_world(32, seed=0, **options)
    excess = []
    for _ in range(40):
        world.step(torch.zeros(32, 1, 2))
        excess.append((world.velocities[:, 1:].norm(dim=-1) - world.preferred_speeds[:, 1:]).max())
    assert bool(max(excess) <= 1e-5) is clipped


# ---------------------------------------------------------------------------- walls


@pytest.mark.parametrize(
    "options, wall",
    [
        ({}, WALL),
        ({"wall_half_extent": math.inf}, None),
        ({"preset": "uniform"}, None),
        ({"preset": "uniform", "wall_half_extent": 7.0}, 7.0),
    ],
)
def test_walls_clamp_positions_not_velocities(options, wall):
    # the robot drives out through a corner, the pedestrian walks out through the left wall
    start = WALL - 0.1 if wall is None else wall - 0.1
    world = scripted([[start, start], [-start, 0.0]], [[-5.0, -5.0], [-20.0, 0.0]], speeds=[1.0], **options)
    for _ in range(3):
        world.step(torch.tensor([[[1.0, 1.0]]]), torch.tensor([[[-1.0, 0.0]]]))
    expected = start + 0.3 if wall is None else wall
    torch.testing.assert_close(world.positions[0], torch.tensor([[expected, expected], [-expected, 0.0]]))
    torch.testing.assert_close(world.velocities[0], torch.tensor([[1.0, 1.0], [-1.0, 0.0]]))


# ---------------------------------------------------------------------------- both robot models


@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
def test_both_robot_models_run_episodes_in_the_paper_world(robot_model):
    world = marl_crowd.make_world(32, seed=0, robot_model=robot_model)
    controller = marl_crowd.make_controller("goal_seeking", world)
    obs, outcomes = world.observations(), torch.zeros(3)
    for _ in range(300):
        result = world.step(controller(obs))
        episodes = result.episodes
        outcomes += torch.stack([episodes.success.sum(), episodes.collision.sum(), episodes.timeout.sum()])
        obs = world.reset(result.world_done) if bool(result.world_done.any()) else result.observations
        assert world.positions.abs().max() <= WALL
    assert outcomes[0] > 0 and outcomes[1] > 0  # some reach their goal, some are hit
    if robot_model == "unicycle":
        assert world.headings[:, 0].min() >= -math.pi and world.headings[:, 0].max() < math.pi
        assert world.controls[..., 1].abs().max() <= math.pi / 2  # omega_max


# ---------------------------------------------------------------------------- the paper_code reward


def reward_world(robot_model="single_integrator", pedestrian=(5.0, 5.0), goal=(5.0, 0.0)):
    world = scripted(
        [[0.0, 0.0], list(pedestrian)], [list(goal), [9.0, 9.0]], reward_set="paper_code", robot_model=robot_model
    )
    world.headings.zero_()
    return world


@pytest.mark.parametrize(
    "robot_model, pedestrian, goal, action, expected",
    [
        # progress: k_p (d_{k-1} - d_k), k_p = 2, 0.1 m closer
        ("single_integrator", (5.0, 5.0), (5.0, 0.0), (1.0, 0.0), (2 * 0.1 - 0.025) / 10),
        # away from the goal: negative progress
        ("single_integrator", (5.0, 5.0), (5.0, 0.0), (-1.5, 0.0), (-2 * 0.15 - 0.025) / 10),
        # discomfort replaces progress: clearance hypot(0.1, 0.8) - 0.7 < 0.25
        (
            "single_integrator",
            (0.0, 0.8),
            (5.0, 0.0),
            (1.0, 0.0),
            ((math.hypot(0.1, 0.8) - 0.7 - 0.25) * 10 * 0.1 - 0.025) / 10,
        ),
        # success: +20 (within 0.3 m of the goal), the constant term too
        ("single_integrator", (5.0, 5.0), (0.35, 0.0), (1.0, 0.0), (20 - 0.025) / 10),
        # collision: -20
        ("single_integrator", (0.75, 0.0), (5.0, 0.0), (1.0, 0.0), (-20 - 0.025) / 10),
        # unicycle, driving backward toward the goal behind it while turning: k_p = 3, spin 4.5 (omega dt)^2,
        # backward 0.1 |v|
        ("unicycle", (5.0, 5.0), (-5.0, 0.0), (-1.0, 1.0), (3 * 0.1 - 4.5 * 0.1**2 - 0.1 * 1.0 - 0.025) / 10),
        # unicycle success (within 0.6 m) with the spin term
        ("unicycle", (5.0, 5.0), (0.65, 0.0), (1.0, -1.0), (20 - 4.5 * 0.1**2 - 0.025) / 10),
    ],
)
def test_paper_code_reward_by_hand(robot_model, pedestrian, goal, action, expected):
    world = reward_world(robot_model, pedestrian, goal)
    result = still(world, action)
    assert result.rewards[0, 0].item() == pytest.approx(expected, abs=1e-6)


def test_paper_code_reward_clips_and_collision_over_success():
    true, false = torch.tensor([[True]]), torch.tensor([[False]])
    one = lambda value: torch.tensor([[value]])  # noqa: E731

    def reward(reached=false, collided=false, closer=0.0, clearance=5.0, controls=(0.0, 0.0), unicycle=False):
        return paper_code_reward(
            reached,
            collided,
            one(5.0 + closer),
            one(5.0),
            one(clearance),
            torch.tensor([[controls]]),
            unicycle,
            0.1,
            1.5,
            math.pi / 2,
        ).item()

    assert reward(closer=1.0) == pytest.approx((0.1 * 1.5 * 2 - 0.025) / 10)  # progress clipped at dt v_max k_p
    assert reward(closer=-1.0, unicycle=True) == pytest.approx((-0.1 * 1.5 * 3 - 0.025) / 10)
    spin = 4.5 * (math.pi / 2 * 0.1) ** 2
    assert reward(controls=(-9.0, 9.0), unicycle=True) == pytest.approx((-spin - 0.1 * 1.5 - 0.025) / 10)
    assert reward(reached=true, collided=true) == pytest.approx((-20 - 0.025) / 10)
    assert reward(reached=true, clearance=0.1) == pytest.approx((20 - 0.025) / 10)  # success over discomfort


@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
@pytest.mark.parametrize("num_worlds, num_pedestrians", [(1, 20), (7, 20), (64, 30)])
def test_compiled_ring_placement_equals_the_torch_rounds(monkeypatch, robot_model, num_worlds, num_pedestrians):
    """The compiled first round places the same crowd, and leaves the random stream where the torch
    rounds do, also where some pedestrians need further rounds (30 pedestrians crowd the ring)."""
    from marl_crowd import scenarios

    def placements(compiled):
        monkeypatch.setattr(scenarios, "COMPILED_PLACEMENT", compiled)
        world = marl_crowd.make_world(num_worlds, seed=11, robot_model=robot_model, num_pedestrians=num_pedestrians)
        out = [(world.positions.clone(), world.goals.clone())]
        for _ in range(4):
            world.reset()
            out.append((world.positions.clone(), world.goals.clone()))
        return out, world.generator.get_state()

    (compiled, compiled_state), (reference, reference_state) = placements(True), placements(False)
    for (p, g), (p_ref, g_ref) in zip(compiled, reference, strict=True):
        assert torch.equal(p, p_ref) and torch.equal(g, g_ref)
    assert torch.equal(compiled_state, reference_state)


# ---------------------------------------------------------------------------- the robot's heading θ

THETA = 6  # the robot state's heading slot: [x, y, x_g, y_g, v_x, v_y, θ, R_r]


def heading_runs(steps: int = 12, **options) -> tuple[list, list]:
    """The same episodes with robot_heading "velocity" and "code": world 0's robot moves (turning), world 1's
    stands still; per step the observations, rewards, done flags and the state."""
    runs = []
    for heading in ("velocity", "code"):
        world = marl_crowd.make_world(2, seed=5, robot_heading=heading, **options)
        trace = [(world.reset(), None, None, world.positions.clone(), world.velocities.clone(), world.headings.clone())]
        for k in range(steps):
            actions = torch.zeros(2, world.num_robots, 2)
            actions[0] = torch.tensor([math.cos(0.3 * k), math.sin(0.3 * k)])
            result = world.step(actions)
            trace.append(
                (
                    result.observations,
                    result.rewards,
                    result.terminated | result.truncated,
                    world.positions.clone(),
                    world.velocities.clone(),
                    world.headings.clone(),
                )
            )
        runs.append(trace)
    return runs[0], runs[1]


@pytest.mark.parametrize("step_path", ["fused", "batched"])
@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_code_heading_is_half_pi_at_reset_then_zero_and_changes_only_the_observed_theta(scenario, step_path):
    velocity, code = heading_runs(scenario=scenario, step_path=step_path)
    half_pi = torch.tensor(math.pi / 2)
    assert torch.all(code[0][0][..., THETA] == half_pi)  # the authors' reset, whatever the scenario's
    for step, (v, c) in enumerate(zip(velocity, code, strict=True)):
        if step:
            assert torch.equal(c[0][..., THETA], torch.zeros(2, 1))  # exactly 0.0, moving or standing
            assert torch.equal(c[5][:, 0], torch.zeros(2))
            assert torch.equal(v[1], c[1]) and torch.equal(v[2], c[2])  # rewards, done flags
        others = [i for i in range(v[0].shape[-1]) if i != THETA]
        assert torch.equal(v[0][..., others], c[0][..., others]), step  # every other observed value
        assert torch.equal(v[3], c[3]) and torch.equal(v[4], c[4])  # positions, velocities
        assert torch.equal(v[5][:, 1:], c[5][:, 1:])  # the pedestrians' headings
    # "velocity" (the default): the executed velocity's direction, kept while standing still
    last = velocity[-1]
    torch.testing.assert_close(last[0][0, 0, THETA], torch.atan2(last[4][0, 0, 1], last[4][0, 0, 0]), rtol=0, atol=0)
    if scenario == "paper":
        assert last[0][1, 0, THETA] == half_pi
    assert marl_crowd.make_world(1).config.robot.heading == "velocity"


@pytest.mark.parametrize("step_path", ["fused", "batched"])
def test_code_heading_is_half_pi_again_when_a_robot_respawns(step_path):
    world = marl_crowd.make_world(
        2,
        seed=1,
        robot_heading="code",
        scenario="random",
        num_robots=2,
        respawn_robots=True,
        crowd_reset="never",
        max_steps=4,
        step_path=step_path,
    )
    world.reset()
    for _ in range(3):
        assert torch.all(world.step(torch.ones(2, 2, 2)).observations[..., THETA] == 0.0)
    result = world.step(torch.ones(2, 2, 2))  # every robot times out (or collides) and starts anew
    assert torch.all(result.truncated | result.terminated)
    assert torch.all(result.observations[..., THETA] == torch.tensor(math.pi / 2))


def test_the_unicycle_integrates_its_heading_whatever_robot_heading_says():
    velocity, code = heading_runs(robot_model="unicycle")
    for v, c in zip(velocity, code, strict=True):
        for x, y in zip(v, c, strict=True):
            assert (x is None and y is None) or torch.equal(x, y)
    assert velocity[-1][5][0, 0] != velocity[1][5][0, 0]  # it turned
