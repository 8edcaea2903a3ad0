"""Several robots per world: per-robot respawn, robots in each other's safety layer, the multi-robot
scenarios, team metrics and robot-robot collisions counted apart from pedestrian ones."""

import math

import pytest
import torch

import marl_crowd
from marl_crowd.config import PLACEMENT_GAP
from marl_crowd.evaluation import evaluate, format_markdown, run_protocol
from marl_crowd.metrics import EpisodeLog, summarize, team_summary
from marl_crowd.policies.observation import ObservationLayout, split_observation
from marl_crowd.policies.obstacle_motion import ROBOT_GMM_STDS, obstacle_gmm
from marl_crowd.safety.gmm import PAPER_GMM_STDS

GAMMA = 0.99
STILL_PEDESTRIAN = {"num_pedestrians": 1, "pedestrian_policy": "external", "motion_noise": False}


def scripted(world, actions, steps, log=None):
    """Step ``world`` with fixed robot ``actions`` (B, R, 2) and a still external crowd."""
    results = []
    for _ in range(steps):
        result = world.step(actions, torch.zeros(world.num_worlds, world.num_pedestrians, 2))
        if log is not None:
            log.add(result.episodes)
        results.append(result)
    return results


def gaps_to_others(world, robots):
    """(B, len(robots)) metres from each of ``robots``' discs to the nearest other present disc."""
    gap = torch.cdist(world.positions[:, robots], world.positions) - world.radii[:, robots, None] - world.radii[:, None]
    gap[:, torch.arange(len(robots)), torch.as_tensor(robots)] = math.inf
    return gap.masked_fill(~world.present[:, None], math.inf).amin(dim=-1)


def test_respawned_robots_never_overlap_present_agents():
    world = marl_crowd.make_world(
        32, seed=1, num_robots=4, respawn_robots=True, max_steps=25, num_pedestrians=12, crowd_reset="never"
    )
    controller = marl_crowd.make_controller("goal_seeking", world)
    obs, respawns = world.reset(), 0
    for _ in range(80):
        result = world.step(controller(obs.reshape(-1, obs.shape[-1])).reshape(32, 4, 2))
        obs = result.observations
        ended = result.terminated | result.truncated
        respawns += int(ended.sum())
        assert world.present.all() and not result.world_done.any()  # nobody waits
        gaps = gaps_to_others(world, list(range(4)))
        assert bool((gaps[ended] >= PLACEMENT_GAP - 1e-5).all())
        start_goal = (world.positions[:, :4] - world.goals[:, :4]).norm(dim=-1)
        assert bool((start_goal[ended] >= world.config.robot.start_goal_distance).all())
        assert (world.robot_steps[ended] == 0).all() and (world.velocities[:, :4][ended] == 0).all()
    assert respawns > 32 * 4 * 2  # every robot respawned several times, each world going on


def test_respawn_keeps_per_robot_records_of_a_scripted_episode():
    world = marl_crowd.make_world(
        1, num_robots=2, scenario="random", respawn_robots=True, max_steps=8, crowd_reset="never", **STILL_PEDESTRIAN
    )
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [-4.0, -4.0], [4.0, 4.0]]]),
        goals=torch.tensor([[[1.0, 0.0], [4.0, -4.0], [4.0, 4.0]]]),
        velocities=torch.zeros(1, 3, 2),
    )
    # robot 0 drives 0.15 m a step to its goal 1 m away, robot 1 stands still
    results = scripted(world, torch.tensor([[[1.5, 0.0], [0.0, 0.0]]]), 5)
    assert [len(r.episodes) for r in results] == [0, 0, 0, 0, 1]
    first = results[-1].episodes
    assert first.robot.tolist() == [0] and first.success.tolist() == [True]
    assert first.time.item() == pytest.approx(0.5)
    expected_return = 0.3 * sum(GAMMA**t for t in range(4)) + 10.0 * GAMMA**4  # progress, then the goal bonus
    assert first.discounted_return.item() == pytest.approx(expected_return, rel=1e-5)
    # robot 0 started again at once: counters restarted, clear of the others, its world goes on
    assert world.robot_steps[0].tolist() == [0, 5] and world.discounts[0, 0] == 1.0 and world.returns[0, 0] == 0.0
    assert world.present.all() and gaps_to_others(world, [0])[0, 0] >= PLACEMENT_GAP - 1e-6
    assert world.min_clearance[0, 0] == pytest.approx(world.robot_clearance()[0, 0].item())

    # both stand still now: robot 1 times out at step 8, robot 0 at 8 steps of its second episode (13)
    clearance = [world.robot_clearance()[0, 0].item()]
    log = EpisodeLog()
    for r in scripted(world, torch.zeros(1, 2, 2), 8, log):
        clearance.append(r.clearance[0, 0].item())
    records = log.records()
    assert records.robot.tolist() == [1, 0] and records.timeout.tolist() == [True, True]
    assert records.time.tolist() == pytest.approx([0.8, 0.8])  # each robot's own episode length
    assert records.discounted_return.tolist() == [0.0, 0.0]  # nothing of robot 0's first episode leaks in
    assert records.min_clearance[1].item() == pytest.approx(min(clearance))


@pytest.mark.parametrize("crowd_reset", ["round", "never"])
def test_respawn_is_seeded(crowd_reset):
    def run(seed):
        world = marl_crowd.make_world(
            8,
            seed=seed,
            num_robots=4,
            scenario="circle_swap",
            respawn_robots=True,
            max_steps=30,
            num_pedestrians=8,
            crowd_reset=crowd_reset,
        )
        controller, obs, trajectory = marl_crowd.make_controller("goal_seeking", world), world.reset(), []
        for _ in range(70):
            result = world.step(controller(obs.reshape(-1, obs.shape[-1])).reshape(8, 4, 2))
            obs = world.reset(result.world_done) if bool(result.world_done.any()) else result.observations
            trajectory.append(world.positions.clone())
        return torch.stack(trajectory)

    a, b, c = run(3), run(3), run(4)
    assert torch.equal(a, b) and not torch.allclose(a, c)


def test_a_round_ends_once_every_robot_has_ended_and_cuts_off_respawned_episodes():
    world = marl_crowd.make_world(
        1, num_robots=2, scenario="random", respawn_robots=True, max_steps=8, **STILL_PEDESTRIAN
    )
    assert world.config.crowd_reset == "round"  # the default under respawn
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [-4.0, -4.0], [4.0, 4.0]]]),
        goals=torch.tensor([[[1.0, 0.0], [4.0, -4.0], [4.0, 4.0]]]),
        velocities=torch.zeros(1, 3, 2),
    )
    # robot 0 reaches its goal at step 5 and respawns; robot 1 stands still and times out at step 8
    log = EpisodeLog()
    results = scripted(world, torch.tensor([[[1.5, 0.0], [0.0, 0.0]]]), 5, log)
    assert not results[-1].world_done.any() and world.present.all() and world.robot_steps[0].tolist() == [0, 5]
    results = scripted(world, torch.zeros(1, 2, 2), 3, log)
    last = results[-1]
    # the round is over: robot 1's timeout is recorded, robot 0 (3 steps into its second episode) is cut
    # off -- truncated, no record -- and the world is done, so it resets with a new crowd
    assert last.world_done.tolist() == [True] and not world.present[0, :2].any()
    assert last.truncated.tolist() == [[True, True]] and not last.terminated.any()
    records = log.records()
    assert records.robot.tolist() == [0, 1] and records.success.tolist() == [True, False]
    assert records.timeout.tolist() == [False, True]
    before = world.positions.clone()
    world.reset(last.world_done)
    assert world.present.all() and (world.robot_steps == 0).all() and not world.ended_in_round.any()
    assert not torch.equal(world.positions[:, 2:], before[:, 2:])  # the crowd is placed anew


def test_vec_env_rounds_match_an_independent_count_and_nobody_idles():
    env = marl_crowd.vec_env(8 * 3, num_robots=3, seed=2, max_steps=30, num_pedestrians=10)
    controller = marl_crowd.make_controller("goal_seeking", env.world)
    ended_once, resets = torch.zeros(8, 3, dtype=torch.bool), 0
    obs = env.get_observations()["policy"]
    for _ in range(150):
        obs, _, dones, extras = env.step(controller(obs))
        obs = obs["policy"]
        result = extras["result"]
        ended_once |= result.terminated | result.truncated
        round_over = ended_once.all(dim=1)
        assert torch.equal(result.world_done, round_over)  # a world resets exactly when its round is over
        # robots of a world going on are never waiting; a round's end cuts off only robots still driving
        assert extras["log"]["/env/idle_rate"].item() == 0.0
        assert (dones.reshape(8, 3)[round_over]).all()
        ended_once[round_over] = False
        resets += int(round_over.sum())
    assert resets >= 8 * 2


@pytest.mark.parametrize("robot_model", ["single_integrator", "unicycle"])
def test_swap_scenarios_swap_the_robots_goals(robot_model):
    circle = marl_crowd.make_world(16, seed=0, scenario="circle_swap", num_robots=4, robot_model=robot_model)
    start, goal = circle.positions[:, :4], circle.goals[:, :4]
    torch.testing.assert_close(goal, start.roll(-2, dims=1), atol=1e-5, rtol=0)  # robot i heads for robot i+2's start
    torch.testing.assert_close(start.norm(dim=-1), torch.full((16, 4), 0.4 * 12.0))
    square = marl_crowd.make_world(16, seed=0, scenario="square_swap", num_robots=4, robot_model=robot_model)
    start, goal = square.positions[:, :4], square.goals[:, :4]
    torch.testing.assert_close(goal, start.view(16, 2, 2, 2).flip(2).reshape(16, 4, 2))  # pairs swap places
    torch.testing.assert_close(start[..., 1].abs(), torch.full((16, 4), 0.4 * 12.0))
    assert (start[..., 0].abs() <= 5.0).all()
    for world in (circle, square):
        gaps = torch.cdist(world.positions, world.positions) - world.radii[:, :, None] - world.radii[:, None]
        assert (gaps + torch.eye(world.num_agents) * 1e9).min() >= PLACEMENT_GAP - 1e-5


def test_observation_keeps_robot_slots_apart():
    kwargs = dict(num_robots=2, num_obstacles=3, num_robot_obstacles=1, **STILL_PEDESTRIAN)
    world = marl_crowd.make_world(1, **kwargs)
    # the other robot is farther than the pedestrian for robot 0, nearer for robot 1
    obs = world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [3.0, 0.0], [1.0, 0.0]]]),
        velocities=torch.tensor([[[0.0, 0.0], [-1.0, 0.0], [0.0, 0.5]]]),
        goals=torch.zeros(1, 3, 2),
    )
    slots = obs[0].reshape(2, -1)[:, 8:].reshape(2, 3, 6)
    pedestrian, empty = [1.0, 0.0, 0.0, 0.5, 0.4, 1.0], [0.0] * 6  # one pedestrian for two pedestrian slots
    torch.testing.assert_close(slots[0], torch.tensor([pedestrian, empty, [3.0, 0.0, -1.0, 0.0, 0.3, 1.0]]))
    torch.testing.assert_close(slots[1], torch.tensor([pedestrian, empty, [0.0, 0.0, 0.0, 0.0, 0.3, 1.0]]))
    parts = split_observation(obs.reshape(2, -1), world.layout)
    assert parts.robot_slots == slice(2, 3)
    # the safety layer predicts the robot slot with the robots' tighter GMM, the others with the pedestrians'
    gmm = obstacle_gmm(parts, ((0.6, 0.2, 0.2), PAPER_GMM_STDS, 0.3), ((0.6, 0.2, 0.2), ROBOT_GMM_STDS, 0.3))
    torch.testing.assert_close(gmm.stds[:, :2], torch.tensor(PAPER_GMM_STDS).expand(2, 2, 3))
    torch.testing.assert_close(gmm.stds[:, 2], torch.tensor(ROBOT_GMM_STDS).expand(2, 3))
    assert pytest.approx((0.05, 0.1, 0.1)) == ROBOT_GMM_STDS  # the pedestrians' (0.1, 0.2, 0.2) halved
    torch.testing.assert_close(gmm.means[0, 2, 0], torch.tensor([-1.0, 0.0]))
    # a layout written before the field existed means no robot slots
    old = {key: value for key, value in world.layout.to_dict().items() if key != "num_robot_obstacles"}
    assert ObservationLayout.from_dict(old).robot_slots == slice(3, 3)
    with pytest.raises(ValueError, match=r"num_robot_obstacles must be an integer in \[0, num_obstacles - 1\]"):
        marl_crowd.make_world(1, num_obstacles=2, num_robot_obstacles=2)


def head_on(controller_name, **options):
    """Two robots 6 m apart driving at each other (0.05 m off-axis, so that they can pass), no crowd
    in the way: the robots' episode records."""
    world = marl_crowd.make_world(
        1, num_robots=2, num_obstacles=2, num_robot_obstacles=1, max_steps=120, **STILL_PEDESTRIAN
    )
    obs = world.set_state(
        positions=torch.tensor([[[-3.0, 0.0], [3.0, 0.05], [0.0, 5.5]]]),
        goals=torch.tensor([[[3.0, 0.0], [-3.0, 0.05], [0.0, 5.5]]]),
        velocities=torch.zeros(1, 3, 2),
    )
    controller, log = marl_crowd.make_controller(controller_name, world, **options), EpisodeLog()
    while world.present[0, :2].any():
        result = world.step(controller(obs.reshape(2, -1)).reshape(1, 2, 2), torch.zeros(1, 1, 2))
        log.add(result.episodes)
        obs = result.observations
    return log.records()


def test_head_on_robots_pass_through_the_safety_layer_and_collide_without():
    unfiltered = head_on("goal_seeking")
    assert unfiltered.collision_robot.tolist() == [True, True] and not unfiltered.collision_pedestrian.any()
    for name in ("cvar_bf_qp", "cbf_qp"):
        filtered = head_on(name)
        assert not filtered.collision.any() and filtered.success.all(), name
        assert (filtered.min_clearance > 0).all()


def test_robot_and_pedestrian_collisions_are_counted_apart():
    world = marl_crowd.make_world(1, num_robots=3, **STILL_PEDESTRIAN)
    # robots 0 and 1 touch each other, robot 2 walks into the pedestrian
    world.set_state(
        positions=torch.tensor([[[0.0, 0.0], [0.8, 0.0], [0.0, 3.0], [0.0, 3.8]]]),
        goals=torch.tensor([[[-5.0, 0.0], [5.0, 0.0], [0.0, 5.0], [5.0, 5.0]]]),
        velocities=torch.zeros(1, 4, 2),
    )
    records = scripted(world, torch.tensor([[[1.5, 0.0], [-1.5, 0.0], [0.0, 1.5]]]), 1)[0].episodes
    assert records.robot.tolist() == [0, 1, 2] and records.collision.all()
    assert records.collision_robot.tolist() == [True, True, False]
    assert records.collision_pedestrian.tolist() == [False, False, True]
    metrics = summarize(records)
    assert metrics["collision_rate"] == 100.0 and metrics["collision_robot_rate"] == pytest.approx(200 / 3)
    assert metrics["collision_pedestrian_rate"] == pytest.approx(100 / 3)


def test_team_metrics_of_scripted_episodes():
    world = marl_crowd.make_world(2, num_robots=2, max_steps=6, **STILL_PEDESTRIAN)
    # goals 0.5 m and 0.8 m ahead are reached in 2 and 4 steps of 0.15 m, 0.65 m in 3; a still robot times out
    starts = torch.tensor([[[-3.0, 0.0], [3.0, 0.0], [5.0, 5.0]]]).repeat(2, 1, 1)
    goals = starts.clone()
    goals[:, :2] += torch.tensor([[[0.5, 0.0], [0.8, 0.0]], [[0.65, 0.0], [0.0, 4.0]]])
    world.set_state(positions=starts, goals=goals, velocities=torch.zeros(2, 3, 2))
    log = EpisodeLog()
    scripted(world, torch.tensor([[[1.5, 0.0], [1.5, 0.0]], [[1.5, 0.0], [0.0, 0.0]]]), 6, log)
    records = log.records()
    order = sorted(range(4), key=lambda i: (records.world[i].item(), records.robot[i].item()))
    assert records.success[order].tolist() == [True, True, True, False]
    assert records.time[order].tolist() == pytest.approx([0.2, 0.4, 0.3, 0.6])
    team = team_summary(records, num_robots=2)
    assert team == {"teams": 2, "team_success_rate": 50.0, "makespan": pytest.approx(0.4)}  # world 1's robot 1 failed
    assert summarize(records)["success_rate"] == 75.0
    with pytest.raises(ValueError, match="exactly one episode of each of the 2 robots"):
        team_summary(marl_crowd.EpisodeRecords.cat([records, records]), num_robots=2)


def test_evaluation_reports_team_metrics_and_never_respawns():
    result = evaluate("goal_seeking", seeds=1, episodes=4, num_robots=2, scenario="circle_swap", num_pedestrians=4)
    run = result["runs"][0]
    assert 0 <= run["team_success_rate"] <= run["success_rate"] <= 100
    assert run["collision_rate"] <= run["collision_robot_rate"] + run["collision_pedestrian_rate"]
    assert "Team SR (%)" in format_markdown([result]) and "Makespan (s)" in format_markdown([result])
    single = evaluate("goal_seeking", seeds=1, episodes=2, num_pedestrians=4)
    assert "Team SR" not in format_markdown([single])  # a single-robot table keeps the paper's columns
    with pytest.raises(ValueError, match="one episode per robot; respawn_robots must be off"):
        evaluate("goal_seeking", seeds=1, episodes=2, num_robots=2, respawn_robots=True)
    world = marl_crowd.make_world(1, num_robots=2, respawn_robots=True)
    with pytest.raises(ValueError, match="one episode per robot"):
        run_protocol(marl_crowd.make_controller("goal_seeking", world), [world])


def test_vec_env_respawns_robots_so_none_idles():
    def idle_rate(**options):
        env = marl_crowd.vec_env(8, num_robots=2, max_steps=60, scenario="random", seed=0, **options)
        rates = []
        for _ in range(90):
            obs = env.get_observations()["policy"].reshape(4, 2, -1)
            to_goal = obs[..., 2:4] - obs[..., 0:2]
            actions = 1.5 * to_goal / to_goal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
            actions[:, 1] = 0.0  # robot 1 of each world stands until its timeout
            rates.append(env.step(actions.reshape(8, 2))[3]["log"]["/env/idle_rate"].item())
        return env, sum(rates) / len(rates)

    env, rate = idle_rate()
    assert env.world.respawns_robots and rate == 0.0
    env, rate = idle_rate(respawn_robots=False)
    assert not env.world.respawns_robots and rate > 10.0  # robot 0 waits from its goal until robot 1 times out
    assert not marl_crowd.vec_env(4).world.respawns_robots  # one robot per world: the paper's episodes


def test_training_with_robot_slots_and_an_old_policy_file(tmp_path):
    from marl_crowd.policies.files import save_torch_file
    from marl_crowd.training import TrainConfig, export_run_policy, make_runner

    world = {
        "num_robots": 2,
        "num_pedestrians": 3,
        "num_obstacles": 2,
        "num_robot_obstacles": 1,
        "robot_gmm_stds": (0.02, 0.05, 0.05),
    }
    cfg = TrainConfig(method="cvar_bf", num_envs=8, steps_per_env=4, num_mini_batches=1, hidden_dims=(16,), world=world)
    runner, env = make_runner(cfg)
    runner.learn(1)
    actor = runner.alg.get_policy()
    assert env.world.respawns_robots  # the training default with several robots per world
    assert actor.robot_gmm_params == ([0.6, 0.2, 0.2], [0.02, 0.05, 0.05], 0.3)
    path = str(tmp_path / "policy.pt")
    export_run_policy(runner, env, cfg, path)
    policy = marl_crowd.make_controller(path, marl_crowd.make_world(2, **world))
    assert policy.actor.robot_gmm_params == actor.robot_gmm_params

    # a single-robot policy file written before robot slots existed: its layout lacks the field
    single = TrainConfig(method="ppo", num_envs=4, steps_per_env=4, num_mini_batches=1, hidden_dims=(16,))
    runner, env = make_runner(single)
    export_run_policy(runner, env, single, path, overwrite=True)
    data = torch.load(path, weights_only=False)
    del data["layout"]["num_robot_obstacles"]
    save_torch_file(data, path)
    controls = marl_crowd.make_controller(path, marl_crowd.make_world(3))(marl_crowd.make_world(3).reset()[:, 0])
    assert controls.shape == (3, 2)
