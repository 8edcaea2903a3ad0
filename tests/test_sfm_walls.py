"""Social Force's wall term (issue 27 item 2): the push of static segments against a hand computation,
its cut-offs, a walk at a wall, its parameters, and open space left exactly as it was."""

import math

import pytest
import torch

import marl_crowd
from marl_crowd.policies.pedestrians import CrowdState, SocialForce, SocialForceConfig
from marl_crowd.policies.segments import box, nearest_segment_distance

KI, DT, RADIUS = 3.0, 0.1, 0.4
WALL = [((0.0, 0.0), (2.0, 0.0))]  # along the x axis from the origin


def lone_pedestrian(position, segments=None, mask=None, velocity=(0.0, 0.0), goal=(10.0, 0.6), speed=1.0):
    """One world, no robot, one pedestrian of radius 0.4 m; ``segments`` a list of ((ax, ay), (bx, by))."""
    if segments is not None:
        segments = torch.tensor([segments], dtype=torch.float32)
        mask = torch.ones(segments.shape[:2], dtype=torch.bool) if mask is None else torch.tensor([mask])
    return CrowdState(
        positions=torch.tensor([[position]], dtype=torch.float32),
        velocities=torch.tensor([[velocity]], dtype=torch.float32),
        radii=torch.tensor([[RADIUS]]),
        present=torch.ones(1, 1, dtype=torch.bool),
        goals=torch.tensor([[goal]], dtype=torch.float32),
        preferred_speeds=torch.tensor([[speed]]),
        num_robots=0,
        dt=DT,
        segments=segments,
        segment_mask=mask,
    )


def run(model: SocialForce, state: CrowdState, implementation: str) -> torch.Tensor:
    return model(state) if implementation == "numba" else model.torch_velocities(state)


@pytest.mark.parametrize("implementation", ["numba", "torch"])
@pytest.mark.parametrize(
    "position, nearest",
    [((0.5, 0.6), (0.5, 0.0)), ((2.3, 0.4), (2.0, 0.0))],  # an interior point, then the end b
    ids=["interior", "endpoint"],
)
def test_the_wall_push_by_hand(implementation, position, nearest):
    wall_a, wall_b = 5.0, 0.3
    model = SocialForce(SocialForceConfig(ki=KI, wall_a=wall_a, wall_b=wall_b))
    goal = (position[0] + 10.0, position[1])  # straight along +x at 1 m/s
    velocities = run(model, lone_pedestrian(position, WALL, goal=goal), implementation)
    # the velocity-level step by hand: from rest, KI (v_pref - 0) plus A_w exp((r - d) / B_w) n
    ox, oy = position[0] - nearest[0], position[1] - nearest[1]
    d = math.hypot(ox, oy)
    push = wall_a * math.exp((RADIUS - d) / wall_b)
    expected = (DT * (KI * 1.0 + push * ox / d), DT * push * oy / d)
    assert math.hypot(*expected) < 1.0  # below the preferred speed: no clipping in the expectation
    torch.testing.assert_close(velocities, torch.tensor([[expected]]), atol=1e-6, rtol=0)
    without = run(model, lone_pedestrian(position, goal=goal), implementation)
    torch.testing.assert_close(without, torch.tensor([[(DT * KI, 0.0)]]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("implementation", ["numba", "torch"])
def test_masked_and_distant_segments_push_nothing(implementation):
    model = SocialForce(SocialForceConfig(wall_range=1.0))
    position = (0.5, 0.6)
    open_space = run(model, lone_pedestrian(position), implementation)
    masked = lone_pedestrian(position, WALL + [((-1.0, 1.0), (1.0, 1.0))], mask=[False, False])
    assert torch.equal(run(model, masked, implementation), open_space)
    # 1.001 m from the centre: beyond the range; 0.999 m: within it (a push of 8 e^-3)
    beyond = lone_pedestrian(position, [((-1.0, 1.601), (1.0, 1.601))])
    assert torch.equal(run(model, beyond, implementation), open_space)
    within = lone_pedestrian(position, [((-1.0, 1.599), (1.0, 1.599))])
    push = DT * 8.0 * math.exp((RADIUS - 0.999) / 0.2)
    torch.testing.assert_close(run(model, within, implementation) - open_space, torch.tensor([[(0.0, -push)]]))
    # a masked segment beside a real one: only the real one pushes
    mixed = lone_pedestrian(position, WALL + [((-1.0, 1.0), (1.0, 1.0))], mask=[True, False])
    assert torch.equal(run(model, mixed, implementation), run(model, lone_pedestrian(position, WALL), implementation))


def walk(model: SocialForce, state: CrowdState, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Integrate the model alone (no world, no walls rule): x += v dt. Returns each step's distance from
    each pedestrian's centre to the nearest real segment (steps, B, P) m, and the last velocities."""
    distances = []
    for _ in range(steps):
        velocities = model(state)
        R = state.num_robots
        state.positions[:, R:] += velocities * state.dt
        state.velocities[:, R:] = velocities
        distances.append(nearest_segment_distance(state.pedestrian_positions, state.segments, state.segment_mask))
    return torch.stack(distances), velocities


def test_walking_at_walls_stops_short_of_them():
    # worlds: a long lone wall across the way, approached at 0-75 degrees from its normal, a box's face and a
    # box's corner (two segments pushing at once) straight ahead, each at preferred speeds 0.5-1.5 m/s; each
    # pedestrian starts 2 m from the geometry, walking at full speed toward its goal 4 m behind it
    long_wall = [((-20.0, 0.0), (20.0, 0.0))]
    cases = []
    for speed in (0.5, 1.0, 1.5):
        for angle in (0.0, 30.0, 60.0, 75.0):
            cases.append((speed, (-2.0 * math.tan(math.radians(angle)), -2.0), long_wall))
        cases.append((speed, (0.0, -2.0), box((0.0, 1.0), (1.0, 1.0))))
        cases.append((speed, (0.0, -2.0), box((0.0, math.sqrt(2)), (1.0, 1.0), math.pi / 4)))
    B = len(cases)
    starts = torch.tensor([start for _, start, _ in cases])
    direction = -starts / starts.norm(dim=-1, keepdim=True)  # toward the origin, on the geometry
    goals = starts + direction * (starts.norm(dim=-1, keepdim=True) + 4.0)
    speeds = torch.tensor([[speed] for speed, _, _ in cases])
    segments, mask = torch.zeros(B, 4, 2, 2), torch.zeros(B, 4, dtype=torch.bool)
    for w, (_, _, shape) in enumerate(cases):
        segments[w, : len(shape)] = torch.tensor(shape)
        mask[w, : len(shape)] = True
    state = CrowdState(
        positions=starts[:, None].clone(),
        velocities=(direction * speeds)[:, None].clone(),
        radii=torch.full((B, 1), RADIUS),
        present=torch.ones(B, 1, dtype=torch.bool),
        goals=goals[:, None],
        preferred_speeds=speeds,
        num_robots=0,
        dt=DT,
        segments=segments,
        segment_mask=mask,
    )
    start_distance = nearest_segment_distance(starts[:, None], segments, mask)
    assert torch.allclose(start_distance, torch.full_like(start_distance, 2.0))
    distances, _ = walk(SocialForce(), state, 300)
    assert distances.amin().item() > RADIUS - 0.01, distances.amin(dim=0).squeeze(-1)
    # a lone wall is not walked around: those pedestrians stand before it, slowed to a stop across it
    on_wall = torch.tensor([shape is long_wall for _, _, shape in cases])
    assert bool((state.pedestrian_positions[on_wall, 0, 1] < 0).all())
    assert state.velocities[on_wall, 0, 1].abs().amax().item() < 0.05


def walled_world(path: str, num_worlds: int, segments: list, **options) -> marl_crowd.CrowdWorld:
    """A world of scenario ``paper`` given ``segments`` by hand after its reset (no scenario holds
    geometry yet); the walls rule, if the world has one, pushes as it would."""
    world = marl_crowd.make_world(num_worlds, seed=5, step_path=path, max_steps=100_000, **options)
    world.reset()
    world.num_segments = len(segments)
    world.static_segments = torch.tensor([segments] * num_worlds, dtype=torch.float32)
    world.static_segment_mask = torch.ones(num_worlds, len(segments), dtype=torch.bool)
    return world


# a cross of two lone walls through the middle of the paper's arena, and a box near its centre
SEGMENTS = [((-6.0, 0.0), (6.0, 0.0)), ((0.0, -6.0), (0.0, 6.0)), *box((3.0, 3.0), (0.5, 1.0), 0.3)]


@pytest.mark.parametrize("num_worlds", [1, 4, 64])
def test_both_step_paths_agree_bit_for_bit_with_walls(num_worlds):
    trajectories = {}
    for path in ("batched", "fused"):
        world = walled_world(path, num_worlds, SEGMENTS, pedestrians_react_to_robots=True)
        history = []
        for _ in range(40):
            result = world.step(torch.zeros(num_worlds, 1, 2))
            history.append(torch.cat([world.positions, world.velocities], dim=-1).clone())
            if bool(result.world_done.any()):  # a reset would draw the scenario's own (empty) geometry
                break
        assert (world._fused is not None) == (path == "fused")  # each took the path it was given
        trajectories[path] = torch.stack(history)
    assert torch.equal(trajectories["batched"], trajectories["fused"])
    # and the walls did act: the same world in open space walks otherwise
    open_world = marl_crowd.make_world(num_worlds, seed=5, max_steps=100_000, pedestrians_react_to_robots=True)
    open_world.reset()
    open_world.step(torch.zeros(num_worlds, 1, 2))
    assert not torch.equal(open_world.velocities, trajectories["batched"][0, ..., 2:])


def crowd_with_segments(num_worlds: int = 8) -> tuple[CrowdState, SocialForce]:
    world = walled_world("batched", num_worlds, SEGMENTS, num_pedestrians=20, pedestrians_react_to_robots=True)
    for _ in range(5):
        world.step(torch.zeros(num_worlds, 1, 2))
    return world.crowd_state(), world.drivers[0].policy


def test_numba_and_torch_agree_with_walls():
    state, sfm = crowd_with_segments()
    near = nearest_segment_distance(state.pedestrian_positions, state.segments, state.segment_mask) < 3.0
    assert int(near.sum()) > 0
    torch.testing.assert_close(sfm(state), sfm.torch_velocities(state), atol=1e-5, rtol=1e-5)


def test_open_space_and_the_term_switched_off_give_todays_output_exactly():
    state, sfm = crowd_with_segments()
    walls = sfm(state)
    state.segment_mask = torch.zeros_like(state.segment_mask)
    all_masked = sfm(state)
    state.segments = state.segment_mask = None
    open_space = sfm(state), sfm.torch_velocities(state)
    assert not torch.equal(walls, open_space[0])
    assert torch.equal(all_masked, open_space[0])
    off = SocialForce(SocialForceConfig(walls=False), react_to_robots=True)
    walled_state, _ = crowd_with_segments()
    assert torch.equal(off(walled_state), open_space[0])
    assert torch.equal(off.torch_velocities(walled_state), open_space[1])


def test_the_torch_wall_term_has_the_finite_difference_gradient():
    # d v_y / d (the wall's height), through the torch version, against a central difference in float64
    def vertical_velocity(height: torch.Tensor) -> torch.Tensor:
        state = lone_pedestrian((0.5, 0.6), WALL)
        for name in ("positions", "velocities", "radii", "goals", "preferred_speeds"):
            setattr(state, name, getattr(state, name).double())
        ends = torch.tensor([[[[0.0, 0.0], [2.0, 0.0]]]], dtype=torch.float64)
        state.segments = ends + torch.stack([torch.zeros_like(height), height]).expand(1, 1, 2, 2)
        return SocialForce().torch_velocities(state)[0, 0, 1]

    height = torch.tensor(0.1, dtype=torch.float64, requires_grad=True)
    (gradient,) = torch.autograd.grad(vertical_velocity(height), height)
    eps = 1e-6
    with torch.no_grad():
        difference = (vertical_velocity(height + eps) - vertical_velocity(height - eps)) / (2 * eps)
    assert gradient.item() > 0  # a nearer wall pushes harder
    assert gradient.item() == pytest.approx(difference.item(), rel=1e-6)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("wall_a", 0.0, r"SocialForceConfig.wall_a must be > 0, got 0.0"),
        ("wall_b", -0.2, r"SocialForceConfig.wall_b must be > 0, got -0.2"),
        ("wall_range", 0.0, r"SocialForceConfig.wall_range must be > 0, got 0.0"),
        ("walls", "yes", r"SocialForceConfig.walls must be True or False, got 'yes'"),
        ("walls", 1, r"SocialForceConfig.walls must be True or False, got 1"),
    ],
)
def test_bad_wall_parameters_are_refused_by_name(field, value, message):
    with pytest.raises(ValueError, match=message):
        SocialForceConfig(**{field: value})
    flat = f"sfm_{field}"
    with pytest.raises(ValueError, match=rf"^{flat}\b"):
        marl_crowd.world_config(**{flat: value})


def test_the_wall_parameters_are_world_options():
    config = marl_crowd.world_config(sfm_wall_a=4.0, sfm_wall_b=0.3, sfm_wall_range=2.0, sfm_walls=False)
    sfm = config.pedestrians.sfm
    assert (sfm.wall_a, sfm.wall_b, sfm.wall_range, sfm.walls) == (4.0, 0.3, 2.0, False)
    with pytest.raises(ValueError, match=r"^sfm_wall_range\b.*finite"):
        marl_crowd.world_config(sfm_wall_range=float("inf"))
