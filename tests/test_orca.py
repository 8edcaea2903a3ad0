"""Batched ORCA pedestrians: the LP pieces by hand, agreement with RVO2 (pyrvo), long collision-free
runs, config validation and the PettingZoo API.

The batched kernel computes in float32 in RVO2's order of operations, so on every scene here its
velocities equal pyrvo's to the last bit; the tests allow ATOL (1e-5 m/s) so that a platform whose
compiler rounds differently still passes, and whole runs must give the same arrivals.
"""

import math

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test

import marl_crowd
from marl_crowd.config import world_config
from marl_crowd.policies.pedestrians import ORCA, CrowdState, ORCAConfig, RVO2Reference, orca_rvo2
from marl_crowd.policies.pedestrians import _orca_kernels as kernels

ATOL = 1e-5  # m/s
needs_pyrvo = pytest.mark.skipif(orca_rvo2.pyrvo is None, reason=f"pyrvo not importable: {orca_rvo2.PYRVO_ERROR}")


def lines(*rows):
    """ORCA lines [direction_x, direction_y, point_x, point_y] as the kernels take them."""
    return np.array(rows, dtype=np.float32).reshape(-1, 4)


# ---------------------------------------------------------------- LP pieces by hand


def test_lp2_speed_circle_only():
    empty = lines()
    assert kernels.linear_program2(empty, 0, np.float32(1.0), np.float32(3.0), np.float32(4.0), False) == pytest.approx(
        (0, 0.6, 0.8)
    )
    assert kernels.linear_program2(empty, 0, np.float32(1.0), np.float32(0.3), np.float32(0.4), False) == pytest.approx(
        (0, 0.3, 0.4)
    )


def test_lp2_projects_on_one_half_plane():
    # direction (0, 1) through (1, 0): permitted x <= 1 (left of the direction)
    one = lines([0, 1, 1, 0])
    assert kernels.linear_program2(one, 1, np.float32(5.0), np.float32(2.0), np.float32(0.5), False) == pytest.approx(
        (1, 1.0, 0.5)
    )


def test_lp2_corner_and_circle():
    # x <= 1 and y <= 1; the corner (1, 1) lies outside a speed circle of 1.2
    two = lines([0, 1, 1, 0], [-1, 0, 0, 1])
    assert kernels.linear_program2(two, 2, np.float32(10.0), np.float32(3.0), np.float32(3.0), False) == pytest.approx(
        (2, 1.0, 1.0)
    )
    r = 1.2 / math.sqrt(2)
    assert kernels.linear_program2(two, 2, np.float32(1.2), np.float32(3.0), np.float32(3.0), False) == pytest.approx(
        (2, r, r), abs=1e-6
    )


def test_infeasible_half_planes_fall_back_to_lp3():
    # x >= 1, y >= 1 and x + y <= 0 cannot all hold: LP3 balances the three violations,
    # 1 - t = sqrt(2) t on the diagonal x = y = t
    s = 1 / math.sqrt(2)
    triangle = lines([0, -1, 1, 0], [1, 0, 0, 1], [-s, s, 0, 0])
    radius = np.float32(5.0)
    fail, x, y = kernels.linear_program2(triangle, 3, radius, np.float32(0.0), np.float32(0.0), False)
    assert fail < 3
    t = 1 / (1 + math.sqrt(2))
    result = kernels.linear_program3(triangle, 3, 0, fail, radius, x, y, np.empty((3, 4), np.float32))
    assert result == pytest.approx((t, t), abs=1e-5)


def test_lp3_line_beyond_the_speed_circle():
    # x >= 2 with speed 1: the least violating velocity is full speed toward the line
    far = lines([0, -1, 2, 0])
    fail, x, y = kernels.linear_program2(far, 1, np.float32(1.0), np.float32(0.0), np.float32(1.0), False)
    assert fail == 0
    assert kernels.linear_program3(far, 1, 0, 0, np.float32(1.0), x, y, np.empty((1, 4), np.float32)) == pytest.approx(
        (1.0, 0.0)
    )


def orca_line(rel_p, rel_v, combined_radius, time_horizon, dt, velocity, share=0.5):
    line = np.empty(4, np.float32)
    f = np.float32
    kernels.orca_line(
        f(rel_p[0]),
        f(rel_p[1]),
        f(rel_v[0]),
        f(rel_v[1]),
        f(combined_radius),
        f(1 / time_horizon),
        f(1 / dt),
        f(share),
        f(velocity[0]),
        f(velocity[1]),
        line,
    )
    return line


def test_orca_line_cases_by_hand():
    # cut-off disc: neighbour 2 m ahead, both still, tau 2 s: VO disc centre (1, 0), radius 0.5
    assert orca_line((2, 0), (0, 0), 1.0, 2.0, 0.1, (0, 0)) == pytest.approx([0, 1, 0.25, 0])
    # leg: head-on at 1 m/s each, 4 m apart, tau 4 s; relative velocity (2, 0) is 0.5 from the right leg
    r15 = math.sqrt(15)
    assert orca_line((4, 0), (2, 0), 1.0, 4.0, 0.1, (1, 0)) == pytest.approx(
        [-r15 / 4, 0.25, 1 - 1 / 16, -r15 / 16], abs=1e-6
    )
    # overlap by 0.5 m: separate within one step (5 m/s), half of it each: vx <= -2.5
    assert orca_line((0.5, 0), (0, 0), 1.0, 5.0, 0.1, (0, 0)) == pytest.approx([0, 1, -2.5, 0])
    # full responsibility takes the whole correction
    assert orca_line((0.5, 0), (0, 0), 1.0, 5.0, 0.1, (0, 0), share=1.0) == pytest.approx([0, 1, -5.0, 0])


# ---------------------------------------------------------------- agreement with RVO2


def random_crowd(seed, num_worlds=64, num_robots=1, num_pedestrians=20, spread=6.0, present_robots=True):
    """Random positions (overlaps included), velocities and goals: every branch of ORCA is hit."""
    g = torch.Generator().manual_seed(seed)
    N = num_robots + num_pedestrians
    rand = lambda *shape: torch.rand(*shape, generator=g) * 2 - 1  # noqa: E731
    radii = torch.full((num_worlds, N), 0.4)
    radii[:, :num_robots] = 0.3
    present = torch.ones(num_worlds, N, dtype=torch.bool)
    if not present_robots:
        present[::2, :num_robots] = False
    speeds = torch.rand(num_worlds, num_pedestrians, generator=g) + 0.5
    return CrowdState(
        rand(num_worlds, N, 2) * spread,
        rand(num_worlds, N, 2) * 1.5,
        radii,
        present,
        rand(num_worlds, num_pedestrians, 2) * 6.0,
        speeds,
        num_robots,
        0.1,
    )


SCENES = {
    "sparse": {"spread": 6.0},
    "dense_overlapping": {"spread": 2.0},
    "robots": {"spread": 3.0, "react": True},
    "robots_absent": {"spread": 3.0, "react": True, "present_robots": False},
    "few_neighbors": {"spread": 3.0, "config": ORCAConfig(neighbor_dist=2.5, max_neighbors=3)},
    "no_safety_space": {"spread": 3.0, "config": ORCAConfig(safety_space=0.0, time_horizon=2.0)},
}


@needs_pyrvo
@pytest.mark.parametrize("scene", SCENES.values(), ids=SCENES.keys())
def test_one_step_matches_rvo2_on_random_crowds(scene):
    scene = dict(scene)
    react, config = scene.pop("react", False), scene.pop("config", None)
    state = random_crowd(1, **scene)
    ours, reference = ORCA(config, react)(state), RVO2Reference(config, react)(state)
    torch.testing.assert_close(ours, reference, atol=ATOL, rtol=0)


def test_small_batches_run_serially_with_the_same_result():
    state = random_crowd(2, num_worlds=32, spread=3.0)
    batched = ORCA(react_to_robots=True)(state)
    for w in range(4):
        one = CrowdState(
            state.positions[w : w + 1],
            state.velocities[w : w + 1],
            state.radii[w : w + 1],
            state.present[w : w + 1],
            state.goals[w : w + 1],
            state.preferred_speeds[w : w + 1],
            1,
            0.1,
        )
        assert torch.equal(ORCA(react_to_robots=True)(one), batched[w : w + 1])


def circle_scene(num_worlds, num_agents, radius=5.0, seed=0):
    """RVO2's circle: agents on a circle head for the antipodal points; slightly uneven angles and
    preferred speeds U[0.5, 1.5] break the symmetry. One robot, far away, ignored."""
    g = torch.Generator().manual_seed(seed)
    jitter = 0.2 * (torch.rand(num_worlds, num_agents, generator=g) - 0.5)
    angle = torch.arange(num_agents) * 2 * math.pi / num_agents + jitter
    start = radius * torch.stack([angle.cos(), angle.sin()], dim=-1)
    positions = torch.cat([torch.full((num_worlds, 1, 2), 50.0), start], dim=1)
    speeds = 0.5 + torch.rand(num_worlds, num_agents, generator=g)
    return positions, -start, torch.full((num_worlds, num_agents + 1), 0.4), speeds


def run_scene(policy, scene, steps, reference=None, dt=0.1, tolerance=0.3):
    """Integrate ``policy`` (p += dt v); each agent stops at its goal (its goal becomes where it is).

    Returns velocities (T, B, P, 2), first-arrival steps (B, P) (-1: never), the smallest gap
    between two pedestrian discs (m) and, when ``reference`` is given, the largest difference of
    its velocities from the policy's on the same states (m/s).
    """
    positions, goals, radii, speeds = (t.clone() for t in scene)
    B, P = goals.shape[:2]
    velocities, present = torch.zeros_like(positions), torch.ones(radii.shape, dtype=torch.bool)
    arrivals, history, gap, difference = torch.full((B, P), -1), [], math.inf, 0.0
    apart = torch.eye(P) * 1e9
    for step in range(steps):
        state = CrowdState(positions, velocities, radii, present, goals, speeds, 1, dt)
        v = policy(state)
        if reference is not None:
            difference = max(difference, float((reference(state) - v).abs().max()))
        history.append(v)
        positions = torch.cat([positions[:, :1], positions[:, 1:] + dt * v], dim=1)
        velocities = torch.cat([velocities[:, :1], v], dim=1)
        peds = positions[:, 1:]
        gap = min(gap, float((torch.cdist(peds, peds) + apart).min()) - 0.8)
        reached = ((peds - goals).norm(dim=-1) < tolerance) & (arrivals < 0)
        arrivals[reached] = step
        goals = torch.where(reached.unsqueeze(-1), peds, goals)
    return torch.stack(history), arrivals, gap, difference


@needs_pyrvo
@pytest.mark.parametrize("num_agents", [8, 12])
def test_circle_runs_like_rvo2(num_agents):
    # each backend integrates its own velocities: whole runs coincide
    scene = circle_scene(2, num_agents)
    ours, ours_arrivals, ours_gap, _ = run_scene(ORCA(), scene, 400)
    rvo2, rvo2_arrivals, rvo2_gap, _ = run_scene(RVO2Reference(), scene, 400)
    torch.testing.assert_close(ours, rvo2, atol=ATOL, rtol=0)
    assert torch.equal(ours_arrivals, rvo2_arrivals)
    assert (ours_arrivals >= 0).all(), "every agent reaches the antipode"
    assert ours_gap > 0 and rvo2_gap > 0, "no overlaps"


@needs_pyrvo
def test_twenty_agent_circle_matches_rvo2_at_every_step():
    # Two neighbours at exactly the same float32 distance are ordered by RVO2's k-d tree, by index
    # here; the LP's rounding then differs by ~1e-10 m/s and a jammed circle amplifies it, so the
    # backends are compared on the same states along ORCA's run rather than free-running.
    scene = circle_scene(2, 20)
    _, arrivals, gap, difference = run_scene(ORCA(), scene, 600, reference=RVO2Reference())
    assert difference <= ATOL
    assert (arrivals >= 0).all() and gap > 0


def world_run(policy, steps, num_worlds=4, **kwargs):
    """Velocities (T, B, P, 2) and goal arrivals of a world whose robots drive at their goals."""
    world = marl_crowd.make_world(
        num_worlds, seed=3, pedestrian_policy=policy, motion_noise=False, max_steps=100_000, **kwargs
    )
    R, history, arrivals = world.num_robots, [], 0
    for _ in range(steps):
        goals = world.goals[:, R:].clone()
        heading = world.goals[:, :R] - world.positions[:, :R]
        world.step(heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-6))
        arrivals += int((world.goals[:, R:] != goals).any(dim=-1).sum())
        history.append(world.velocities[:, R:].clone())
    return torch.stack(history), arrivals


@needs_pyrvo
@pytest.mark.parametrize(
    "kwargs",
    [{}, {"pedestrians_react_to_robots": True}, {"scenario": "circle_crossing"}],
    ids=["random", "react_to_robots", "circle_crossing"],
)
def test_world_runs_like_rvo2(kwargs):
    ours, ours_arrivals = world_run("orca", 300, **kwargs)
    rvo2, rvo2_arrivals = world_run("orca_rvo2", 300, **kwargs)
    # Free-running worlds agree to ATOL step for step until an exact float32 distance tie orders two
    # neighbours differently (k-d tree vs index order, see the circle test); from then on the runs may
    # drift apart by up to ~1e-3 m/s while arriving at the same goals.
    torch.testing.assert_close(ours[:150], rvo2[:150], atol=ATOL, rtol=0)
    torch.testing.assert_close(ours, rvo2, atol=1e-3, rtol=0)
    assert ours_arrivals == rvo2_arrivals > 0


def test_reference_without_pyrvo_raises_a_clear_import_error(monkeypatch):
    monkeypatch.setattr(orca_rvo2, "pyrvo", None)
    with pytest.raises(ImportError, match=r"pyrvo.*marl_crowd\[rvo2\]"):
        RVO2Reference()


@needs_pyrvo
def test_reference_refuses_a_robot_share_rvo2_cannot_compute():
    with pytest.raises(ValueError, match="robot_responsibility"):
        RVO2Reference(ORCAConfig(robot_responsibility=1.0), react_to_robots=True)


# ---------------------------------------------------------------- behaviour


def one_pedestrian_facing_a_robot(robot_present=True):
    # pedestrian at the origin heading +x at 1 m/s, a still robot 2 m ahead
    return CrowdState(
        torch.tensor([[[2.0, 0.0], [0.0, 0.0]]]),
        torch.tensor([[[0.0, 0.0], [1.0, 0.0]]]),
        torch.tensor([[0.3, 0.4]]),
        torch.tensor([[robot_present, True]]),
        torch.tensor([[[10.0, 0.0]]]),
        torch.tensor([[1.0]]),
        1,
        0.1,
    )


def test_robots_ignored_unless_pedestrians_react_and_full_share_avoids_more():
    state = one_pedestrian_facing_a_robot()
    torch.testing.assert_close(ORCA()(state), torch.tensor([[[1.0, 0.0]]]))
    torch.testing.assert_close(
        ORCA(react_to_robots=True)(one_pedestrian_facing_a_robot(False)), torch.tensor([[[1.0, 0.0]]])
    )
    half = ORCA(react_to_robots=True)(state)[0, 0]
    full = ORCA(ORCAConfig(robot_responsibility=1.0), react_to_robots=True)(state)[0, 0]
    assert 0 < half[1].abs() < full[1].abs(), "the robot is avoided sideways, more so with full responsibility"


def no_overlaps_and_arrivals(steps, num_worlds):
    world = marl_crowd.make_world(num_worlds, seed=0, pedestrian_policy="orca", motion_noise=False, max_steps=100_000)
    R, P = world.num_robots, world.num_pedestrians
    arrivals, gap, apart = torch.zeros(num_worlds, P, dtype=torch.long), math.inf, torch.eye(P) * 1e9
    for _ in range(steps):
        goals = world.goals[:, R:].clone()
        world.step(torch.zeros(num_worlds, R, 2))
        arrivals += (world.goals[:, R:] != goals).any(dim=-1)
        peds = world.positions[:, R:]
        gap = min(gap, float((torch.cdist(peds, peds) + apart).min()) - 2 * 0.4)
    return gap, arrivals


def test_twenty_orca_pedestrians_never_overlap_and_reach_goals():
    gap, arrivals = no_overlaps_and_arrivals(600, 4)
    assert gap > 0
    assert arrivals.sum() >= 4 * 20, "on average one goal per pedestrian in 60 s"


@pytest.mark.slow
def test_twenty_orca_pedestrians_never_overlap_over_10000_steps():
    gap, arrivals = no_overlaps_and_arrivals(10_000, 4)
    assert gap > 0
    assert (arrivals >= 3).all(), "every pedestrian keeps reaching new goals"


def test_orca_world_passes_the_pettingzoo_api_test():
    parallel_api_test(marl_crowd.parallel_env(pedestrian_policy="orca", max_steps=60), num_cycles=200)


# ---------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"neighbor_dist": 0.0}, r"ORCAConfig.neighbor_dist must be > 0"),
        ({"max_neighbors": 0}, r"ORCAConfig.max_neighbors must be None \(all\) or an integer >= 1"),
        ({"max_neighbors": 2.5}, r"ORCAConfig.max_neighbors"),
        ({"max_neighbors": True}, r"ORCAConfig.max_neighbors"),
        ({"time_horizon": -1.0}, r"ORCAConfig.time_horizon must be > 0"),
        ({"safety_space": -0.1}, r"ORCAConfig.safety_space must be >= 0"),
        ({"robot_responsibility": 0.0}, r"ORCAConfig.robot_responsibility must be in \(0, 1\]"),
    ],
)
def test_bad_orca_config_names_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ORCAConfig(**kwargs)


def test_orca_flat_options_and_defaults():
    cfg = world_config(pedestrian_policy="orca").pedestrians.orca
    assert (cfg.neighbor_dist, cfg.max_neighbors, cfg.time_horizon, cfg.safety_space) == (10.0, None, 5.0, 0.1)
    cfg = world_config(
        orca_neighbor_dist=4.0,
        orca_max_neighbors=5.0,
        orca_time_horizon=2.0,
        orca_safety_space=0.0,
        orca_robot_responsibility=1.0,
    ).pedestrians.orca
    assert cfg == ORCAConfig(4.0, 5, 2.0, 0.0, 1.0) and isinstance(cfg.max_neighbors, int)
    with pytest.raises(ValueError, match="ORCAConfig.time_horizon"):
        world_config(orca_time_horizon=0.0)
