"""ORCA pedestrians and the ORCA robot with static geometry: RVO2's obstacle lines, checked against RVO2
itself (pyrvo), by hand, and on the structure the kernel derives from segments (links, convexity, RVO2's
obstacle tree).

The kernel's velocities equal RVO2's to float32 rounding (bit for bit on these scenes); the tests allow
the ATOL of the agent-only tests.
"""

import math
import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.policies.observation import ObservationLayout, split_observation
from marl_crowd.policies.pedestrians import ORCA, CrowdState, ORCAConfig, RVO2Reference, orca_rvo2
from marl_crowd.policies.pedestrians import _orca_kernels as kernels
from marl_crowd.policies.pedestrians import orca as orca_module
from marl_crowd.policies.robots import ControllerContext, RobotLimits
from marl_crowd.policies.robots.base import bind_worlds
from marl_crowd.policies.robots.orca_robot import ORCARobot, saturate
from marl_crowd.policies.robots.orca_robot import preferred_velocities as robot_preferred
from marl_crowd.policies.segments import box, polygon
from marl_crowd.scenes import STATIC_SCENARIOS

ATOL = 1e-5  # m/s, as tests/test_orca.py
needs_pyrvo = pytest.mark.skipif(orca_rvo2.pyrvo is None, reason=f"pyrvo not importable: {orca_rvo2.PYRVO_ERROR}")

#: a box and a lone wall beside it
GEOMETRY = box((0.0, 0.0), (1.0, 0.75)) + [((2.5, 1.5), (2.5, 4.5))]
#: rotated boxes, long walls their lines cross (RVO2's tree cuts them), a concave L and a wall across others
ROOM = (
    box((0.0, 0.0), (1.0, 0.75), 0.3)
    + box((-2.5, 2.0), (0.5, 0.5), 0.7)
    + [((-5.0, -3.5), (5.0, -3.5)), ((-5.0, 3.6), (5.0, 3.0)), ((3.0, -2.0), (3.5, 2.5))]
    + polygon([(-4.5, -3), (-1.5, -3), (-1.5, -2.5), (-4, -2.5), (-4, -1), (-4.5, -1)])
)
#: a U (two reflex corners) and a wall over its opening
U_SHAPE = polygon([(-2, -2), (2, -2), (2, 2), (1.5, 2), (1.5, -1.5), (-1.5, -1.5), (-1.5, 2), (-2, 2)]) + [
    ((-3, 2.5), (3, 2.7))
]


def structure(segments, mask=None):
    """The kernel's obstacle vertices of one world: points, directions, next, previous, convex."""
    segments = np.asarray(segments, dtype=np.float32).reshape(-1, 2, 2)
    mask = np.ones(len(segments), dtype=bool) if mask is None else np.asarray(mask)
    V = 2 * len(segments)
    points, directions = np.empty((V, 2), np.float32), np.empty((V, 2), np.float32)
    next_vertex, previous, convex = np.empty(V, np.int64), np.empty(V, np.int64), np.empty(V, np.bool_)
    n = kernels.obstacle_vertices(segments, mask, points, directions, next_vertex, previous, convex)
    return points[:n], directions[:n], next_vertex[:n], previous[:n], convex[:n]


# ---------------------------------------------------------------- structure from segments


def test_a_square_is_one_convex_ccw_chain():
    points, directions, next_vertex, previous, convex = structure(polygon([(0, 0), (2, 0), (2, 2), (0, 2)]))
    np.testing.assert_array_equal(points, [[0, 0], [2, 0], [2, 2], [0, 2]])
    np.testing.assert_array_equal(next_vertex, [1, 2, 3, 0])
    np.testing.assert_array_equal(previous, [3, 0, 1, 2])
    np.testing.assert_array_equal(directions, [[1, 0], [0, 1], [-1, 0], [0, -1]])
    assert convex.all()


def test_segments_listed_out_of_order_still_link_by_their_endpoints():
    square = polygon([(0, 0), (2, 0), (2, 2), (0, 2)])
    points, _, next_vertex, _, convex = structure([square[2], square[0], square[3], square[1]])
    # numbered along the chain from the first listed segment, as RVO2 is given the polygon
    np.testing.assert_array_equal(points, [[2, 2], [0, 2], [0, 0], [2, 0]])
    np.testing.assert_array_equal(next_vertex, [1, 2, 3, 0])
    assert convex.all()


def test_a_lone_segment_is_rvo2s_two_vertex_obstacle():
    points, directions, next_vertex, previous, convex = structure([((1, 1), (4, 5))])
    np.testing.assert_array_equal(points, [[1, 1], [4, 5]])
    np.testing.assert_array_equal(next_vertex, [1, 0])
    np.testing.assert_array_equal(previous, [1, 0])
    np.testing.assert_allclose(directions, [[0.6, 0.8], [-0.6, -0.8]], rtol=0, atol=1e-7)
    assert convex.all()


def test_a_concave_polygon_has_its_reflex_vertex_non_convex():
    # an L: every corner convex except the inner one at (1, 1)
    points, _, next_vertex, _, convex = structure(polygon([(0, 0), (2, 0), (2, 1), (1, 1), (1, 2), (0, 2)]))
    np.testing.assert_array_equal(next_vertex, [1, 2, 3, 4, 5, 0])
    np.testing.assert_array_equal(convex, [True, True, True, False, True, True])


def test_open_chains_become_lone_walls_and_masked_or_empty_segments_are_dropped():
    # two joined segments that do not close: two two-vertex walls; the masked and the zero-length drop out
    segments = [((0, 0), (1, 0)), ((1, 0), (1, 1)), ((5, 5), (6, 6)), ((3, 3), (3, 3))]
    points, _, next_vertex, previous, convex = structure(segments, [True, True, False, True])
    np.testing.assert_array_equal(points, [[0, 0], [1, 0], [1, 0], [1, 1]])
    np.testing.assert_array_equal(next_vertex, [1, 0, 3, 2])
    np.testing.assert_array_equal(previous, [1, 0, 3, 2])
    assert convex.all()


def tree(segments):
    points, directions, next_vertex, previous, convex = structure(segments)
    return kernels.obstacle_tree(points, directions, next_vertex, previous, convex, len(points))


def test_obstacle_tree_holds_every_edge_once():
    points, _, next_vertex, _, _, n, node_vertex, left, right = tree(ROOM)
    assert n > 2 * len(box((0, 0), (1, 1))) + 6, "RVO2's tree cuts the long walls its boxes' lines cross"
    assert sorted(node_vertex[:n]) == list(range(n))
    children = [c for c in np.concatenate([left[:n], right[:n]]) if c >= 0]
    assert sorted(children) == list(range(1, n)), "every node but the root is a child once"


def test_the_tree_cuts_a_crossing_wall_at_the_crossing():
    # the horizontal wall (first, the root) cuts both sides of the vertical one at (1, 0): new convex
    # vertices 4 (on edge 2 -> 3) and 5 (on 3 -> 2), linked in
    points, directions, next_vertex, previous, convex, n, _, _, _ = tree([((0, 0), (2, 0)), ((1, -1), (1, 3))])
    assert n == 6
    np.testing.assert_array_equal(points[4:6], [[1, 0], [1, 0]])
    assert convex[4:6].all()
    np.testing.assert_array_equal(next_vertex[2:6], [4, 5, 3, 2])
    np.testing.assert_array_equal(previous[2:6], [5, 4, 2, 3])
    np.testing.assert_array_equal(directions[4:6], directions[2:4])


def test_vertex_arrays_grow_when_many_cuts_are_needed():
    # ten walls across a circle: each crosses most others' lines, far more cuts than 2S rows hold
    walls = [((4 * math.cos(k), 4 * math.sin(k)), (4 * math.cos(k + 2.5), 4 * math.sin(k + 2.5))) for k in range(10)]
    points, _, next_vertex, _, _, n, _, _, _ = tree(walls)
    assert n > 2 * len(walls) and len(points) >= n
    # each wall's two sides are chains of pieces from one end to the other, every piece on the wall
    for k, ((ax, ay), (bx, by)) in enumerate(walls):
        for start, stop in ((2 * k, 2 * k + 1), (2 * k + 1, 2 * k)):
            v, steps = next_vertex[start], 0
            while v != stop:
                x, y = points[v]
                assert abs((bx - ax) * (y - ay) - (by - ay) * (x - ax)) / math.hypot(bx - ax, by - ay) < 1e-5
                v, steps = next_vertex[v], steps + 1
                assert steps < n


# ---------------------------------------------------------------- by hand


def facing_a_wall(velocity=(1.0, 0.0), wall_x=1.0):
    """One pedestrian (radius 0.3 m, 0.4 m with the safety space) at the origin heading +x at 1 m/s
    toward a goal behind a long wall at x = ``wall_x``; a far robot, ignored."""
    return CrowdState(
        torch.tensor([[[50.0, 50.0], [0.0, 0.0]]]),
        torch.tensor([[[0.0, 0.0], list(velocity)]]),
        torch.tensor([[0.3, 0.3]]),
        torch.ones(1, 2, dtype=torch.bool),
        torch.tensor([[[5.0, 0.0]]]),
        torch.tensor([[1.0]]),
        1,
        0.1,
        torch.tensor([[[[wall_x, -5.0], [wall_x, 5.0]]]]),
        torch.ones(1, 1, dtype=torch.bool),
    )


def test_heading_straight_at_a_wall_keeps_to_the_obstacle_line():
    # The wall's velocity obstacle over tau = 5 s is vx > (1 - 0.4) / 5 = 0.12 m/s: the cut-off line
    # x = 0.12. The preferred (1, 0) projects onto it.
    velocity = ORCA()(facing_a_wall())[0, 0]
    torch.testing.assert_close(velocity, torch.tensor([0.12, 0.0]), atol=1e-6, rtol=0)
    # a shorter horizon permits more speed toward the wall: (1 - 0.4) / 2
    velocity = ORCA(ORCAConfig(time_horizon_obst=2.0))(facing_a_wall())[0, 0]
    torch.testing.assert_close(velocity, torch.tensor([0.3, 0.0]), atol=1e-6, rtol=0)


def test_a_wall_out_of_range_changes_nothing():
    # RVO2's obstacle range: tau_obst * max speed + radius = 5 * 1 + 0.4 = 5.4 m
    far = facing_a_wall(wall_x=5.41)
    torch.testing.assert_close(ORCA()(far)[0, 0], torch.tensor([1.0, 0.0]))
    near = facing_a_wall(wall_x=5.39)
    assert ORCA()(near)[0, 0, 0] < 1.0


def test_walking_at_a_wall_never_enters_it():
    state = facing_a_wall()
    positions, velocities = state.positions.clone(), state.velocities.clone()
    closest = math.inf
    for _ in range(200):
        state.positions, state.velocities = positions, velocities
        v = ORCA()(state)
        positions = torch.cat([positions[:, :1], positions[:, 1:] + 0.1 * v], dim=1)
        velocities = torch.cat([velocities[:, :1], v], dim=1)
        closest = min(closest, 1.0 - float(positions[0, 1, 0]))
    assert 0.4 - 1e-4 <= closest < 0.45, "it comes up to the wall (radius plus safety space) and stops there"


def test_open_space_is_unchanged_by_an_empty_geometry():
    # no segments (None), zero segments and only masked segments: the same velocities, bit for bit
    g = torch.Generator().manual_seed(0)
    crowd = CrowdState(
        torch.rand(4, 12, 2, generator=g) * 6,
        torch.rand(4, 12, 2, generator=g),
        torch.full((4, 12), 0.3),
        torch.ones(4, 12, dtype=torch.bool),
        torch.rand(4, 11, 2, generator=g) * 6,
        torch.rand(4, 11, generator=g) + 0.5,
        1,
        0.1,
    )
    reference = ORCA()(crowd)
    crowd.segments, crowd.segment_mask = torch.zeros(4, 0, 2, 2), torch.zeros(4, 0, dtype=torch.bool)
    assert torch.equal(ORCA()(crowd), reference)
    crowd.segments = torch.tensor(GEOMETRY).expand(4, -1, -1, -1).contiguous()
    crowd.segment_mask = torch.zeros(4, len(GEOMETRY), dtype=torch.bool)
    assert torch.equal(ORCA()(crowd), reference)


# ---------------------------------------------------------------- against RVO2


def random_crowd_with_geometry(seed, geometry, num_worlds=48, num_pedestrians=12, spread=4.0):
    """Random positions around the ``geometry`` (inside it and overlapping it included), velocities
    and goals; every third world without its last segment."""
    g = torch.Generator().manual_seed(seed)
    N = 1 + num_pedestrians
    rand = lambda *shape: torch.rand(*shape, generator=g) * 2 - 1  # noqa: E731
    segments = torch.tensor(geometry).expand(num_worlds, -1, -1, -1).contiguous()
    mask = torch.ones(num_worlds, len(geometry), dtype=torch.bool)
    mask[::3, -1] = False
    return CrowdState(
        rand(num_worlds, N, 2) * spread,
        rand(num_worlds, N, 2) * 1.5,
        torch.full((num_worlds, N), 0.3),
        torch.ones(num_worlds, N, dtype=torch.bool),
        rand(num_worlds, num_pedestrians, 2) * 5.0,
        torch.rand(num_worlds, num_pedestrians, generator=g) + 0.5,
        1,
        0.1,
        segments,
        mask,
    )


@needs_pyrvo
@pytest.mark.parametrize("geometry", [GEOMETRY, ROOM, U_SHAPE], ids=["box_and_wall", "room", "u_shape"])
@pytest.mark.parametrize(
    "config",
    [None, ORCAConfig(time_horizon_obst=2.0, safety_space=0.0), ORCAConfig(time_horizon_obst=8.0, max_neighbors=2)],
    ids=["defaults", "short_horizon", "long_horizon"],
)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_step_matches_rvo2_with_obstacles(geometry, config, seed):
    state = random_crowd_with_geometry(seed, geometry)
    torch.testing.assert_close(ORCA(config)(state), RVO2Reference(config)(state), atol=ATOL, rtol=0)


def crossing_scene():
    """Six pedestrians crossing the box and the wall toward goals behind them, a far robot."""
    starts = [(50, 50), (-4, 0.3), (-4, 3), (4, -0.4), (0, 4.0), (5, 5.5), (-3, -3)]
    goals = [(4, 0.2), (5, 3.2), (-4, 0.2), (4.5, 2.5), (0, 2), (3, 3)]
    return CrowdState(
        torch.tensor([starts], dtype=torch.float32),
        torch.zeros(1, len(starts), 2),
        torch.full((1, len(starts)), 0.3),
        torch.ones(1, len(starts), dtype=torch.bool),
        torch.tensor([goals], dtype=torch.float32),
        torch.tensor([[1.0, 1.2, 1.1, 1.3, 0.9, 1.4]]),
        1,
        0.1,
        torch.tensor([GEOMETRY]),
        torch.ones(1, len(GEOMETRY), dtype=torch.bool),
    )


def free_run(policy, steps):
    """Velocities (T, P, 2) of ``policy`` integrating its own velocities (p += dt v) from the crossing scene,
    and the smallest distance of a pedestrian's centre to a segment (m)."""
    state = crossing_scene()
    history, closest = [], math.inf
    segments = state.segments[0]
    for _ in range(steps):
        v = policy(state)
        history.append(v[0])
        positions = torch.cat([state.positions[:, :1], state.positions[:, 1:] + state.dt * v], dim=1)
        state.positions, state.velocities = positions, torch.cat([state.velocities[:, :1], v], dim=1)
        a, b = segments[:, 0], segments[:, 1]
        p = positions[0, 1:, None]
        t = (((p - a) * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1)).clamp(0, 1)
        closest = min(closest, float((p - (a + t[..., None] * (b - a))).norm(dim=-1).min()))
    return torch.stack(history), closest


@needs_pyrvo
def test_crossing_scene_runs_like_rvo2():
    # each integrates its own velocities: whole runs coincide, and they go around the geometry
    ours, ours_closest = free_run(ORCA(), 300)
    rvo2, rvo2_closest = free_run(RVO2Reference(), 300)
    torch.testing.assert_close(ours, rvo2, atol=ATOL, rtol=0)
    assert ours_closest > 0.3 - 0.01 and rvo2_closest > 0.3 - 0.01, "no centre comes within its radius of a segment"
    assert ours_closest < 0.6, "the pedestrians pass close to the geometry: the obstacle lines matter"


def world_run(policy, scenario, steps=300, num_worlds=4):
    """Pedestrian velocities (T, B, P, 2) and goal arrivals of a ``scenario`` world, robots driving at their goals."""
    world = marl_crowd.make_world(
        num_worlds, seed=3, scenario=scenario, pedestrian_policy=policy, motion_noise=False, max_steps=100_000
    )
    R, history, arrivals = world.num_robots, [], 0
    assert world.num_segments > 0
    for _ in range(steps):
        goals = world.goals[:, R:].clone()
        heading = world.goals[:, :R] - world.positions[:, :R]
        world.step(heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-6))
        arrivals += int((world.goals[:, R:] != goals).any(dim=-1).sum())
        history.append(world.velocities[:, R:].clone())
    return torch.stack(history), arrivals


OFFICE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "maps", "office.yaml")


@needs_pyrvo
@pytest.mark.parametrize(
    "scenario", [f"map[file={OFFICE}]" if name == "map" else name for name in sorted(STATIC_SCENARIOS)]
)
def test_scenario_worlds_run_like_rvo2(scenario):
    # As tests/test_orca.py's open-space worlds: equal to ATOL until two neighbours at exactly the same
    # float32 distance are ordered differently (~1e-9 m/s, in jams at contact distance), then within 1e-3.
    ours, ours_arrivals = world_run("orca", scenario)
    rvo2, rvo2_arrivals = world_run("orca_rvo2", scenario)
    torch.testing.assert_close(ours[:150], rvo2[:150], atol=ATOL, rtol=0)
    torch.testing.assert_close(ours, rvo2, atol=1e-3, rtol=0)
    assert ours_arrivals == rvo2_arrivals


# ---------------------------------------------------------------- world paths and configuration


def world_with_geometry(path):
    world = marl_crowd.make_world(
        2, seed=5, step_path=path, pedestrian_policy="orca", motion_noise=False, max_steps=100_000
    )
    world.reset()
    segments = torch.tensor(GEOMETRY).expand(2, -1, -1, -1).contiguous()
    world.num_segments, world.static_segments = len(GEOMETRY), segments
    world.static_segment_mask = torch.ones(2, len(GEOMETRY), dtype=torch.bool)
    return world


def test_fused_and_batched_steps_see_the_same_obstacles():
    runs = {}
    for path in ("batched", "fused"):
        world, history = world_with_geometry(path), []
        for _ in range(80):
            world.step(torch.zeros(2, world.num_robots, 2))
            history.append(world.velocities.clone())
        assert (world._fused is not None) == (path == "fused")
        runs[path] = torch.stack(history)
    assert torch.equal(runs["batched"], runs["fused"])
    open_space = marl_crowd.make_world(2, seed=5, pedestrian_policy="orca", motion_noise=False, max_steps=100_000)
    open_space.reset()
    for _ in range(80):
        open_space.step(torch.zeros(2, open_space.num_robots, 2))
    assert not torch.equal(open_space.velocities, runs["batched"][-1]), "the geometry changed the run"


def test_torch_backend_refuses_geometry_naming_the_option(monkeypatch):
    with pytest.raises(ValueError, match=r"ORCAConfig.backend='numba'"):
        ORCA(ORCAConfig(backend="torch"))(facing_a_wall())
    # on a device (as "auto" would take torch there) geometry goes to the numba kernel; open space does not
    monkeypatch.setattr(orca_module, "use_torch", lambda backend, device: True)
    torch.testing.assert_close(ORCA()(facing_a_wall())[0, 0], torch.tensor([0.12, 0.0]), atol=1e-6, rtol=0)
    open_space = facing_a_wall()
    open_space.segments = open_space.segment_mask = None
    called = []
    monkeypatch.setattr(ORCA, "_torch", lambda self, state: called.append(state) or state.goals * 0)
    ORCA()(open_space)
    assert called, "open space keeps the torch backend on a device"


@pytest.mark.parametrize("value", [0.0, -1.0])
def test_bad_time_horizon_obst_names_the_field(value):
    with pytest.raises(ValueError, match=r"ORCAConfig.time_horizon_obst must be > 0 seconds"):
        ORCAConfig(time_horizon_obst=value)


def test_time_horizon_obst_is_a_world_option():
    world = marl_crowd.make_world(1, pedestrian_policy="orca", orca_time_horizon_obst=2.5)
    assert world.config.pedestrians.orca.time_horizon_obst == 2.5
    assert ORCAConfig().time_horizon_obst == ORCAConfig().time_horizon == 5.0


def test_one_model_follows_geometry_that_changes_between_calls():
    # the obstacle structure is cached per world; a change of any world's segments or mask rebuilds it
    model, state = ORCA(), random_crowd_with_geometry(0, GEOMETRY, num_worlds=4)
    steps = [(GEOMETRY, None), (ROOM, None), (ROOM, 1), (GEOMETRY, None)]
    for geometry, masked_world in steps:
        state.segments = torch.tensor(geometry).expand(4, -1, -1, -1).contiguous()
        state.segment_mask = torch.ones(4, len(geometry), dtype=torch.bool)
        if masked_world is not None:
            state.segment_mask[masked_world, :4] = False
        assert torch.equal(model(state), ORCA()(state))


# ---------------------------------------------------------------- the ORCA robot


def robot_observations(seed, n=48, k=4, spread=3.0):
    """(n, 8 + 6k) world-frame single-integrator observations: robots around the room's geometry with
    goals across it, observed agents around them (some slots empty)."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.rand(*shape, generator=g) * 2 - 1  # noqa: E731
    layout = ObservationLayout(k, "world", "single_integrator")
    obs = torch.zeros(n, layout.size)
    position = rand(n, 2) * 4
    velocity = rand(n, 2) * 1.5
    obs[:, 0:2], obs[:, 2:4], obs[:, 4:6] = position, rand(n, 2) * 5, velocity
    obs[:, 6] = torch.atan2(velocity[:, 1], velocity[:, 0])
    obs[:, 7] = 0.3
    slots = obs[:, 8:].view(n, k, 6)
    slots[..., 0:2] = position[:, None] + rand(n, k, 2) * spread
    slots[..., 2:4] = rand(n, k, 2) * 1.5
    slots[..., 4] = 0.3
    slots[..., 5] = (torch.rand(n, k, generator=g) < 0.8).float()
    slots *= slots[..., 5:6]
    return obs, layout


def bound_worlds(geometry, rows, robots=1):
    """A stand-in for CrowdWorld batches (what ``bind`` reads): ``rows // robots`` worlds of ``robots`` robots,
    every world with ``geometry``."""
    segments = torch.tensor(geometry, dtype=torch.float32).expand(rows // robots, -1, -1, -1).contiguous()
    return SimpleNamespace(
        static_segments=segments,
        static_segment_mask=torch.ones(segments.shape[:2], dtype=torch.bool),
        num_segments=len(geometry),
        num_worlds=rows // robots,
        num_robots=robots,
    )


def rvo2_robot_velocities(obs, layout, geometry, v_max=1.5, time_horizon_obst=5.0):
    """The robots' new velocities from RVO2 with the obstacles, responsibility 1/2 (RVO2's own line)."""
    parts = split_observation(obs, layout)
    f32 = lambda t: t.detach().to(torch.float32).numpy()  # noqa: E731
    position, velocity = f32(parts.position), f32(parts.velocity)
    preferred = robot_preferred(position, f32(parts.goal), v_max)
    segments, mask = np.asarray(geometry, np.float32), np.ones(len(geometry), bool)
    out = np.empty((len(obs), 2), np.float32)
    k = parts.obstacle_mask.shape[1]
    for i in range(len(obs)):
        sim = orca_rvo2.pyrvo.RVOSimulator()
        sim.set_time_step(0.1)
        for vertices in orca_rvo2.obstacles(segments, mask):
            sim.add_obstacle(vertices)
        sim.process_obstacles()
        radius = float(parts.radius[i]) + 0.1
        robot = sim.add_agent(
            position[i].tolist(), 10.0, k, 5.0, time_horizon_obst, radius, v_max, velocity[i].tolist()
        )
        sim.set_agent_pref_velocity(robot, preferred[i].tolist())
        for j in np.flatnonzero(parts.obstacle_mask[i].numpy()):
            other = f32(parts.obstacle_vel[i, j])
            sim.add_agent(
                f32(parts.obstacle_pos[i, j]).tolist(),
                10.0,
                k,
                5.0,
                5.0,
                float(parts.obstacle_radius[i, j]) + 0.1,
                2.0,
                other.tolist(),
            )
        sim.do_step()
        v = sim.get_agent_velocity(robot)
        out[i] = saturate(np.float32(v.x), np.float32(v.y), np.float32(v_max))
    return torch.from_numpy(out)


def robot_context(k=4, frame="world"):
    return ControllerContext(ObservationLayout(k, frame, "single_integrator"), RobotLimits("single_integrator"))


@needs_pyrvo
@pytest.mark.parametrize("geometry", [GEOMETRY, ROOM], ids=["box_and_wall", "room"])
@pytest.mark.parametrize("time_horizon_obst", [5.0, 2.0])
def test_orca_robot_with_geometry_matches_rvo2(geometry, time_horizon_obst):
    obs, layout = robot_observations(0)
    robot = ORCARobot(robot_context(), responsibility=0.5, time_horizon_obst=time_horizon_obst)
    robot.bind([bound_worlds(geometry, len(obs))])
    ours = robot(obs)
    torch.testing.assert_close(
        ours, rvo2_robot_velocities(obs, layout, geometry, 1.5, time_horizon_obst), atol=ATOL, rtol=0
    )
    unbound = ORCARobot(robot_context(), responsibility=0.5)(obs)
    assert not torch.equal(ours, unbound), "the geometry changed some robots' velocities"


def test_orca_robot_heading_at_a_wall_keeps_to_the_obstacle_line():
    # robot (0.3 m + 0.1 m safety space) at the origin, goal behind a wall at x = 1, nobody in view:
    # over tau_obst = 5 s it may approach at (1 - 0.4) / 5 = 0.12 m/s
    obs, _ = robot_observations(0, n=1)
    obs[:, 0:2], obs[:, 2:4], obs[:, 4:6], obs[:, 8:] = torch.tensor([0.0, 0.0]), torch.tensor([5.0, 0.0]), 0.0, 0.0
    robot = ORCARobot(robot_context())
    torch.testing.assert_close(robot(obs), torch.tensor([[1.5, 0.0]]))  # unbound: no geometry
    robot.bind([bound_worlds([((1.0, -5.0), (1.0, 5.0))], 1)])
    torch.testing.assert_close(robot(obs), torch.tensor([[0.12, 0.0]]), atol=1e-6, rtol=0)


def test_orca_robot_bind_errors_name_the_problem():
    obs, _ = robot_observations(0, n=4)
    robot = ORCARobot(robot_context())
    robot.bind([bound_worlds(GEOMETRY, 2, robots=1)])
    with pytest.raises(ValueError, match="4 observation rows, but the bound worlds have 2 robots"):
        robot(obs)
    with pytest.raises(TypeError, match="CrowdWorld"):
        robot.bind([object()])
    unicycle = ControllerContext(ObservationLayout(4, "robot", "unicycle"), RobotLimits("unicycle"))
    with pytest.raises(ValueError, match="observation_frame='world'"):
        ORCARobot(unicycle).bind([bound_worlds(GEOMETRY, 2)])
    with pytest.raises(ValueError, match="time_horizon_obst must be > 0 seconds"):
        ORCARobot(robot_context(), time_horizon_obst=0.0)


def test_orca_robot_bound_to_open_space_worlds_is_unchanged():
    world = marl_crowd.make_world(3, seed=2, pedestrian_policy="orca", observation_frame="world")
    observations = world.reset()
    free, bound = marl_crowd.make_controller("orca", world), marl_crowd.make_controller("orca", world)
    bind_worlds(bound, [world])
    rows = observations.reshape(-1, observations.shape[-1])
    assert torch.equal(free(rows), bound(rows))
