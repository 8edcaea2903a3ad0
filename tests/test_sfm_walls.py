"""Social Force's wall term (issue 27 item 2): the push of static segments against a hand computation,
its cut-offs, a walk at a wall, its parameters, and open space left exactly as it was."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.fast_step import FusedStep
from marl_crowd.policies.pedestrians import CrowdState, SocialForce, SocialForceConfig
from marl_crowd.policies.pedestrians import sfm as sfm_module
from marl_crowd.policies.segments import box, nearest_segment_distance
from marl_crowd.rules.pedestrian_policy import PEDESTRIAN_POLICY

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


def walk(model: SocialForce, state: CrowdState, steps: int) -> torch.Tensor:
    """Integrate the model alone (no world, no walls rule): x += v dt. Returns each step's distance from
    each pedestrian's centre to the nearest real segment (steps, B, P) m."""
    distances = []
    for _ in range(steps):
        velocities = model(state)
        R = state.num_robots
        state.positions[:, R:] += velocities * state.dt
        state.velocities[:, R:] = velocities
        distances.append(nearest_segment_distance(state.pedestrian_positions, state.segments, state.segment_mask))
    return torch.stack(distances)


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
    distances = walk(SocialForce(), state, 300)
    assert distances.amin().item() > RADIUS - 0.01, distances.amin(dim=0).squeeze(-1)
    # a lone wall is not walked around: those pedestrians stand before it, slowed to a stop across it
    on_wall = torch.tensor([shape is long_wall for _, _, shape in cases])
    assert bool((state.pedestrian_positions[on_wall, 0, 1] < 0).all())
    assert state.velocities[on_wall, 0, 1].abs().amax().item() < 0.05


def walled_world(num_worlds: int, scenario: str = "doorway", steps: int = 20, **options) -> marl_crowd.CrowdWorld:
    """A world of a scenario with geometry, its SFM pedestrians (reacting to the robot) walked ``steps``
    steps with the robot standing still, so that some are near the walls."""
    world = marl_crowd.make_world(
        num_worlds,
        seed=5,
        scenario=scenario,
        num_pedestrians=12,  # the corridor places 16 reliably, not the default 20 (main at 9dd1fd9)
        pedestrians_react_to_robots=True,
        max_steps=100_000,
        **options,
    )
    world.reset()
    for _ in range(steps):
        result = world.step(torch.zeros(num_worlds, world.num_robots, 2))
        if bool(result.world_done.any()):
            world.reset(result.world_done)
    assert world.num_segments > 0
    return world


@pytest.mark.parametrize("scenario", ["doorway", "corridor", "intersection"])
@pytest.mark.parametrize("num_worlds", [1, 4, 64])  # the serial kernel below 64 worlds, the model's call from 64
def test_the_fused_twin_gives_the_models_velocities_bit_for_bit_with_walls(scenario, num_worlds):
    world = walled_world(num_worlds, scenario)
    state = world.crowd_state()
    gaps = nearest_segment_distance(state.pedestrian_positions, state.segments, state.segment_mask)
    assert int((gaps < SocialForceConfig().wall_range).sum()) > 0  # some pedestrians feel the walls
    batched = world.drivers[0].policy(state)
    # the rule's fused twin on the fused step's numpy views of the world's state
    step = SimpleNamespace(state=FusedStep(world).refresh())
    PEDESTRIAN_POLICY.fused(world)(world, step)
    assert torch.equal(torch.from_numpy(step.ped_velocities), batched)
    # and the walls did act: the same state in open space gives other velocities
    state.segments = state.segment_mask = None
    assert not torch.equal(world.drivers[0].policy(state), batched)


def crowd_with_segments(num_worlds: int = 8) -> tuple[CrowdState, SocialForce]:
    world = walled_world(num_worlds, "doorway")
    return world.crowd_state(), world.drivers[0].policy


def test_numba_and_torch_agree_with_walls():
    state, sfm = crowd_with_segments()
    near = nearest_segment_distance(state.pedestrian_positions, state.segments, state.segment_mask) < 3.0
    assert int(near.sum()) > 0
    torch.testing.assert_close(sfm(state), sfm.torch_velocities(state), atol=1e-5, rtol=1e-5)


def test_numba_and_torch_agree_among_scattered_and_masked_walls():
    """The kernel's list of a world's real segments and of those in range keeps the torch version's
    sum: 64 worlds of 12 segments scattered around 10 pedestrians, a third of them masked out."""
    gen = torch.Generator().manual_seed(3)
    B, P, S = 64, 10, 12
    start = (torch.rand(B, S, 2, generator=gen) * 2 - 1) * 4.0
    angle = torch.rand(B, S, generator=gen) * math.pi
    end = start + 2.0 * torch.rand(B, S, 1, generator=gen) * torch.stack((angle.cos(), angle.sin()), dim=-1)
    mask = torch.rand(B, S, generator=gen) > 1 / 3
    state = CrowdState(
        positions=(torch.rand(B, P, 2, generator=gen) * 2 - 1) * 4.0,
        velocities=torch.randn(B, P, 2, generator=gen) * 0.5,
        radii=torch.full((B, P), RADIUS),
        present=torch.ones(B, P, dtype=torch.bool),
        goals=(torch.rand(B, P, 2, generator=gen) * 2 - 1) * 4.0,
        preferred_speeds=torch.full((B, P), 1.5),
        num_robots=0,
        dt=DT,
        segments=torch.stack((start, end), dim=2),
        segment_mask=mask,
    )
    sfm = SocialForce(SocialForceConfig(wall_range=1.5))
    gaps = nearest_segment_distance(state.pedestrian_positions, state.segments, state.segment_mask)
    assert 0 < int((gaps < 1.5).sum()) < B * P  # some pedestrians in range of a wall, some beyond every one
    velocities = sfm(state)
    torch.testing.assert_close(velocities, sfm.torch_velocities(state), atol=1e-5, rtol=1e-5)
    state.segment_mask = torch.ones_like(mask)  # the masked segments would have pushed
    assert not torch.equal(sfm(state), velocities)


def test_the_kernel_gives_the_same_velocities_whatever_its_slices_of_worlds():
    """Each thread's slice of worlds reuses one scratch: a world with fewer real segments after one
    with more must not read the earlier world's (64 worlds, a third of their segments masked)."""
    state, sfm = crowd_with_segments(64)
    gen = torch.Generator().manual_seed(4)
    state.segment_mask = state.segment_mask & (torch.rand(state.segment_mask.shape, generator=gen) > 1 / 3)
    counts = state.segment_mask.sum(1)
    assert bool((counts[1:] < counts[:-1]).any())  # some world has fewer segments than the one before
    arrays = [t.float().contiguous().numpy() for t in (state.positions, state.velocities, state.radii)]
    present = state.present.contiguous().numpy()
    goals, speeds = state.goals.float().contiguous().numpy(), state.preferred_speeds.float().contiguous().numpy()
    segments, mask = sfm.kernel_segments(state.segments, state.segment_mask, state.goals.shape[0])
    c = sfm.config
    outputs = []
    for chunks in (1, 2, 3, 7, 64):
        out = np.empty(state.goals.shape, dtype=np.float32)
        sfm_module._social_force_kernel(
            *arrays,
            present,
            goals,
            speeds,
            segments,
            mask,
            state.num_robots,
            sfm.first_partner(state),
            c.ki,
            c.a,
            c.b,
            c.wall_a,
            c.wall_b,
            c.wall_range,
            state.dt,
            out,
            chunks,
        )
        outputs.append(out)
    for out in outputs[1:]:
        assert np.array_equal(out, outputs[0])
    torch.testing.assert_close(torch.from_numpy(outputs[0]), sfm.torch_velocities(state), atol=1e-5, rtol=1e-5)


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
