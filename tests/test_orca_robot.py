"""The ORCA robot baseline (marl_crowd.policies.robots.orca_robot): agreement with RVO2 (pyrvo), invariants,
the unicycle's tracking law, runs in a world for both robot models, determinism.

RVO2 as the reference. The robot is an RVO2 agent whose neighbours are the agents it observes; one
``do_step`` of a fresh simulator gives its new velocity (the neighbours' own new velocities are not
looked at, so whether they "react" does not matter for the comparison). RVO2 always takes half of
the avoidance (its line point is ``v_A + u / 2``); the robot's share ``s`` is reproduced exactly by
a change of scale: the velocity obstacle is a truncated cone with apex 0, cut-off disc centre
``p / tau`` and radius ``r / tau``, so VO(p, r, tau / c) = c VO(p, r, tau), and for relative
velocity ``c (v_A - v_B)`` the vector to its boundary is ``c u`` (the overlap branch likewise with
``dt / c``). RVO2 run with time horizon ``tau / c``, time step ``dt / c`` and neighbour velocities
``v_A - c (v_A - v_B)``, c = 2 s, therefore builds the line through ``v_A + c u / 2 = v_A + s u``
with the same direction: the robot's line of share s. For c a power of two (s = 1/2, 1) every
scaling is exact in float32 when the velocities are multiples of 2^-8 (so that
``v_A - c (v_A - v_B)`` and its difference from ``v_A`` are exact too): then the two must agree
to the last bit (asserted to ATOL = 1e-5 m/s, the tolerance of tests/test_orca.py, in case a
compiler rounds differently); for s = 1/2 there is nothing to rescale and any velocities agree
bit for bit. With unquantised velocities and s = 1 the rescaled inputs round differently by
~1 ulp: robots whose half-planes are feasible still agree to ATOL, while ORCA's LP3 (conflicting
half-planes) may amplify the ulp on near-parallel lines: 99 % agree to LOOSE_ATOL = 1e-4 m/s and
all to 1e-2 m/s (seen: 7.7e-3 m/s in dense, overlapping scenes; our kernel's own answer moves as
much under a 1-ulp change of its input).
"""

import math

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.controllers import controller_context
from marl_crowd.evaluation import run_protocol
from marl_crowd.policies.observation import ObservationLayout, split_observation
from marl_crowd.policies.pedestrians import orca_rvo2
from marl_crowd.policies.robots import CONTROLLERS, ControllerContext, GoalSeeking, RobotLimits, register_controller
from marl_crowd.policies.robots.orca_robot import ORCARobot, preferred_velocities, saturate, track_velocity

ATOL = 1e-5  # m/s
LOOSE_ATOL = 1e-4  # m/s
pyrvo = orca_rvo2.pyrvo
needs_pyrvo = pytest.mark.skipif(pyrvo is None, reason=f"pyrvo not importable: {orca_rvo2.PYRVO_ERROR}")


def context(model="single_integrator", k=8, frame="world", dt=0.1):
    return ControllerContext(ObservationLayout(k, frame, model), RobotLimits(model), dt=dt)


def random_observations(seed, n=400, k=8, spread=3.0, quantise=True, v_max=1.5, goal_spread=8.0):
    """(n, 8 + 6k) world-frame observations: random robots, goals and observed agents (overlaps,
    agents beyond the neighbour distance, empty slots and robots at their goals included)."""
    g = torch.Generator().manual_seed(seed)
    rand = lambda *shape: torch.rand(*shape, generator=g) * 2 - 1  # noqa: E731
    layout = ObservationLayout(k, "world", "single_integrator")
    obs = torch.zeros(n, layout.size)
    position = rand(n, 2) * 5
    goal = position + rand(n, 2) * goal_spread
    goal[::17] = position[::17]  # at the goal: preferred velocity zero
    velocity = rand(n, 2) * v_max
    obs[:, 0:2], obs[:, 2:4], obs[:, 4:6] = position, goal, velocity
    obs[:, 6] = torch.atan2(velocity[:, 1], velocity[:, 0])
    obs[:, 7] = 0.3
    slots = obs[:, 8:].view(n, k, 6)
    scale = spread * (1 + 3 * (torch.rand(n, 1, 1, generator=g) < 0.1))  # some scenes beyond 10 m
    slots[..., 0:2] = position[:, None] + rand(n, k, 2) * scale
    slots[..., 2:4] = rand(n, k, 2) * 1.5
    slots[..., 4] = 0.3 + 0.2 * torch.rand(n, k, generator=g)
    mask = torch.rand(n, k, generator=g) < 0.85
    slots[..., 5] = mask.float()
    slots *= slots[..., 5:6]  # empty slots are zero
    if quantise:  # velocities on a 2^-8 grid: the RVO2 rescaling below is exact
        obs[:, 4:6] = torch.round(obs[:, 4:6] * 256) / 256
        slots[..., 2:4] = torch.round(slots[..., 2:4] * 256) / 256
    return obs


def rvo2_velocities(
    obs,
    layout,
    v_max=1.5,
    dt=0.1,
    neighbor_dist=10.0,
    max_neighbors=None,
    time_horizon=5.0,
    safety_space=0.1,
    responsibility=1.0,
    slowdown_distance=0.0,
    lines=None,
):
    """The robots' new velocities (n, 2) from RVO2, one simulator per robot (see the module
    docstring), saturated at ``v_max`` as the controller saturates them; ``lines``: a list to
    which RVO2's ORCA lines of each robot are appended."""
    parts = split_observation(obs, layout)
    f32 = lambda t: t.detach().to(torch.float32).numpy()  # noqa: E731
    position, velocity, goal = f32(parts.position), f32(parts.velocity), f32(parts.goal)
    obs_pos, obs_vel, obs_r, mask = (
        f32(parts.obstacle_pos),
        f32(parts.obstacle_vel),
        f32(parts.obstacle_radius),
        parts.obstacle_mask.numpy(),
    )
    radius = f32(parts.radius)
    preferred = preferred_velocities(position, goal, v_max, slowdown_distance)
    c = np.float32(2 * responsibility)
    n, k = mask.shape
    max_neighbors = k if max_neighbors is None else max_neighbors
    out = np.empty((n, 2), dtype=np.float32)
    for i in range(n):
        sim = pyrvo.RVOSimulator()
        sim.set_time_step(dt / float(c))
        robot = sim.add_agent(
            position[i].tolist(),
            neighbor_dist,
            max_neighbors,
            time_horizon / float(c),
            time_horizon / float(c),
            float(radius[i]) + safety_space,
            v_max,
            velocity[i].tolist(),
        )
        sim.set_agent_pref_velocity(robot, preferred[i].tolist())
        for j in np.flatnonzero(mask[i]):
            scaled = obs_vel[i, j] if c == 1 else velocity[i] - c * (velocity[i] - obs_vel[i, j])  # float32
            agent = sim.add_agent(
                obs_pos[i, j].tolist(),
                neighbor_dist,
                max_neighbors,
                time_horizon / float(c),
                time_horizon / float(c),
                float(obs_r[i, j]) + safety_space,
                2.0,
                scaled.tolist(),
            )
            sim.set_agent_pref_velocity(agent, scaled.tolist())  # irrelevant: only the robot is read
        sim.do_step()
        v = sim.get_agent_velocity(robot)
        out[i] = saturate(np.float32(v.x), np.float32(v.y), np.float32(v_max))
        if lines is not None:
            lines.append([sim.get_agent_orca_line(robot, m) for m in range(sim.get_agent_num_orca_lines(robot))])
    return torch.from_numpy(out)


# ---------------------------------------------------------------- agreement with RVO2

SCENES = {
    "full_responsibility": {},
    "reciprocal": {"responsibility": 0.5},
    "dense_overlapping": {"spread": 1.0},
    "sparse": {"spread": 8.0},
    "few_neighbors": {"neighbor_dist": 2.5, "max_neighbors": 3},
    "short_horizon_no_safety_space": {"time_horizon": 2.0, "safety_space": 0.0},
    "slow_down_near_goal": {"spread": 2.0, "goal_spread": 1.0, "slowdown_distance": 1.0},
    "one_slot": {"k": 1, "spread": 1.5},
}


@needs_pyrvo
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("scene", SCENES.values(), ids=SCENES.keys())
def test_orca_velocity_matches_rvo2_on_random_scenes(scene, seed):
    scene = dict(scene)
    k, spread, goal_spread = scene.pop("k", 8), scene.pop("spread", 3.0), scene.pop("goal_spread", 8.0)
    obs = random_observations(seed, k=k, spread=spread, goal_spread=goal_spread)
    layout = ObservationLayout(k, "world", "single_integrator")
    ours = ORCARobot(context(k=k), **scene)(obs)
    torch.testing.assert_close(ours, rvo2_velocities(obs, layout, **scene), atol=ATOL, rtol=0)


def largest_violation(velocity, lines):
    """How far (m/s) ``velocity`` lies on the forbidden side of RVO2's ORCA lines (<= 0: none)."""
    return max([d[0] * (p[1] - velocity[1]) - d[1] * (p[0] - velocity[0]) for d, p in lines], default=0.0)


@needs_pyrvo
@pytest.mark.parametrize("spread", [1.0, 3.0])
def test_unquantised_velocities_match_rvo2(spread):
    obs = random_observations(5, n=1000, spread=spread, quantise=False)
    layout = ObservationLayout(8, "world", "single_integrator")
    # reciprocal: no rescaling, so bit for bit on any velocities
    torch.testing.assert_close(
        ORCARobot(context(), responsibility=0.5)(obs),
        rvo2_velocities(obs, layout, responsibility=0.5),
        atol=ATOL,
        rtol=0,
    )
    # full responsibility: the rescaled RVO2 inputs round differently by ~1 ulp. Where the
    # half-planes are feasible (LP2) that stays ~1e-6 m/s; where they conflict, LP3 intersects
    # near-parallel lines far away and amplifies it (our own answer moves as much under a 1-ulp
    # change of the robot's velocity), which only dense, overlapping scenes reach.
    lines = []
    ours, reference = ORCARobot(context())(obs), rvo2_velocities(obs, layout, lines=lines)
    difference = (ours - reference).abs().amax(-1)
    conflicting = torch.tensor([largest_violation(reference[i].tolist(), lines[i]) > 1e-5 for i in range(len(obs))])
    assert (difference[~conflicting] <= ATOL).all()
    assert (difference <= LOOSE_ATOL).float().mean() >= 0.99
    assert (difference <= 1e-2).all()


@needs_pyrvo
def test_unicycle_orca_velocity_matches_rvo2_and_is_tracked():
    obs = random_observations(2)
    uni = ORCARobot(context("unicycle"))
    parts = split_observation(obs, uni.layout)
    reference = rvo2_velocities(obs, ObservationLayout(8, "world", "single_integrator"))
    torch.testing.assert_close(uni.orca_velocities(parts), reference, atol=ATOL, rtol=0)
    expected = track_velocity(reference, parts.heading, 1.5, math.pi / 2, 4.0)
    torch.testing.assert_close(uni(obs), expected, atol=ATOL, rtol=0)


@needs_pyrvo
def test_standing_neighbours_are_rvo2_with_their_velocities_zeroed():
    obs = random_observations(6, spread=2.0)
    layout = ObservationLayout(8, "world", "single_integrator")
    still = obs.clone()
    still[:, 8:].view(len(obs), 8, 6)[..., 2:4] = 0.0  # the neighbours' observed velocities
    ours = ORCARobot(context(), responsibility=0.5, neighbor_velocity="zero")(obs)
    torch.testing.assert_close(ours, rvo2_velocities(still, layout, responsibility=0.5), atol=ATOL, rtol=0)
    moving = ORCARobot(context(), responsibility=0.5)(obs)
    assert (ours - moving).abs().amax() > 0.1  # the option changes what moving neighbours do
    with pytest.raises(ValueError, match="neighbor_velocity must be 'observed' or 'zero', got 'none'"):
        ORCARobot(context(), neighbor_velocity="none")


def test_full_responsibility_avoids_more_than_reciprocal():
    # robot at the origin heading +x at 1.5 m/s toward (10, 0), a still agent 2 m ahead slightly left
    layout = ObservationLayout(1, "world", "single_integrator")
    obs = torch.tensor([[0.0, 0.0, 10.0, 0.0, 1.5, 0.0, 0.0, 0.3, 2.0, 0.05, 0.0, 0.0, 0.4, 1.0]])
    assert obs.shape[1] == layout.size
    half = ORCARobot(context(k=1), responsibility=0.5)(obs)[0]
    full = ORCARobot(context(k=1))(obs)[0]
    assert full[1] < half[1] < 0, "passes on the right, further with full responsibility"


# ---------------------------------------------------------------- invariants


def test_speed_limit_and_finite_controls():
    for spread in (0.5, 3.0):
        obs = random_observations(3, n=2000, spread=spread, quantise=False)
        u = ORCARobot(context())(obs)
        assert torch.isfinite(u).all()
        assert (u.norm(dim=-1) <= 1.5 * (1 + 1e-6)).all()


def test_goal_seeking_when_nobody_is_near():
    obs = random_observations(4, n=200)
    empty, far = obs.clone(), obs.clone()
    empty[:, 8:] = 0.0  # no observed agent
    slots = far[:, 8:].view(200, 8, 6)
    slots[..., 0:2] = far[:, None, 0:2] + torch.tensor([10.5, 0.0])  # all beyond the 10 m neighbour distance
    slots[..., 5] = 1.0
    reference = GoalSeeking(context())(obs)
    for scene in (empty, far):
        torch.testing.assert_close(ORCARobot(context())(scene), reference, atol=1e-6, rtol=0)
    # within the slow-down distance the preferred speed falls linearly
    near = empty[:3].clone()
    near[:, 2:4] = near[:, 0:2] + torch.tensor([[0.5, 0.0], [0.0, -0.25], [2.0, 0.0]])
    expected = torch.tensor([[0.75, 0.0], [0.0, -0.375], [1.5, 0.0]])
    torch.testing.assert_close(ORCARobot(context(), slowdown_distance=1.0)(near), expected)


def test_unicycle_tracking_law_by_hand():
    v_star = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [1.0, 1.0], [0.0, 0.0], [3.0, 0.1]])
    heading = torch.tensor([0.0, 0.0, 0.1, math.pi / 4 - 0.05, 1.0, 0.0])
    u = track_velocity(v_star, heading, 1.5, math.pi / 2, 4.0)
    bearing = torch.atan2(torch.tensor(0.1), torch.tensor(3.0))
    expected = torch.tensor(
        [
            [1.0, 0.0],  # aligned
            [0.0, math.pi / 2],  # 90 deg left: turn at the limit, no speed
            [0.0, math.pi / 2],  # behind, error pi - 0.1: turn left at the limit, never backwards
            [math.sqrt(2) * math.cos(0.05), 0.2],  # small error: v = |v*| cos e, omega = 4 e
            [0.0, 0.0],  # no velocity to track: stand
            [1.5, 4.0 * float(bearing)],  # speed clipped to v_max
        ]
    )
    torch.testing.assert_close(u, expected, atol=1e-5, rtol=0)
    reverse = track_velocity(v_star, heading, 1.5, math.pi / 2, 4.0, allow_reverse=True)
    # backwards along v*, the tail turned by -0.1 rad onto it
    torch.testing.assert_close(reverse[2], torch.tensor([-math.cos(0.1), -0.4]), atol=1e-5, rtol=0)
    torch.testing.assert_close(reverse[[0, 3, 4, 5]], u[[0, 3, 4, 5]], atol=1e-6, rtol=0)


def test_unicycle_controls_within_limits_and_steering_toward_v_star():
    obs = random_observations(6, n=2000, quantise=False)
    obs[:, 6] = (torch.rand(2000, generator=torch.Generator().manual_seed(0)) * 2 - 1) * math.pi
    for reverse in (False, True):
        uni = ORCARobot(context("unicycle"), allow_reverse=reverse)
        u = uni(obs)
        v_star = uni.orca_velocities(split_observation(obs, uni.layout))
        v, omega = u[:, 0], u[:, 1]
        assert (v.abs() <= 1.5).all() and (omega.abs() <= math.pi / 2 + 1e-6).all()
        if not reverse:
            assert (v >= 0).all()
        heading = torch.stack([obs[:, 6].cos(), obs[:, 6].sin()], dim=-1)
        moving = v_star.norm(dim=-1) > 1e-3
        # the executed velocity v (cos theta, sin theta) never points away from v*
        assert ((v * (heading * v_star).sum(-1))[moving] >= -1e-6).all()
        # the turn reduces the angle between the heading (or its reverse) and v*
        cross = heading[:, 0] * v_star[:, 1] - heading[:, 1] * v_star[:, 0]
        dot = (heading * v_star).sum(-1)
        sign = torch.sign(cross) * (torch.sign(dot) if reverse else 1.0)
        turning = moving & (cross.abs() > 1e-3 * v_star.norm(dim=-1))
        assert (omega[turning] * sign[turning] > 0).all()


def test_unicycle_robot_frame_gives_the_world_frame_controls():
    world = marl_crowd.make_world(64, seed=1, robot_model="unicycle", num_obstacles=4, num_pedestrians=10)
    robot_frame = marl_crowd.make_world(
        64, seed=1, robot_model="unicycle", num_obstacles=4, num_pedestrians=10, observation_frame="robot"
    )
    ours = ORCARobot(controller_context(world))(world.reset().reshape(-1, world.layout.size))
    rotated = ORCARobot(controller_context(robot_frame))(robot_frame.reset().reshape(-1, robot_frame.layout.size))
    torch.testing.assert_close(rotated, ours, atol=1e-4, rtol=0)


def test_options_are_checked():
    with pytest.raises(ValueError, match="observation_frame='world'"):
        ORCARobot(context(frame="robot"))
    for bad, message in [
        ({"neighbor_dist": 0.0}, "neighbor_dist must be > 0"),
        ({"max_neighbors": 0}, "max_neighbors must be None"),
        ({"max_neighbors": 2.5}, "max_neighbors"),
        ({"time_horizon": -1.0}, "time_horizon must be > 0"),
        ({"safety_space": -0.1}, "safety_space must be >= 0"),
        ({"responsibility": 0.0}, r"responsibility must be in \(0, 1\]"),
        ({"responsibility": 1.5}, "responsibility"),
        ({"slowdown_distance": -1.0}, "slowdown_distance"),
        ({"heading_gain": 0.0}, "heading_gain"),
        ({"allow_reverse": 1}, "allow_reverse"),
    ]:
        with pytest.raises(ValueError, match=message):
            ORCARobot(context(), **bad)
    assert ORCARobot(context(), max_neighbors=3.0).max_neighbors == 3


# ---------------------------------------------------------------- in a world


@pytest.mark.parametrize("model", ["single_integrator", "unicycle"])
def test_runs_through_the_protocol_and_is_deterministic(model):
    previous = CONTROLLERS.get("orca")  # the registry may already hold it: put back what was there
    register_controller("orca", ORCARobot, overwrite=True)
    try:
        runs = []
        for _ in range(2):
            world = marl_crowd.make_world(
                8, seed=4, robot_model=model, num_obstacles=5, num_pedestrians=8, max_steps=120
            )
            controller = marl_crowd.make_controller("orca", world, time_horizon=4.0)
            assert isinstance(controller, ORCARobot) and controller.safety_pass is None
            runs.append(run_protocol(controller, [world], name="orca")[0])
    finally:
        if previous is None:
            CONTROLLERS.pop("orca", None)
        else:
            CONTROLLERS["orca"] = previous
    assert runs[0]["episodes"] == 8
    assert runs[0] == pytest.approx(runs[1], nan_ok=True), "same seed, same episodes"
    assert runs[0]["success_rate"] > 0


def test_same_observations_same_controls_whatever_the_batch():
    # above the parallel threshold the kernel splits the batch over threads; each robot is its own
    obs = random_observations(7, n=1500, quantise=False)
    controller = ORCARobot(context())
    whole = controller(obs)
    assert torch.equal(whole, controller(obs))
    parts = torch.cat([controller(obs[i : i + 100]) for i in range(0, 1500, 100)])
    assert torch.equal(whole, parts)
    assert torch.equal(controller(obs.double()), whole.double())
    assert controller(obs[:0]).shape == (0, 2)
