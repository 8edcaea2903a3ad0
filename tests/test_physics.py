"""Physics, rewards and metrics against hand-computed cases."""

import math

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.config import MotionNoiseConfig
from marl_crowd.dynamics import perturb_velocities
from marl_crowd.policies.geometry import saturate_speed, shrink_huge
from marl_crowd.policies.pedestrians import CrowdState, SocialForce, SocialForceConfig
from marl_crowd.rules import numerics

GAMMA = 0.99


def still_world(positions, goals, robot_model="single_integrator", max_steps=400, **kwargs):
    """One world, motion noise off, external (here: motionless) pedestrians at scripted places."""
    num_peds = len(positions) - 1
    world = marl_crowd.make_world(
        1,
        robot_model=robot_model,
        num_pedestrians=num_peds,
        pedestrian_policy="external",
        motion_noise=False,
        max_steps=max_steps,
        **kwargs,
    )
    world.set_state(
        positions=torch.tensor([positions], dtype=torch.float32),
        goals=torch.tensor([goals], dtype=torch.float32),
        velocities=torch.zeros(1, num_peds + 1, 2),
        headings=torch.zeros(1, num_peds + 1),
    )
    return world


def step(world, control):
    peds = torch.zeros(1, world.num_pedestrians, 2)
    return world.step(torch.tensor([[control]], dtype=torch.float32), peds)


def two_pedestrian_state(robot_far=True):
    # robot at (0, -3) unless it is placed between the pedestrians
    positions = torch.tensor([[[0.0, -3.0 if robot_far else 0.5], [0.0, 0.0], [1.0, 0.0]]])
    return CrowdState(
        positions=positions,
        velocities=torch.tensor([[[0.0, 0.0], [0.5, 0.0], [0.0, 0.0]]]),
        radii=torch.tensor([[0.3, 0.4, 0.4]]),
        present=torch.ones(1, 3, dtype=torch.bool),
        goals=torch.tensor([[[5.0, 0.0], [1.0, 5.0]]]),
        preferred_speeds=torch.tensor([[1.0, 1.0]]),
        num_robots=1,
        dt=0.1,
    )


@pytest.mark.parametrize("implementation", ["numba", "torch"])
def test_one_sfm_step_by_hand(implementation):
    sfm = SocialForce(SocialForceConfig(ki=3.0, a=8.0, b=0.2))
    state = two_pedestrian_state()
    velocities = sfm(state) if implementation == "numba" else sfm.torch_velocities(state)
    push = 8.0 * math.exp((0.8 - 1.0) / 0.2) / 1.0  # A exp((r_i + r_j - d) / B) at d = 1 m
    # pedestrian 0: driving 3 ((1, 0) - (0.5, 0)), pushed toward -x by pedestrian 1
    expected_0 = (0.5 + 0.1 * (3.0 * 0.5 - push), 0.0)
    # pedestrian 1: driving 3 ((0, 1) - 0), pushed toward +x
    expected_1 = (0.1 * push, 0.1 * 3.0)
    torch.testing.assert_close(velocities, torch.tensor([[expected_0, expected_1]]), atol=1e-6, rtol=0)


def test_sfm_speed_clipped_and_robots_ignored_unless_asked():
    state = two_pedestrian_state(robot_far=False)
    state.velocities[0, 1] = torch.tensor([3.0, 0.0])
    uncooperative = SocialForce()(state)
    assert uncooperative[0, 0].norm() == pytest.approx(1.0, abs=1e-6)  # clipped to the preferred speed
    same_without_robot = SocialForce()(two_pedestrian_state(robot_far=True))
    torch.testing.assert_close(uncooperative[0, 1], same_without_robot[0, 1])  # robot invisible
    reacting = SocialForce(react_to_robots=True)(state)
    d = math.hypot(1.0, 0.5)  # robot at (0, 0.5) pushes pedestrian 1 at (1, 0) away along (1, -0.5) / d
    push = 0.1 * 8.0 * math.exp((0.7 - d) / 0.2) / d
    torch.testing.assert_close(
        reacting[0, 1] - uncooperative[0, 1], torch.tensor([push, -0.5 * push]), atol=1e-6, rtol=0
    )


def test_sfm_numba_and_torch_agree_on_a_crowd():
    world = marl_crowd.make_world(8, seed=1, num_pedestrians=20, pedestrians_react_to_robots=True)
    for _ in range(5):
        world.step(torch.zeros(8, 1, 2))
    state, sfm = world.crowd_state(), world.drivers[0].policy
    torch.testing.assert_close(sfm(state), sfm.torch_velocities(state), atol=1e-5, rtol=1e-5)


def test_unicycle_step_by_hand():
    world = still_world([[0.0, 0.0], [5.0, 5.0]], [[0.0, 5.0], [5.0, 5.0]], robot_model="unicycle")
    world.headings[0, 0] = math.pi / 2
    step(world, [1.0, 0.5])
    torch.testing.assert_close(world.positions[0, 0], torch.tensor([0.0, 0.1]), atol=1e-6, rtol=0)
    assert world.headings[0, 0].item() == pytest.approx(math.pi / 2 + 0.05, abs=1e-6)
    torch.testing.assert_close(world.velocities[0, 0], torch.tensor([0.0, 1.0]), atol=1e-6, rtol=0)
    step(world, [3.0, -4.0])  # saturates at v_max = 1.5, omega_max = pi / 2
    torch.testing.assert_close(world.controls[0, 0], torch.tensor([1.5, -math.pi / 2]))
    heading = math.pi / 2 + 0.05
    expected = torch.tensor([0.15 * math.cos(heading), 0.1 + 0.15 * math.sin(heading)])
    torch.testing.assert_close(world.positions[0, 0], expected, atol=1e-6, rtol=0)


def test_single_integrator_speed_saturates_along_the_command():
    world = still_world([[0.0, 0.0], [5.0, 5.0]], [[0.0, 5.0], [5.0, 5.0]])
    step(world, [3.0, 4.0])
    torch.testing.assert_close(world.positions[0, 0], torch.tensor([0.09, 0.12]), atol=1e-6, rtol=0)


@pytest.mark.parametrize("gap, collides", [(0.0, True), (1e-3, False)])
def test_collision_at_exactly_touching_distance(gap, collides):
    # radii 0.25 + 0.5 = 0.75: touching centres 0.75 m apart (exact in float32)
    world = still_world(
        [[0.0, 0.0], [0.75 + gap, 0.0]], [[-5.0, 0.0], [3.0, 3.0]], robot_radius=0.25, pedestrian_radius=0.5
    )
    result = step(world, [0.0, 0.0])
    assert bool(result.terminated[0, 0]) is collides
    assert result.clearance[0, 0].item() == pytest.approx(gap, abs=1e-6)
    if collides:
        assert result.rewards[0, 0].item() == -20.0
        assert bool(result.episodes.collision[0]) and not bool(result.episodes.success[0])
        assert bool(result.world_done[0]) and not bool(world.present[0, 0])


def test_goal_reached_reward_and_record():
    world = still_world([[0.0, 0.0], [5.0, 5.0]], [[0.5, 0.0], [5.0, 5.0]])
    first = step(world, [1.5, 0.0])  # 0.35 m left: not yet (tolerance 0.3 m)
    assert not bool(first.terminated[0, 0])
    assert first.rewards[0, 0].item() == pytest.approx(2 * 0.15, abs=1e-6)
    second = step(world, [1.5, 0.0])  # 0.2 m left
    assert bool(second.terminated[0, 0]) and second.rewards[0, 0].item() == 10.0
    record = second.episodes
    assert len(record) == 1 and bool(record.success[0]) and not bool(record.timeout[0])
    assert record.time[0].item() == pytest.approx(0.2)
    assert record.discounted_return[0].item() == pytest.approx(0.3 + GAMMA * 10.0, abs=1e-5)
    third = step(world, [1.5, 0.0])  # removed: no reward, no motion, no second record
    assert third.rewards[0, 0].item() == 0.0 and len(third.episodes) == 0
    torch.testing.assert_close(world.positions[0, 0], torch.tensor([0.3, 0.0]), atol=1e-6, rtol=0)


def test_timeout():
    world = still_world([[0.0, 0.0], [5.0, 5.0]], [[-5.0, 0.0], [5.0, 5.0]], max_steps=3)
    results = [step(world, [0.0, 0.0]) for _ in range(3)]
    assert not any(bool(r.truncated[0, 0]) for r in results[:2])
    assert bool(results[2].truncated[0, 0]) and not bool(results[2].terminated[0, 0])
    assert bool(results[2].episodes.timeout[0]) and results[2].episodes.time[0].item() == pytest.approx(0.3)


def test_unicycle_reward_penalties():
    world = still_world([[0.0, 0.0], [5.0, 5.0]], [[-5.0, 0.0], [5.0, 5.0]], robot_model="unicycle")
    result = step(world, [-1.0, 1.0])  # heading 0: drives backward 0.1 m toward the goal at (-5, 0)
    progress = 2 * 0.1
    expected = progress - 1.0 * (1.0 * 0.1) ** 2 - 0.5 * 1.0  # rotation_weight 1, backward_weight 0.5
    assert result.rewards[0, 0].item() == pytest.approx(expected, abs=1e-6)


def test_reward_scale_and_discomfort_options():
    world = still_world(
        [[0.0, 0.0], [1.0, 0.0]],
        [[0.0, 5.0], [5.0, 5.0]],
        reward_scale=0.1,
        discomfort_distance=0.5,
        discomfort_weight=2.0,
    )
    result = step(world, [0.0, 1.5])
    clearance = math.hypot(1.0, 0.15) - 0.7
    expected = 0.1 * (2 * 0.15 + 2.0 * (clearance - 0.5) * 0.1)
    assert result.rewards[0, 0].item() == pytest.approx(expected, abs=1e-6)


def test_metrics_of_scripted_episodes():
    # world 0 reaches its goal in 3 steps past a pedestrian; world 1 walks into its pedestrian
    world = marl_crowd.make_world(2, num_pedestrians=1, pedestrian_policy="external", motion_noise=False)
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [0.225, 1.0]], [[0.0, 0.0], [1.0, 0.0]]]),
        goals=torch.tensor([[[0.6, 0.0], [5.0, 5.0]], [[5.0, 0.0], [5.0, 5.0]]]),
        velocities=torch.zeros(2, 2, 2),
    )
    log = marl_crowd.EpisodeLog()
    for _ in range(3):
        result = world.step(torch.tensor([[[1.5, 0.0]], [[1.5, 0.0]]]), torch.zeros(2, 1, 2))
        log.add(result.episodes)
    metrics = marl_crowd.summarize(log.records())
    # world 0: progress 0.3, 0.3 then the goal (0.15 m left); clearance smallest at x = 0.15 / 0.3
    success_return = 0.3 + GAMMA * 0.3 + GAMMA**2 * 10.0
    # world 1: 0.3 m of clearance at the start, -0.15 per step: collision at step 2 (clearance 0)
    collision_return = 0.3 + GAMMA * -20.0
    assert metrics["episodes"] == 2 and metrics["success_rate"] == 50.0 and metrics["collision_rate"] == 50.0
    assert metrics["timeout_rate"] == 0.0
    assert metrics["avg_return"] == pytest.approx((success_return + collision_return) / 2, abs=1e-5)
    assert metrics["traj_time"] == pytest.approx(0.3)
    assert metrics["min_dist"] == pytest.approx(math.hypot(0.225 - 0.3, 1.0) - 0.7, abs=1e-5)


def test_gmm_perturbation_histogram():
    noise = MotionNoiseConfig()
    gen = torch.Generator().manual_seed(0)
    n = 200_000
    nominal = torch.tensor([1.0, 0.0]).expand(1, n, 2)
    executed, modes = perturb_velocities(nominal, noise, gen)
    angle = math.atan(0.3)
    expected_means = [(1.0, 0.0), (math.cos(angle), math.sin(angle)), (math.cos(angle), -math.sin(angle))]
    for m, (weight, std, mean) in enumerate(zip(noise.weights, noise.stds, expected_means, strict=True)):
        chosen = modes[0] == m
        frequency = chosen.double().mean().item()
        assert abs(frequency - weight) < 4 * math.sqrt(weight * (1 - weight) / n)
        samples = executed[0, chosen].double()
        count = samples.shape[0]
        assert (samples.mean(0) - torch.tensor(mean, dtype=torch.float64)).abs().max() < 4 * std / math.sqrt(count)
        assert samples.std(0).sub(std).abs().max() < 0.02 * std
    # the mixture as a whole: mean speed along x matches the weighted mode means
    overall = sum(w * m[0] for w, m in zip(noise.weights, expected_means, strict=True))
    assert executed[0, :, 0].double().mean().item() == pytest.approx(overall, abs=4 * 0.2 / math.sqrt(n))


def test_saturation_keeps_its_bits_below_the_overflow_and_its_direction_beyond():
    # what saturate_speed computed before huge commands were shrunk: the plain formula, the kernel twin's too
    def plain(velocity, limit):
        speed = velocity.norm(dim=-1)
        limit = torch.as_tensor(limit, dtype=velocity.dtype)
        return velocity * torch.clamp(limit / speed.clamp_min(1e-12), max=1.0).unsqueeze(-1)

    gen = torch.Generator().manual_seed(0)
    magnitudes = torch.logspace(-8, 18, 50_000, dtype=torch.float64)[:, None]
    for dtype in (torch.float32, torch.float64):
        velocity = (torch.randn(50_000, 2, generator=gen, dtype=torch.float64) * magnitudes).to(dtype)
        velocity.requires_grad_(True)
        ours, reference = saturate_speed(shrink_huge(velocity), 1.5), plain(velocity, 1.5)
        assert torch.equal(ours, reference)
        weights = torch.randn(50_000, 2, generator=gen, dtype=dtype)
        assert torch.equal(
            torch.autograd.grad((ours * weights).sum(), velocity)[0],
            torch.autograd.grad((reference * weights).sum(), velocity)[0],
        )
    huge = torch.tensor([[1e20, 0.0], [3e38, -3e38], [-3.4e38, 1.0], [2e19, 1.5e19]])
    saturated = saturate_speed(shrink_huge(huge), 1.5)
    torch.testing.assert_close(saturated, 1.5 * (huge.double() / huge.double().norm(dim=-1, keepdim=True)).float())
    kernel = [
        numerics.saturated(*numerics.shrunk(np.float32(x), np.float32(y)), np.float32(1.5)) for x, y in huge.tolist()
    ]
    assert torch.equal(torch.tensor(kernel, dtype=torch.float32), saturated)
