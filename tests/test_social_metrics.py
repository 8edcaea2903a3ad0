"""The social-navigation metrics (docs/metrics.md) against hand-computed episodes, and their tables."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import marl_crowd
from marl_crowd.evaluation import evaluate, format_markdown
from marl_crowd.metrics import EPISODE_METRICS, SOCIAL_METRICS, EpisodeLog
from marl_crowd.rules.social import PERSONAL_SPACE, pedestrian_proximity

DT = 0.1


def episode(world, controls, positions, goals, **state):
    """Play one scripted episode of robot 0 of a one-world batch: ``controls(k)`` (R, 2) at step k.
    Returns its record (the first robot's) and the robot-and-pedestrian states after each step."""
    world.reset()
    world.set_state(positions=torch.tensor([positions]), goals=torch.tensor([goals]), **state)
    trace = []
    for k in range(world.config.max_steps):
        result = world.step(torch.tensor([controls(k)], dtype=torch.float32))
        trace.append((world.positions[0].clone(), world.velocities[0].clone()))
        if len(result.episodes):
            return result.episodes, trace
    raise AssertionError("the episode did not end")


def empty_world(**options):
    options = {"num_pedestrians": 0, "scenario": "random", "motion_noise": False, "max_steps": 100, **options}
    return marl_crowd.make_world(1, **options)


@pytest.mark.parametrize("path", ["batched", "fused"])
def test_a_straight_line_robot_in_an_empty_world(path):
    """From rest at 1 m/s along x to a goal 3 m away, reached after T steps of 0.1 m: efficiency 1,
    no turning, no intrusion, no collision course; one acceleration (10 m/s^2 at the first step) and
    one jerk (-100 m/s^3 at the second), none after. The fused path needs a crowd to drive: one
    pedestrian walks away, 50 m off."""
    if path == "batched":
        world, positions, goals = empty_world(step_path=path), [[0.0, 0.0]], [[3.0, 0.0]]
    else:
        world = empty_world(step_path=path, num_pedestrians=1)
        positions, goals = [[0.0, 0.0], [-50.0, 0.0]], [[3.0, 0.0], [-90.0, 0.0]]
    record, trace = episode(world, lambda k: [[1.0, 0.0]], positions, goals)
    assert world._fused is not None or path == "batched"
    T = len(trace)
    assert bool(record.success[0])
    assert record.path_length[0].item() == pytest.approx(0.1 * T, rel=1e-5)
    assert record.path_efficiency[0].item() == pytest.approx(1.0, abs=1e-6)
    assert record.path_irregularity[0].item() == 0.0
    assert record.acceleration[0].item() == pytest.approx(10.0 / T, rel=1e-5)
    assert record.jerk[0].item() == pytest.approx(100.0**2 / (T - 1), rel=1e-5)
    assert record.personal_space_intrusion[0].item() == 0.0
    assert record.time_to_collision_min[0].item() == math.inf
    assert math.isnan(record.pedestrian_disturbance[0].item())  # not measured


def test_a_constant_acceleration_has_no_jerk_and_its_acceleration():
    """Velocity commands ramping by 0.05 m/s a step from rest: a = 0.5 m/s^2 at every step, jerk 0;
    the path after 10 steps is 0.005 * (1 + ... + 10) m, its efficiency 1 (a timeout: path metrics
    are the record's all the same)."""
    world = empty_world(max_steps=10)
    record, _ = episode(world, lambda k: [[0.05 * (k + 1), 0.0]], [[0.0, 0.0]], [[8.0, 0.0]])
    assert bool(record.timeout[0])
    assert record.acceleration[0].item() == pytest.approx(0.5, rel=1e-5)
    assert record.jerk[0].item() == pytest.approx(0.0, abs=1e-6)
    assert record.path_length[0].item() == pytest.approx(0.005 * 55, rel=1e-5)
    assert record.path_efficiency[0].item() == pytest.approx(1.0, abs=1e-6)


def test_driving_away_from_the_goal_is_pi_of_irregularity():
    """Every step's motion points straight away from the goal: the mean heading error is pi."""
    world = empty_world(max_steps=5)
    record, _ = episode(world, lambda k: [[-1.0, 0.0]], [[0.0, 0.0]], [[3.0, 0.0]])
    assert record.path_irregularity[0].item() == pytest.approx(math.pi, rel=1e-6)
    # standing still: no step moves, the irregularity is undefined; no path, no efficiency
    record, _ = episode(world, lambda k: [[0.0, 0.0]], [[0.0, 0.0]], [[3.0, 0.0]])
    assert record.path_length[0].item() == 0.0
    assert math.isnan(record.path_irregularity[0].item()) and math.isnan(record.path_efficiency[0].item())


def test_time_to_collision_and_intrusion_by_hand():
    """A robot (r = 0.3 m) at the origin, standing; pedestrians (r = 0.3 m) at known places and speeds."""
    robot = torch.zeros(1, 1, 2), torch.zeros(1, 1, 2), torch.full((1, 1), 0.3)
    cases = [  # (position, velocity) of the pedestrian -> time to collision (s), inside the personal space
        (([3.0, 0.0], [-1.0, 0.0]), (2.4, False)),  # head on at 1 m/s: (3 - 0.6) / 1
        (([5.0, 0.3], [-2.0, 0.0]), ((5.0 - math.sqrt(0.6**2 - 0.3**2)) / 2.0, False)),
        (([3.0, 0.0], [1.0, 0.0]), (math.inf, False)),  # moving away
        (([3.0, 0.7], [-1.0, 0.0]), (math.inf, False)),  # passes 0.1 m clear
        (([0.0, 1.0], [0.0, 0.0]), (math.inf, True)),  # 0.4 m apart, edge to edge: inside 0.45 m
        (([0.0, 1.1], [0.0, 0.0]), (math.inf, False)),  # 0.5 m: outside
        (([0.5, 0.0], [1.0, 0.0]), (0.0, True)),  # overlapping now
    ]
    for (position, velocity), (ttc, inside) in cases:
        got_ttc, got_inside = pedestrian_proximity(
            *robot, torch.tensor([[position]]), torch.tensor([[velocity]]), torch.full((1, 1), 0.3),
            torch.ones(1, 1, dtype=torch.bool),
        )  # fmt: skip
        assert got_ttc.item() == pytest.approx(ttc, rel=1e-5), (position, velocity)
        assert bool(got_inside) is inside, (position, velocity)
    absent = pedestrian_proximity(
        *robot, torch.tensor([[[0.5, 0.0]]]), torch.tensor([[[-1.0, 0.0]]]), torch.full((1, 1), 0.3),
        torch.zeros(1, 1, dtype=torch.bool),
    )  # fmt: skip
    assert absent[0].item() == math.inf and not bool(absent[1])  # an absent pedestrian is no one


@pytest.mark.parametrize("path", ["batched", "fused"])
def test_intrusion_and_time_to_collision_of_a_passing_pedestrian(path):
    """A pedestrian walks past along x, 0.9 m off the robot's start (a 0.2 m gap); the robot first
    steps towards its line (on a collision course for a while), then back, then stands. The intrusion
    and the minimum TTC match an independent computation (float64) from the states after each step."""
    world = marl_crowd.make_world(
        1, num_pedestrians=1, scenario="random", motion_noise=False, max_steps=60, step_path=path
    )
    record, trace = episode(
        world,
        lambda k: [[0.0, 0.5 if k < 5 else -0.5 if k < 10 else 0.0]],
        [[0.0, 0.0], [3.0, 0.9]],
        [[0.0, 8.0], [-30.0, 0.9]],
        velocities=torch.tensor([[[0.0, 0.0], [-1.0, 0.0]]]),
        preferred_speeds=torch.tensor([[1.5, 1.0]]),
    )
    contact = world.config.robot.radius + world.config.pedestrians.radius
    inside, ttcs = 0, []
    for positions, velocities in trace:
        d, u = (positions[1] - positions[0]).double(), (velocities[1] - velocities[0]).double()
        inside += float(d.norm()) - contact < PERSONAL_SPACE
        a, b, c = float(u @ u), float(d @ u), float(d @ d) - contact**2
        disc = b * b - a * c
        ttcs.append(0.0 if c <= 0 else (-b - math.sqrt(disc)) / a if b < 0 and disc >= 0 else math.inf)
    assert 0 < inside < len(trace)  # the pedestrian comes within the personal space, for a while
    assert record.personal_space_intrusion[0].item() == pytest.approx(100.0 * inside / len(trace))
    assert 0 < min(ttcs) < math.inf
    assert record.time_to_collision_min[0].item() == pytest.approx(min(ttcs), rel=1e-4)


def test_time_to_collision_of_a_pedestrian_walking_at_the_robot():
    """Head on, 3 m apart centre to centre, the pedestrian at its 1 m/s: the first step's TTC is its
    gap after the step over 1 m/s, the smallest the episode sees until they touch (then 0)."""
    world = marl_crowd.make_world(1, num_pedestrians=1, scenario="random", motion_noise=False, max_steps=8)
    record, trace = episode(
        world,
        lambda k: [[0.0, 0.0]],
        [[0.0, 0.0], [3.0, 0.0]],
        [[0.0, 5.0], [-30.0, 0.0]],
        velocities=torch.tensor([[[0.0, 0.0], [-1.0, 0.0]]]),
        preferred_speeds=torch.tensor([[1.5, 1.0]]),
    )
    positions, velocities = trace[-1]
    gap = float((positions[1] - positions[0]).norm()) - 0.7
    assert record.time_to_collision_min[0].item() == pytest.approx(gap / -float(velocities[1, 0]), rel=1e-4)


def scripted_crossing(measure: bool, react: bool, path: str = "batched"):
    """A robot standing in the way of a pedestrian walking at it (its goal beyond the robot)."""
    world = marl_crowd.make_world(
        1,
        num_pedestrians=3,
        scenario="random",
        max_steps=40,
        measure_disturbance=measure,
        pedestrians_react_to_robots=react,
        step_path=path,
        seed=4,
    )
    record, trace = episode(
        world,
        lambda k: [[0.0, 0.0]],
        [[0.0, 0.0], [2.5, 0.1], [-3.0, 3.0], [3.0, -3.0]],
        [[0.0, 5.0], [-4.0, 0.1], [3.0, 3.0], [-3.0, -3.0]],
    )
    return record, trace


@pytest.mark.parametrize("path", ["batched", "fused"])
def test_pedestrian_disturbance(path):
    """Pedestrians that ignore the robot are not disturbed (0, exactly: the copy draws the same noise);
    reacting ones are; measuring changes nothing of the world; unmeasured, the disturbance is NaN."""
    ignored, _ = scripted_crossing(True, False, path)
    assert ignored.pedestrian_disturbance[0].item() == 0.0
    reacting, trace = scripted_crossing(True, True, path)
    unmeasured, same_trace = scripted_crossing(False, True, path)
    assert reacting.pedestrian_disturbance[0].item() > 0.01
    assert math.isnan(unmeasured.pedestrian_disturbance[0].item())
    assert len(trace) == len(same_trace)
    for (p, v), (q, u) in zip(trace, same_trace, strict=True):
        assert torch.equal(p, q) and torch.equal(v, u)


def test_the_run_metrics_average_as_documented():
    """Path metrics over successful episodes, the others over all; TTC over the finite ones."""
    world = empty_world(max_steps=5)
    log = EpisodeLog()
    for control, goal in (([1.0, 0.0], [0.3, 0.0]), ([-1.0, 0.0], [3.0, 0.0])):  # a success, then a timeout
        record, _ = episode(world, lambda k, c=control: [c], [[0.0, 0.0]], [goal])
        log.add(record)
    records = log.records()
    assert records.success.tolist() == [True, False]
    assert SOCIAL_METRICS["path_irregularity"].compute(records) == pytest.approx(0.0)  # the timeout's pi left out
    expected = float(records.acceleration.double().mean())
    assert SOCIAL_METRICS["acceleration"].compute(records) == pytest.approx(expected)
    assert math.isnan(SOCIAL_METRICS["time_to_collision_min"].compute(records))  # never on a collision course
    assert math.isnan(SOCIAL_METRICS["pedestrian_disturbance"].compute(records))
    assert all(EPISODE_METRICS.resolve(name) is metric for name, metric in SOCIAL_METRICS.items())


def test_evaluate_reports_the_social_metrics_in_its_tables():
    result = evaluate("goal_seeking", seeds=1, episodes=2, metrics=tuple(SOCIAL_METRICS), max_steps=40)
    run = result["runs"][0]
    assert set(SOCIAL_METRICS) <= set(run) and 0 <= run["personal_space_intrusion"] <= 100
    table = format_markdown([result])
    assert "Path eff." in table and "PS intrusion (%)" in table and "Jerk (m^2/s^6)" in table
    # a result saved without them (every committed one) shows a dash beside a new one
    old = {key: value for key, value in result.items() if key not in ("metrics",)}
    old["summary"] = {k: v for k, v in result["summary"].items() if k not in SOCIAL_METRICS}
    assert "| – |" in format_markdown([result, {**old, "controller": "old"}])


def test_measure_disturbance_must_be_a_bool():
    with pytest.raises(ValueError, match="measure_disturbance"):
        marl_crowd.make_world(1, measure_disturbance=1)


def test_the_training_log_and_the_pettingzoo_info_carry_them():
    """TensorBoard gets each defined value under /social/ (standing still: no path, so no efficiency);
    a PettingZoo robot's episode info has those its episode defines."""
    env = marl_crowd.vec_env(4, max_steps=3, num_pedestrians=2)
    for _ in range(3):
        _, _, dones, extras = env.step(torch.zeros(4, 2))
    log = extras["log"]
    assert dones.all() and log["/social/path_length"].tolist() == [0.0] * 4
    assert "/social/path_efficiency" not in log and "/social/pedestrian_disturbance" not in log
    assert all(torch.isfinite(value).all() for value in log.values())
    parallel = marl_crowd.parallel_env(max_steps=2)
    parallel.reset(seed=0)
    for _ in range(2):
        _, _, _, _, infos = parallel.step({"robot_0": np.zeros(2)})
    defined = set(SOCIAL_METRICS) - {"pedestrian_disturbance", "path_efficiency", "path_irregularity"}
    assert defined <= set(infos["robot_0"]["episode"])
    assert "pedestrian_disturbance" not in infos["robot_0"]["episode"]


def test_the_reproduction_report_shows_the_cells_that_recorded_them(tmp_path):
    """A cell saved before the social metrics existed is left out (the committed ones); one with them
    is a row; with none, the section says so."""
    from marl_crowd.reproduction import experiment as ex
    from marl_crowd.reproduction.report import social_table
    from marl_crowd.reproduction.store import ResultStore

    store = ResultStore(str(tmp_path))
    assert "No evaluation cell has recorded the social metrics yet" in social_table(store)[0]
    paper = {"success_rate": {"mean": 50.0, "std": 1.0, "runs": 2}}
    social = {name: {"mean": 0.5, "std": 0.25, "runs": 2} for name in SOCIAL_METRICS}
    for row, summary in (("cbf_qp", paper), ("orca", {**paper, **social})):
        store.write(ex.Cell("eval", "unicycle", row=row, case="default"), {"x": 1}, {"summary": summary})
    text, data = social_table(store)
    assert list(data) == ["unicycle/orca"] and "| Opt. | ORCA | 0.50 ± 0.25 |" in text
    assert "CBF-QP" not in text and "single integrator" not in text


def test_evaluate_social_switch_adds_them_once_and_measures_the_disturbance_on_request(tmp_path, capsys):
    from marl_crowd.commands import evaluate as command

    common = ["goal_seeking", "--seeds", "1", "--episodes", "2", "--max-steps", "30", "--social"]
    (result,) = command.main([*common, "--metric", "jerk", "--out-dir", str(tmp_path / "a")])
    assert list(result["metrics"]) == ["jerk", *(name for name in SOCIAL_METRICS if name != "jerk")]  # jerk once
    assert math.isnan(result["runs"][0]["pedestrian_disturbance"])
    header = (tmp_path / "a" / "metrics.csv").read_text().splitlines()[0]
    assert "path_efficiency" in header and "jerk (m^2/s^6)" in header
    flags = ["--pedestrians-react-to-robots", "true", "--measure-disturbance", "true"]
    (measured,) = command.main([*common, *flags, "--out-dir", str(tmp_path / "b")])
    assert measured["runs"][0]["pedestrian_disturbance"] >= 0.0
    assert "Ped. disturbance (m/s)" in capsys.readouterr().out


def test_a_differentiable_step_keeps_no_graph_in_the_sums():
    """Controls that need gradients take the batched step; the episode's sums hold no autograd graph."""
    world = empty_world(num_pedestrians=2)
    world.reset()
    controls = torch.ones(1, 1, 2, requires_grad=True)
    result = world.step(controls)
    assert result.rewards.requires_grad or world.positions.requires_grad  # the step itself is differentiable
    assert not world.social.requires_grad


@pytest.mark.parametrize(
    "options",
    [
        {"num_robots": 2, "scenario": "random", "pedestrians_react_to_robots": True},
        {"robot_model": "unicycle", "pedestrian_policy": "orca"},
        {"num_pedestrians": 29, "arena_size": 14.0, "measure_disturbance": True, "pedestrians_react_to_robots": True},
    ],
)
def test_the_torch_sums_equal_the_kernels(options, monkeypatch):
    """The batched step runs the twin's kernel on CPU worlds; its broadcast torch ops (other devices) give
    the same sums, bit for bit, over whole episodes of random controls."""
    from marl_crowd.rules.social import SOCIAL

    runs = []
    for kernel in (True, False):
        monkeypatch.setattr(SOCIAL, "kernel_on_cpu", kernel)
        world = marl_crowd.make_world(3, seed=5, step_path="batched", max_steps=60, **options)
        noise = torch.Generator().manual_seed(1)
        world.reset()
        sums = []
        for _ in range(80):
            actions = (torch.rand(3, world.num_robots, 2, generator=noise) * 2 - 1) * 2.0
            result = world.step(actions)
            sums.append(world.social.clone())
            if bool(result.world_done.any()):
                world.reset(result.world_done)
        runs.append(sums)
    for step, (a, b) in enumerate(zip(*runs, strict=True)):
        assert torch.equal(a, b), (step, (a - b).abs().nan_to_num().max())


def test_the_parallel_twin_sums_what_the_serial_kernel_sums():
    """Worlds in parallel (from PARALLEL_MIN_BATCH worlds) give the serial kernel's sums bit for bit:
    600 worlds of 2 robots among 6 pedestrians, random states, some robots inactive and some agents absent."""
    from marl_crowd.rules.numerics import float32s
    from marl_crowd.rules.social import COLUMNS, social_kernel, social_kernel_parallel

    rng = np.random.default_rng(0)
    B, R, N = 600, 2, 8
    f32 = lambda *shape: rng.standard_normal(shape).astype(np.float32)  # noqa: E731
    arrays = (
        f32(B, N, 2) * 3,
        f32(B, N, 2) * 3,
        f32(B, N, 2),
        f32(B, N, 2),
        f32(B, R, 2) * 3,
        np.full((B, N), 0.3, dtype=np.float32),
        rng.random((B, N)) > 0.2,
        rng.integers(0, 5, (B, R)),
        rng.random((B, R)) > 0.3,
        rng.random(B).astype(np.float32),
        float32s(10.0, PERSONAL_SPACE),
    )
    before = np.abs(f32(B, R, COLUMNS))
    sums = [before.copy(), before.copy()]
    social_kernel(*arrays, sums[0])
    social_kernel_parallel(*arrays, sums[1])
    assert np.array_equal(sums[0], sums[1])
    active = arrays[8]
    assert (sums[0] != before).any(axis=-1)[active].all()  # every active robot's sums moved
    assert np.array_equal(sums[0][~active], before[~active])  # and no inactive one's
