"""Robots perceive the static geometry and the safety layers keep clear of it (issue 27, items 3-4):
the observation's nearest segment points and range scan against hand-computed scenes, the static
barrier rows against finite differences of h along the dynamics, the QP's gradient in an observed
point against finite differences, the rows wired into every layer, and a CBF-QP robot that stops
short of a wall."""

import dataclasses
import math

import numpy as np
import pytest
import torch

from marl_crowd import make_world
from marl_crowd.config import ObservationConfig
from marl_crowd.controllers import make_controller
from marl_crowd.fast_step import unsupported
from marl_crowd.policies.observation import ObservationLayout, robot_observations, split_observation
from marl_crowd.policies.obstacle_motion import filter_observation
from marl_crowd.policies.segments import box, nearest_segment_distance, segment_distances
from marl_crowd.safety import CVaRBarrierFilter, static_barrier_rows
from marl_crowd.safety.barrier import control_point
from marl_crowd.safety.filter import FilterConfig, static_clearance
from marl_crowd.safety.gmm import constant_velocity_gmm

F64 = torch.float64


def segments_of(*chains, dtype=torch.float32):
    """(1, S, 2, 2) segments and (1, S) mask from lists of ((ax, ay), (bx, by))."""
    flat = [segment for chain in chains for segment in chain]
    return torch.tensor([flat], dtype=dtype), torch.ones(1, len(flat), dtype=torch.bool)


def observe(position, heading=0.0, frame="world", k_s=4, beams=0, segments=None, mask=None, sensing=20.0):
    """The observation (D,) of one robot at ``position`` with one far-away pedestrian."""
    positions = torch.tensor([[position, (50.0, 50.0)]], dtype=torch.float32)
    layout = ObservationLayout(1, frame, "single_integrator", num_segment_points=k_s, scan_beams=beams)
    obs = robot_observations(
        positions,
        torch.zeros(1, 2, 2),
        torch.tensor([[heading, 0.0]]),
        torch.full((1, 2), 0.3),
        torch.tensor([[(5.0, 0.0), (50.0, 50.0)]]),
        torch.ones(1, 2, dtype=torch.bool),
        1,
        layout,
        sensing,
        segments,
        mask,
    )
    return obs[0, 0], layout


# -- the observation ----------------------------------------------------------------------------


def test_nearest_points_of_a_box_by_hand():
    # box [-1, 1]^2, counter-clockwise: bottom, right, top, left; a wall segment far away
    box_segments = box((0.0, 0.0), (1.0, 1.0))
    far_wall = [((30.0, -5.0), (30.0, 5.0))]
    segments, mask = segments_of(box_segments, far_wall)
    obs, layout = observe((2.0, 0.5), k_s=6, segments=segments, mask=mask)
    parts = split_observation(obs[None], layout)
    # right side (1, 0.5) at 1; top's nearest is its start corner (1, 1) at sqrt(1.25); bottom's
    # its end corner (1, -1) at sqrt(3.25); left (-1, 0.5) at 3; the far wall beyond 20 m: empty
    expected = torch.tensor([(1.0, 0.5), (1.0, 1.0), (1.0, -1.0), (-1.0, 0.5), (0.0, 0.0), (0.0, 0.0)])
    torch.testing.assert_close(parts.segment_points[0], expected, rtol=0, atol=1e-6)
    assert parts.segment_mask[0].tolist() == [True, True, True, True, False, False]
    # the layout's slots: after the robot part and the one obstacle slot, [x, y, mask] each
    assert layout.size == 8 + 6 + 3 * 6
    torch.testing.assert_close(obs[14:17], torch.tensor([1.0, 0.5, 1.0]))


def test_a_corner_nearest_to_two_segments_fills_two_slots_in_segment_order():
    segments, mask = segments_of(box((0.0, 0.0), (1.0, 1.0)))
    obs, layout = observe((3.0, 3.0), k_s=3, segments=segments, mask=mask)
    parts = split_observation(obs[None], layout)
    # right (index 1) and top (index 2) both end/start at (1, 1): equally near, kept in segment order
    torch.testing.assert_close(parts.segment_points[0, :2], torch.tensor([(1.0, 1.0), (1.0, 1.0)]))
    assert parts.segment_mask[0].tolist() == [True, True, True]
    # then the nearer of bottom's (1, -1) and left's (-1, 1): equal again, bottom (index 0) first
    torch.testing.assert_close(parts.segment_points[0, 2], torch.tensor([1.0, -1.0]))


def test_sensing_radius_masked_and_fewer_segments_than_slots():
    segments, mask = segments_of([((0.0, 2.0), (0.0, 4.0))], [((0.0, -6.0), (0.0, 6.0))])
    mask[0, 1] = False  # a padding segment of the batch is never seen
    obs, layout = observe((1.0, 0.0), k_s=3, segments=segments, mask=mask, sensing=2.5)
    parts = split_observation(obs[None], layout)
    assert parts.segment_mask[0].tolist() == [True, False, False]  # (0, 2) at sqrt(5) < 2.5
    torch.testing.assert_close(parts.segment_points[0, 0], torch.tensor([0.0, 2.0]))
    assert torch.all(parts.segment_points[0, 1:] == 0)
    obs, layout = observe((1.0, 0.0), k_s=3, segments=segments, mask=mask, sensing=2.0)
    assert not split_observation(obs[None], layout).segment_mask.any()


def test_robot_frame_rotates_the_points_and_turns_the_beams():
    segments, mask = segments_of([((2.0, -5.0), (2.0, 5.0))])  # a wall at x = 2
    obs, layout = observe((1.0, 0.0), heading=math.pi / 2, frame="robot", k_s=1, beams=4, segments=segments, mask=mask)
    parts = split_observation(obs[None], layout)
    # (2, 0) is 1 m along world x, i.e. to the robot's right when it faces +y: (0, -1) in its frame
    torch.testing.assert_close(parts.segment_points[0, 0], torch.tensor([0.0, -1.0]), rtol=0, atol=1e-6)
    # beams ahead (+y), left (-x), behind (-y), right (+x): only the right one meets the wall, at 1 m
    torch.testing.assert_close(parts.scan[0], torch.tensor([20.0, 20.0, 20.0, 1.0]), rtol=0, atol=1e-5)


def test_range_scan_by_hand():
    segments, mask = segments_of(box((0.0, 0.0), (1.0, 1.0)))
    obs, layout = observe((3.0, 0.0), k_s=0, beams=8, segments=segments, mask=mask, sensing=10.0)
    scan = split_observation(obs[None], layout).scan[0]
    # beams every 45 deg from world +x; the box's right face x = 1 is 2 m away along -x (beam 4);
    # at 135 / 225 deg the ray reaches x = 1 at y = +-2: past the box, so it meets nothing
    expected = torch.full((8,), 10.0)
    expected[4] = 2.0
    torch.testing.assert_close(scan, expected, rtol=0, atol=1e-5)
    # from inside the box every beam meets a face: at 1 m straight, sqrt(2) m to the corners
    obs, layout = observe((0.0, 0.0), k_s=0, beams=8, segments=segments, mask=mask, sensing=10.0)
    scan = split_observation(obs[None], layout).scan[0]
    straight, diagonal = torch.tensor(1.0), torch.tensor(math.sqrt(2.0))
    torch.testing.assert_close(scan, torch.stack([straight, diagonal] * 4), rtol=0, atol=1e-5)


def test_without_segment_points_the_observation_is_todays():
    segments, mask = segments_of(box((0.0, 0.0), (1.0, 1.0)))
    today, layout = observe((2.0, 0.5), k_s=0)
    assert layout == ObservationLayout(1, "world", "single_integrator") and today.shape == (14,)
    with_geometry, _ = observe((2.0, 0.5), k_s=0, segments=segments, mask=mask)
    assert torch.equal(today, with_geometry)
    extended, _ = observe((2.0, 0.5), k_s=2, beams=3, segments=segments, mask=mask)
    assert torch.equal(extended[:14], today)  # the new blocks come after the paper's


def test_a_look_ahead_origin_orders_and_places_the_points_from_the_control_point():
    # walls at x = 0.9 and x = -0.8; a robot at the origin facing +x with l = 0.2: from the centre the
    # left wall is nearer (0.8 < 0.9), from the look-ahead point (0.2, 0) the right one (0.7 < 1.0)
    segments, mask = segments_of([((0.9, -5.0), (0.9, 5.0))], [((-0.8, -5.0), (-0.8, 5.0))])
    args = (torch.zeros(1, 1, 2), torch.zeros(1, 1), torch.full((1, 1), 0.3), torch.ones(1, 1, 2))
    present = torch.ones(1, 1, dtype=torch.bool)

    def points(lookahead, heading, frame="world"):
        layout = ObservationLayout(1, frame, "unicycle", num_segment_points=2, segment_lookahead=lookahead)
        positions, velocities, radii, goals = torch.zeros(1, 1, 2), *args[:1], *args[2:]
        obs = robot_observations(
            positions, velocities, torch.tensor([[heading]]), radii, goals, present, 1, layout, 20.0, segments, mask
        )
        return split_observation(obs[:, 0], layout).segment_points[0]

    torch.testing.assert_close(points(0.0, 0.0), torch.tensor([(-0.8, 0.0), (0.9, 0.0)]))
    torch.testing.assert_close(points(0.2, 0.0), torch.tensor([(0.9, 0.0), (-0.8, 0.0)]))
    # facing 45 deg: the look-ahead point (0.1414, 0.1414); the points nearest it lie at its height
    side = 0.2 / math.sqrt(2.0)
    torch.testing.assert_close(points(0.2, math.pi / 4), torch.tensor([(0.9, side), (-0.8, side)]))
    # in the robot frame they are still relative to the centre: (0.9, side) turned by -45 deg
    c = math.cos(-math.pi / 4)
    expected = torch.tensor([(c * 0.9 + c * side, -c * 0.9 + c * side)])
    torch.testing.assert_close(points(0.2, math.pi / 4, frame="robot")[:1], expected)


def test_a_unicycle_world_observes_from_its_look_ahead_point_and_its_twin_agrees():
    """The world sets ``segment_lookahead`` to the unicycle's l (only with segment points); the fused
    observation rule equals the torch writer over a random drive through a room."""
    from marl_crowd import CrowdWorld, world_config

    for model, expected in (("unicycle", 0.2), ("single_integrator", 0.0)):
        assert make_world(1, robot_model=model, num_segment_points=2).layout.segment_lookahead == expected
    assert make_world(1, robot_model="unicycle").layout.segment_lookahead == 0.0  # the paper's layout
    for frame in ("world", "robot"):
        cfg = world_config(
            scenario="room[boxes=3,pillars=2]",
            robot_model="unicycle",
            num_pedestrians=6,
            num_segment_points=4,
            observation_frame=frame,
            lookahead=0.35,
        )
        worlds = [CrowdWorld(3, world_config(cfg, step_path=path), seed=2) for path in ("batched", "fused")]
        gen, seen = torch.Generator().manual_seed(1), 0
        for _ in range(60):
            actions = torch.rand(3, 1, 2, generator=gen) * torch.tensor([1.0, 2.0]) - torch.tensor([0.0, 1.0])
            first, second = (world.step(actions) for world in worlds)
            assert torch.equal(first.observations, second.observations), frame
            seen += int(split_observation(first.observations[:, 0], worlds[0].layout).segment_mask.sum())
            if first.world_done.any():
                for world in worlds:
                    world.reset(first.world_done)
        assert worlds[1]._fused is not None and seen > 0


def test_a_filter_refuses_segment_points_taken_from_another_point():
    # a unicycle layout whose points are nearest the centre: the static rows would be wrong
    from marl_crowd.policies.robot_models import RobotLimits
    from marl_crowd.policies.robots import ControllerContext
    from marl_crowd.policies.robots.registry import build_controller

    layout = ObservationLayout(2, "world", "unicycle", num_segment_points=2, segment_lookahead=0.0)
    with pytest.raises(ValueError, match="segment_lookahead=0.0 m"):
        build_controller("cbf_qp", ControllerContext(layout, RobotLimits("unicycle", lookahead=0.2)))
    layout = ObservationLayout(2, "world", "single_integrator", num_segment_points=2, segment_lookahead=0.2)
    with pytest.raises(ValueError, match="point 0.0 m ahead"):
        build_controller("cvar_bf_qp", ControllerContext(layout, RobotLimits("single_integrator")))
    for bad in (-0.1, math.nan, math.inf, True, "0.2"):
        with pytest.raises(ValueError, match="segment_lookahead must be a finite number"):
            ObservationLayout(1, "world", "unicycle", segment_lookahead=bad)


def test_world_observation_unchanged_and_extended():
    world = make_world(3, seed=4, num_pedestrians=5, num_obstacles=2)
    extended = make_world(3, seed=4, num_pedestrians=5, num_obstacles=2, num_segment_points=3, scan_beams=5)
    base, more = world.observations(), extended.observations()
    assert base.shape[-1] == 8 + 12 and more.shape[-1] == 8 + 12 + 9 + 5
    assert torch.equal(base, more[..., :20])
    assert not more[..., 20:29].any()  # open space: no points
    assert torch.all(more[..., 29:] == extended.config.observation.sensing_radius)
    # hand-set geometry reaches the observation: the nearest point of a wall through the robot's x
    x = float(extended.positions[0, 0, 0])
    wall = torch.tensor([[((x, -100.0), (x, 100.0))]]).expand(3, 1, 2, 2).clone()
    extended.static_segments, extended.static_segment_mask = wall, torch.ones(3, 1, dtype=torch.bool)
    parts = split_observation(extended.observations()[0], extended.layout)
    assert parts.segment_mask[0].tolist() == [True, False, False]
    torch.testing.assert_close(parts.segment_points[0, 0], extended.positions[0, 0], rtol=0, atol=1e-5)


def random_geometry_world(frame, seed, step_path="batched", num_worlds=4):
    """Robots near random segments and a box (exact ties: corners, beams parallel to its sides), some
    segments masked, robots at random positions and headings, one exactly on a box diagonal."""
    world = make_world(
        num_worlds,
        seed=seed,
        num_robots=2,
        num_pedestrians=3,
        num_obstacles=2,
        num_segment_points=5,
        scan_beams=16,
        observation_frame=frame,
        sensing_radius=4.0,
        step_path=step_path,
    )
    gen = torch.Generator().manual_seed(seed)
    B = world.num_worlds
    random_segments = 4.0 * torch.rand(B, 8, 2, 2, generator=gen) - 2.0
    square = torch.tensor(box((0.5, -0.5), (0.75, 0.75)), dtype=torch.float32).expand(B, 4, 2, 2)
    world.static_segments = torch.cat([random_segments, square], dim=1).contiguous()
    world.static_segment_mask = torch.rand(B, 12, generator=gen) < 0.8
    positions = 5.0 * torch.rand(B, world.num_agents, 2, generator=gen) - 2.5
    positions[0, 0] = torch.tensor([2.0, 1.0])  # on the box's diagonal: its corner (1.25, 0.25) twice
    world.set_state(positions=positions, headings=2 * math.pi * torch.rand(B, world.num_agents, generator=gen))
    return world


@pytest.mark.parametrize("frame", ["world", "robot"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_twin_writes_the_geometry_observation_bit_for_bit(frame, seed):
    from marl_crowd.fast_step import FusedStep
    from marl_crowd.rules.observations import OBSERVATIONS
    from marl_crowd.rules.rule import Step

    world = random_geometry_world(frame, seed)
    assert unsupported(world) is None
    step = Step(torch.zeros(world.num_worlds, world.num_robots, 2))
    step.state = FusedStep(world).refresh()
    OBSERVATIONS.fused(world)(world, step)
    expected = world.observations()
    assert split_observation(expected[0], world.layout).segment_mask.any()
    assert torch.equal(torch.from_numpy(step.observations), expected)


def test_fused_and_batched_steps_observe_the_geometry_alike():
    worlds = [random_geometry_world("robot", 5, step_path=path, num_worlds=2) for path in ("batched", "fused")]
    gen = torch.Generator().manual_seed(9)
    for _ in range(20):
        actions = 3.0 * torch.rand(2, 2, 2, generator=gen) - 1.5
        batched, fused = (world.step(actions).observations for world in worlds)
        assert torch.equal(batched, fused)
    assert worlds[1]._fused is not None  # it did take the fused path


@pytest.mark.parametrize("name", ["num_segment_points", "scan_beams"])
@pytest.mark.parametrize("value", [-1, 1.5, True, "2"])
def test_bad_option_values_name_the_option(name, value):
    with pytest.raises(ValueError, match=f"observation.{name}"):
        ObservationConfig(**{name: value})
    with pytest.raises(ValueError, match=name):
        ObservationLayout(1, "world", "single_integrator", **{name: value})
    with pytest.raises(ValueError, match=name):
        make_world(1, **{name: value})


def test_bad_static_margin_names_it():
    with pytest.raises(ValueError, match="static_margin"):
        FilterConfig(static_margin=-0.1)
    world = make_world(1, num_pedestrians=2, num_segment_points=2)
    with pytest.raises(ValueError, match="static_margin"):
        make_controller("cbf_qp", world, static_margin=-1.0)


# -- the barrier rows ---------------------------------------------------------------------------


def unicycle_state_derivative(state, u):
    return torch.stack([u[:, 0] * state[:, 2].cos(), u[:, 0] * state[:, 2].sin(), u[:, 1]], -1)


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_static_rows_are_the_barrier_condition_by_finite_differences(model):
    gen = torch.Generator().manual_seed(0)
    B, K = 7, 3
    state = torch.randn(B, 3, generator=gen, dtype=F64)
    points = state[:, None, :2] + 2.0 * torch.randn(B, K, 2, generator=gen, dtype=F64)
    mask = torch.rand(B, K, generator=gen) < 0.7
    u = torch.randn(B, 2, generator=gen, dtype=F64)
    radius, margin, alpha, lookahead = 0.3, 0.05, 1.7, 0.2

    def h(x):
        p, _ = control_point(x, model, lookahead)
        return (p[:, None] - points).square().sum(-1) - (radius + margin) ** 2

    point, g = control_point(state, model, lookahead)
    G, offset = static_barrier_rows(point, g, points, mask, robot_radius=radius, margin=margin, alpha=alpha)
    xdot = torch.cat([u, torch.zeros(B, 1, dtype=F64)], -1) if model == "single_integrator" else None
    if xdot is None:
        xdot = unicycle_state_derivative(state, u)
    eps = 1e-6
    dh = (h(state + eps * xdot) - h(state - eps * xdot)) / (2 * eps)
    # the row G u <= h is -dh/dt <= alpha h
    torch.testing.assert_close(torch.where(mask, -(G @ u[:, :, None])[..., 0], 0.0), torch.where(mask, dh, 0.0))
    torch.testing.assert_close(offset, torch.where(mask, alpha * h(state), 1.0))
    assert torch.all(G[~mask] == 0)


@pytest.mark.parametrize("position", [(0.4, 1.3), (2.5, 0.8)])  # beside the segment, beyond its end
def test_fixed_nearest_point_gives_the_true_distance_derivative(position):
    # single integrator: with q the nearest point, the row is the CBF condition of d(p)^2 itself
    segments, mask = segments_of([((-1.0, 0.0), (2.0, 0.0))], dtype=F64)
    p = torch.tensor([[position]], dtype=F64)
    _, nearest = segment_distances(p, segments, mask)
    q = nearest[:, 0]  # (1, 1, 2)
    state = torch.tensor([[*position, 0.0]], dtype=F64)
    point, g = control_point(state, "single_integrator")
    G, offset = static_barrier_rows(point, g, q, torch.ones(1, 1, dtype=torch.bool), robot_radius=0.3, alpha=2.0)
    for u in ([1.0, 0.0], [0.3, -0.9], [-0.5, 0.5]):
        u = torch.tensor(u, dtype=F64)
        eps = 1e-6
        d2 = [nearest_segment_distance(p + s * eps * u, segments, mask).square() for s in (1, -1)]
        torch.testing.assert_close(-(G[0, 0] @ u), ((d2[0] - d2[1]) / (2 * eps))[0, 0], rtol=1e-6, atol=1e-8)
    d = nearest_segment_distance(p, segments, mask)[0, 0]
    torch.testing.assert_close(offset[0, 0], 2.0 * (d * d - 0.09))


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_qp_gradient_in_the_observed_point_matches_finite_differences(model):
    # a robot heading for a point 0.6 m ahead: the static row is active, u_safe depends on q
    layer = CVaRBarrierFilter(FilterConfig(robot_model=model, risk="deterministic", solver="active_set"))
    state = torch.tensor([[0.0, 0.0, 0.1], [0.2, -0.1, -0.3]], dtype=F64)
    obstacle = torch.zeros(2, 1, 2, dtype=F64)
    empty = torch.zeros(2, 1, dtype=torch.bool)
    gmm = constant_velocity_gmm(torch.zeros(2, 1, 2, dtype=F64))
    u_nom = torch.tensor([[1.2, 0.1], [1.0, -0.2]], dtype=F64)
    q0 = torch.tensor([[[0.7, 0.05]], [[0.9, -0.3]]], dtype=F64)
    static_mask = torch.ones(2, 1, dtype=torch.bool)

    def solve(q):
        u, info = layer(
            state, obstacle, torch.zeros(2, 1, dtype=F64), empty, gmm, u_nom, None, None, None, q, static_mask
        )
        return u, info

    q = q0.clone().requires_grad_(True)
    u, info = solve(q)
    assert not info.qp.infeasible.any()
    assert info.hard_rows == info.always_hard_rows + 1  # the static row joins the input set's
    G, h = info.G[:, info.hard_rows - 1], info.h[:, info.hard_rows - 1]
    torch.testing.assert_close((G * u).sum(-1), h)  # the static row is the active one
    for out in range(2):
        (grad,) = torch.autograd.grad(u[:, out].sum(), q, retain_graph=True)
        eps = 1e-6
        for coordinate in range(2):
            shift = torch.zeros_like(q0)
            shift[:, 0, coordinate] = eps
            numeric = (solve(q0 + shift)[0][:, out] - solve(q0 - shift)[0][:, out]) / (2 * eps)
            torch.testing.assert_close(grad[:, 0, coordinate], numeric, rtol=1e-5, atol=1e-7)


def test_filter_appends_one_row_per_static_point_and_keeps_clear():
    layer = CVaRBarrierFilter(FilterConfig(risk="cvar", static_margin=0.0))
    state = torch.zeros(1, 3)
    obstacle, radius = torch.tensor([[[3.0, 3.0]]]), torch.full((1, 1), 0.4)
    gmm = constant_velocity_gmm(torch.zeros(1, 1, 2))
    u_nom = torch.tensor([[1.5, 0.0]])
    beta = torch.full((1, 1), 0.1)
    points, mask = torch.tensor([[[0.5, 0.0], [9.0, 9.0]]]), torch.tensor([[True, False]])
    plain, plain_info = layer(state, obstacle, radius, torch.ones(1, 1, dtype=torch.bool), gmm, u_nom, beta)
    u, info = layer(
        state, obstacle, radius, torch.ones(1, 1, dtype=torch.bool), gmm, u_nom, beta, None, None, points, mask
    )
    assert info.G.shape[1] == plain_info.G.shape[1] + 2
    # the static rows follow the input polygon's, hard with them
    assert (info.always_hard_rows, info.hard_rows) == (plain_info.hard_rows, plain_info.hard_rows + 2)
    masked = info.hard_rows - 1
    assert torch.equal(info.G[:, masked], torch.zeros(1, 2)) and float(info.h[0, masked]) == 1.0  # the masked point
    # h = 0.25 - 0.09 = 0.16, row 2 (p - q) u >= -alpha h: u_x <= 2 * 0.16 / 1 = 0.32
    torch.testing.assert_close(u[0, 0], torch.tensor(0.32), rtol=1e-5, atol=1e-6)
    assert float(plain[0, 0]) > 1.0


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_a_pedestrian_pushing_towards_a_wall_relaxes_its_row_not_the_walls(model):
    # a wall point 0.45 m ahead (+x; l more for the unicycle) and a pedestrian closing in from
    # behind at 1.5 m/s: its row asks for u_x >= ~1.25, the wall's for u_x <= ~0.12. The wall row
    # stays hard; the pedestrian's gives way (the relaxation), and the answer is the numpy twin's
    # (an independent enumeration).
    from marl_crowd.safety import deploy

    cfg = FilterConfig(robot_model=model, risk="deterministic", solver="active_set")
    layer = CVaRBarrierFilter(cfg)
    state = torch.tensor([[0.0, 0.0, 0.0]], dtype=F64)
    obstacle, radius = torch.tensor([[[-0.9, 0.0]]], dtype=F64), torch.full((1, 1), 0.3, dtype=F64)
    gmm = constant_velocity_gmm(torch.tensor([[[1.5, 0.0]]], dtype=F64))
    u_nom = torch.tensor([[0.5, 0.0]], dtype=F64)
    ahead = 0.45 + (cfg.lookahead if model == "unicycle" else 0.0)  # the unicycle's rows keep l more
    points, mask = torch.tensor([[[ahead, 0.0]]], dtype=F64), torch.ones(1, 1, dtype=torch.bool)
    observed = torch.ones(1, 1, dtype=torch.bool)
    u, info = layer(state, obstacle, radius, observed, gmm, u_nom, None, None, None, points, mask)
    assert bool(info.qp.infeasible[0])
    point, g = control_point(state, model, cfg.lookahead)
    G_s, h_s = static_barrier_rows(point, g, points, mask, margin=static_clearance(cfg))
    assert float((G_s[0] @ u[0] - h_s[0]).max()) <= 1e-9  # the wall holds
    barrier = info.G[:, info.hard_rows :], info.h[:, info.hard_rows :]
    assert float((barrier[0][0] @ u[0] - barrier[1][0]).max()) > 0.5  # the pedestrian's row gave way
    G_in, h_in = deploy.input_set_rows(dataclasses.asdict(cfg), 1)
    reference, relaxed = deploy.solve_qp(
        u_nom.numpy(), barrier[0].numpy(), barrier[1].numpy(), G_in, h_in, G_s.numpy(), h_s.numpy()
    )
    assert relaxed.all()
    np.testing.assert_allclose(u.numpy(), reference, atol=1e-9)


# -- the controllers and actors -----------------------------------------------------------------


def wall_world(model, k_s=4, **options):
    """A robot at the origin whose goal lies behind a wall at x = 1.5 (a lone two-sided segment)
    and a box beside its path; no pedestrians in reach."""
    world = make_world(
        1, seed=0, num_pedestrians=1, robot_model=model, num_segment_points=k_s, max_steps=400, **options
    )
    wall = [((1.5, -4.0), (1.5, 4.0))]
    segments, mask = segments_of(wall, box((0.8, 1.2), (0.3, 0.3)))
    world.static_segments, world.static_segment_mask = segments, mask
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [-40.0, -40.0]]]),
        goals=torch.tensor([[[4.0, 0.3], [-40.0, -40.0]]]),
        velocities=torch.zeros(1, 2, 2),
        headings=torch.zeros(1, 2),
    )
    return world


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_cbf_qp_robot_driven_at_a_wall_stops_before_it(model):
    world = wall_world(model)
    controller = make_controller("cbf_qp", world)
    # the unicycle's rows hold its look-ahead point l further off, which keeps its centre R + margin away
    margin = FilterConfig().static_margin + (world.config.robot.lookahead if model == "unicycle" else 0.0)
    robot_radius = world.config.robot.radius
    closest, obs = math.inf, world.observations()
    for _ in range(150):
        obs = world.step(controller(obs[:, 0]).unsqueeze(1)).observations
        distance = nearest_segment_distance(world.positions[:, :1], world.static_segments, world.static_segment_mask)
        closest = min(closest, float(distance))
    assert robot_radius < closest < robot_radius + margin + 0.25  # clear of the wall, and it drove up to it


@pytest.mark.parametrize("clearance", ["look-ahead added", "margin only"])
def test_a_unicycle_backing_into_a_wall_keeps_its_disc_off(clearance, monkeypatch):
    # facing away from the wall and reversing towards it (with random turns): the rows hold the
    # look-ahead point, l in front of the centre, so the centre leads; only with l added to their
    # radius is the centre held R + margin off too. Without it the disc runs into the wall.
    from marl_crowd.safety import filter as safety_filter

    if clearance == "margin only":
        monkeypatch.setattr(safety_filter, "static_clearance", lambda config: config.static_margin)
    world = wall_world("unicycle")
    world.set_state(positions=torch.tensor([[[0.5, 0.0], [-40.0, -40.0]]]), headings=torch.tensor([[math.pi, 0.0]]))
    cfg = FilterConfig(robot_model="unicycle", risk="deterministic", solver="active_set")
    layer, gen = CVaRBarrierFilter(cfg), torch.Generator().manual_seed(0)
    radius, closest = world.config.robot.radius, math.inf
    for _ in range(60):
        parts = split_observation(world.observations()[:, 0], world.layout)
        u_nom = torch.stack([torch.tensor([-1.0]), 0.3 * (2 * torch.rand(1, generator=gen) - 1)], -1)
        gmm = constant_velocity_gmm(parts.obstacle_vel)
        u, _ = filter_observation(layer, parts, gmm, u_nom)
        world.step(u.unsqueeze(1))
        distance = nearest_segment_distance(world.positions[:, :1], world.static_segments, world.static_segment_mask)
        closest = min(closest, float(distance))
    if clearance == "look-ahead added":
        assert radius + cfg.static_margin - 1e-3 <= closest < radius + 0.1  # it backed up to the wall, clear
    else:
        assert closest < radius  # the disc reached the wall (the walls rule pushed it back out)


@pytest.mark.parametrize("origin", ["look-ahead point", "centre"])
def test_a_unicycle_driving_obliquely_at_a_wall_keeps_its_disc_off(origin, monkeypatch):
    # heading -1 rad towards a goal behind the wall: the rows hold the distance from the look-ahead
    # point to a wall point q fixed in the step. With q nearest that point the row is the distance's
    # exact derivative (envelope theorem); with q nearest the centre it counts clearance the
    # control point does not gain as it slides along the wall, and the disc reaches the wall.
    world = wall_world("unicycle")
    if origin == "centre":
        monkeypatch.setattr(ObservationLayout, "check_segment_origin", lambda *args: None)
        world.layout = dataclasses.replace(world.layout, segment_lookahead=0.0)
    world.set_state(headings=torch.tensor([[-1.0, 0.0]]), goals=torch.tensor([[(4.0, -5.0), (-40.0, -40.0)]]))
    controller = make_controller("cbf_qp", world)
    radius, closest, obs = world.config.robot.radius, math.inf, world.observations()
    for _ in range(150):
        obs = world.step(controller(obs[:, 0]).unsqueeze(1)).observations
        distance = nearest_segment_distance(world.positions[:, :1], world.static_segments, world.static_segment_mask)
        closest = min(closest, float(distance))
    if origin == "look-ahead point":
        assert radius + FilterConfig().static_margin - 1e-3 <= closest < radius + 0.3  # up to the wall, clear
    else:
        assert closest < radius


def rows_hold(G, h, u, tol=1e-5):
    return bool(((G * u[:, None]).sum(-1) <= h + tol).all())


@pytest.mark.parametrize(
    ("name", "options"),
    [("cbf_qp", {}), ("cvar_bf_qp", {}), ("adaptive_cvar_bf", {}), ("cvar_bf_qp", {"nominal": "p_control"})],
)
def test_every_filter_controller_respects_the_static_rows(name, options):
    world = wall_world("single_integrator", k_s=3)
    world.set_state(positions=torch.tensor([[[1.0, 0.0], [-40.0, -40.0]]]))
    obs = world.observations()[:, 0]
    u = make_controller(name, world, **options)(obs)
    parts = split_observation(obs, world.layout)
    point, g = control_point(parts.state, "single_integrator")
    margin = FilterConfig().static_margin  # the controllers' default
    G, h = static_barrier_rows(point, g, parts.segment_points, parts.segment_mask, margin=margin)
    assert rows_hold(G, h, u)
    # without the points the same controller drives on at the wall
    blind = wall_world("single_integrator", k_s=0)
    blind.set_state(positions=torch.tensor([[[1.0, 0.0], [-40.0, -40.0]]]))
    assert not rows_hold(G, h, make_controller(name, blind, **options)(blind.observations()[:, 0]))


def build_actor(method, k_s):
    pytest.importorskip("rsl_rl")
    from rsl_rl.utils import resolve_class
    from tensordict import TensorDict

    from marl_crowd.training import TrainConfig, num_actions, rsl_rl_config

    cfg = TrainConfig(method=method, world={"num_obstacles": 1, "num_segment_points": k_s}, hidden_dims=(16, 16))
    layout = ObservationLayout(1, "world", "single_integrator", num_segment_points=k_s).to_dict()
    entries = rsl_rl_config(cfg, layout)["actor"]
    actor_class, actor_cfg = resolve_class(dict(entries))
    obs = TensorDict({"policy": torch.zeros(1, ObservationLayout.from_dict(layout).size)}, batch_size=[1])
    actor = actor_class(obs, {"actor": ["policy"]}, "actor", num_actions(cfg), **actor_cfg).double()
    return actor, layout, entries, cfg


def near_wall_observations(n=5, seed=0):
    """(n, 8 + 6 + 3 * 2) float64: robots in a 0.7-0.8 m wide corridor along y (wall points on
    either side), goal beyond the right wall, a pedestrian far away."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.zeros(n, 20, dtype=F64)
    obs[:, 2:4] = torch.tensor([5.0, 0.0])
    obs[:, 7] = 0.3
    obs[:, 8:10], obs[:, 12] = 30.0, 0.4
    obs[:, 13] = 1.0
    obs[:, 14] = 0.35 + 0.05 * torch.rand(n, generator=gen, dtype=F64)
    obs[:, 17] = -0.35 - 0.05 * torch.rand(n, generator=gen, dtype=F64)
    obs[:, 15], obs[:, 18] = 0.02 * torch.randn(2, n, generator=gen, dtype=F64)
    obs[:, 16] = obs[:, 19] = 1.0
    return obs


@pytest.mark.parametrize("method", ["cvar_bf", "barriernet"])
def test_learned_layers_keep_clear_and_differentiate_through_the_static_rows(method):
    from tensordict import TensorDict

    torch.manual_seed(0)  # the network's initial weights
    actor, layout, _, _ = build_actor(method, k_s=2)
    with torch.no_grad():  # u_nom well towards +x: into the wall point ahead
        actor.mlp[-1].bias[0] = 3.0
    obs = near_wall_observations().requires_grad_(True)
    u = actor(TensorDict({"policy": obs}, batch_size=[obs.shape[0]]))
    info = actor._last[1].info
    parts = split_observation(obs.detach(), layout)
    point, g = control_point(parts.state, "single_integrator")
    margin = actor.filter.config.static_margin
    G, h = static_barrier_rows(point, g, parts.segment_points, parts.segment_mask, margin=margin)
    assert rows_hold(G, h, u.detach())
    static = slice(info.always_hard_rows, info.hard_rows)  # the points' rows, hard after the input set's
    torch.testing.assert_close(info.G[:, static], G)
    torch.testing.assert_close(info.h[:, static], h)
    # the wall ahead caps u_x below 0.1 m/s: its row is active, and u_x moves with its point
    active = ((G * u.detach()[:, None]).sum(-1) - h).abs() < 1e-9
    assert active[:, 0].all() and not active[:, 1].any()
    (grad,) = torch.autograd.grad(u[:, 0].sum(), obs)
    assert torch.all(grad[:, 14] != 0)
    # the whole actor (network and layer) against finite differences in the wall points' x
    eps = 1e-6
    for column in (14, 17):
        shift = torch.zeros_like(obs)
        shift[:, column] = eps
        run = lambda x: actor(TensorDict({"policy": x}, batch_size=[x.shape[0]]))[:, 0].detach()  # noqa: E731
        numeric = (run(obs.detach() + shift) - run(obs.detach() - shift)) / (2 * eps)
        torch.testing.assert_close(grad[:, column], numeric, rtol=1e-5, atol=1e-7)


def test_deployed_policy_with_segment_points_matches_torch(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from marl_crowd.policies.actors.export import export_policy, load_policy
    from marl_crowd.policies.actors.onnx_export import export_onnx
    from marl_crowd.safety import deploy

    torch.manual_seed(1)
    actor, layout, actor_cfg, cfg = build_actor("cvar_bf", k_s=2)
    with torch.no_grad():  # u_nom into the wall point ahead: its row decides the control
        actor.mlp[-1].bias[0] = 3.0
    path = str(tmp_path / "policy.pt")
    export_policy(actor.float(), path, cfg.method, layout, actor_cfg)
    export_onnx(path, str(tmp_path / "policy.onnx"), dtype="float64")
    obs = near_wall_observations(n=6, seed=3)
    expected = load_policy(path)(obs.float()).double()
    controls = deploy.DeployedPolicy(str(tmp_path / "policy.onnx"))(obs.numpy())
    np.testing.assert_allclose(controls, expected.numpy(), rtol=1e-4, atol=1e-4)
    parts = deploy.split_observation(obs.numpy(), 1, 2)
    G, h = deploy.static_rows(parts, {**FilterConfig().__dict__, "robot_model": "single_integrator"})
    torch_parts = split_observation(obs, layout)
    point, g = control_point(torch_parts.state, "single_integrator")
    margin = FilterConfig().static_margin
    G_ref, h_ref = static_barrier_rows(point, g, torch_parts.segment_points, torch_parts.segment_mask, margin=margin)
    np.testing.assert_allclose(G, G_ref.numpy(), rtol=1e-12)
    np.testing.assert_allclose(h, h_ref.numpy(), rtol=1e-12)
    np.testing.assert_allclose((G[:, 0] * controls).sum(-1), h[:, 0], rtol=1e-9, atol=1e-12)  # active


@pytest.mark.parametrize("solver", ["active_set", "piqp", "torch"])
def test_a_corner_in_two_slots_gives_duplicate_rows_the_qp_solves_and_differentiates(solver):
    layer = CVaRBarrierFilter(FilterConfig(risk="deterministic", solver=solver, static_margin=0.0))
    state = torch.zeros(1, 3, dtype=F64)
    corner = torch.tensor([[[0.4, 0.4], [0.4, 0.4], [0.9, 0.4]]], dtype=F64, requires_grad=True)
    u_nom = torch.tensor([[1.5, 1.0]], dtype=F64, requires_grad=True)
    empty = torch.zeros(1, 1, dtype=torch.bool)
    gmm = constant_velocity_gmm(torch.zeros(1, 1, 2, dtype=F64))
    args = (state, torch.zeros(1, 1, 2, dtype=F64), torch.zeros(1, 1, dtype=F64), empty, gmm, u_nom)
    u, info = layer(*args, None, None, None, corner, torch.ones(1, 3, dtype=torch.bool))
    assert not info.qp.infeasible.any()
    # the corner's row is active: 2 (p - q) . u = -alpha h  <=>  0.8 (u_x + u_y) = 2 (0.32 - 0.09)
    torch.testing.assert_close(u.detach().sum(), torch.tensor(2 * 0.23 / 0.8, dtype=F64))
    grads = torch.autograd.grad(u[0, 0], (corner, u_nom))
    assert all(bool(torch.isfinite(grad).all()) for grad in grads)
    torch.testing.assert_close(grads[1], torch.tensor([[0.5, -0.5]], dtype=F64))  # along the active row's line


@pytest.mark.parametrize("scenario", ["doorway", "room"])
def test_fused_and_batched_steps_observe_a_scenarios_geometry_alike(scenario):
    options = {"scenario": scenario, "num_pedestrians": 4, "num_segment_points": 4, "scan_beams": 12}
    worlds = [
        make_world(2, seed=3, step_path=path, observation_frame="robot", **options) for path in ("batched", "fused")
    ]
    assert torch.equal(worlds[0].reset(), worlds[1].reset())
    gen = torch.Generator().manual_seed(4)
    seen = False
    for _ in range(40):
        actions = 3.0 * torch.rand(2, 1, 2, generator=gen) - 1.5
        batched, fused = (world.step(actions).observations for world in worlds)
        assert torch.equal(batched, fused)
        seen |= bool(split_observation(batched[:, 0], worlds[0].layout).segment_mask.any())
    assert seen and worlds[1]._fused is not None
