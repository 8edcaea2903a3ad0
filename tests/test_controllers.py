"""Robot controllers as plug-ins: the registry, import paths, the protocol, the observation schema."""

import math
import os
import re
import subprocess
import sys
import textwrap

import pytest
import torch

import marl_crowd
from marl_crowd.evaluation import run_protocol
from marl_crowd.policies.observation import ObservationLayout, robot_observations, split_observation
from marl_crowd.policies.robots import CONTROLLERS, Controller, FilteredGoalSeeking, GoalSeeking, register_controller
from marl_crowd.policies.robots.base import bind_worlds

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A controller defined outside the package: it stands still (so every episode times out) and
# counts its resets.
USER_MODULE = textwrap.dedent("""
    import torch

    class Stand:
        resets = 0

        def __init__(self, context, speed=0.0):
            self.layout, self.speed, self.safety_pass = context.layout, speed, None

        def __call__(self, observations):
            return torch.full((observations.shape[0], 2), self.speed)

        def reset(self, mask):
            Stand.resets += int(mask.sum())
""")


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "my_robot_controllers.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    sys.modules.pop("my_robot_controllers", None)


def test_registered_names_build_for_every_robot_model():
    assert {"goal_seeking", "p_control", "cbf_qp", "cvar_bf_qp"} <= set(marl_crowd.CONTROLLERS)
    for model in ("single_integrator", "unicycle"):
        world = marl_crowd.make_world(3, seed=0, robot_model=model, num_pedestrians=4)
        obs = world.reset().reshape(3, -1)
        for name in marl_crowd.CONTROLLERS:
            controller = marl_crowd.make_controller(name, world)
            bind_worlds(controller, [world])  # only the privileged oracle reads it
            controller.reset(torch.ones(3, dtype=torch.bool))
            controls = controller(obs)
            assert controls.shape == (3, 2) and torch.isfinite(controls).all()
            blind = ("goal_seeking", "p_control", "orca", "oracle")  # no safety layer to describe
            assert (controller.safety_pass is None) == (name in blind)


def test_controller_options_reach_the_filter_and_bad_ones_are_named():
    world = marl_crowd.make_world(2, num_pedestrians=3)
    controller = marl_crowd.make_controller("cvar_bf_qp", world, beta=0.2, alpha=2.0, solver="piqp")
    assert isinstance(controller, FilteredGoalSeeking)
    assert (controller.beta, controller.filter.config.alpha, controller.filter.config.solver) == (0.2, 2.0, "piqp")
    with pytest.raises(ValueError, match="alhpa"):
        marl_crowd.make_controller("cvar_bf_qp", world, alhpa=2.0)
    with pytest.raises(ValueError, match="no option.*speed.*heading_gain"):
        marl_crowd.make_controller("goal_seeking", world, speed=1.0)
    with pytest.raises(ValueError, match="beta is an option of cvar_bf_qp"):
        marl_crowd.make_controller("cbf_qp", world, beta=0.1)
    with pytest.raises(ValueError, match=r"beta must be in \(0, 1\)"):
        marl_crowd.make_controller("cvar_bf_qp", world, beta=1.5)


def test_goal_seeking_against_hand_computed_controls():
    layout = ObservationLayout(1, "world", "single_integrator")
    world = marl_crowd.make_world(1)
    controller = marl_crowd.make_controller("goal_seeking", world)
    obs = torch.zeros(2, layout.size)
    obs[0, :4] = torch.tensor([1.0, 1.0, 4.0, 5.0])  # goal 3-4-5 away
    obs[1, :4] = torch.tensor([0.0, 0.0, -2.0, 0.0])
    expected = torch.tensor([[0.6 * 1.5, 0.8 * 1.5], [-1.5, 0.0]])
    assert torch.allclose(controller(obs), expected)

    uni = marl_crowd.make_controller("goal_seeking", marl_crowd.make_world(1, robot_model="unicycle"), heading_gain=1.0)
    obs[:, 6] = torch.tensor([0.0, math.pi / 2])  # heading; errors atan2(4, 3) and pi / 2
    error = torch.tensor([math.atan2(4, 3), math.pi / 2])
    omega_max = uni.robot.omega_max
    expected = torch.stack([1.5 * torch.cos(error).clamp_min(0), error.clamp(-omega_max, omega_max)], dim=-1)
    assert torch.allclose(uni(obs), expected, atol=1e-6)


def test_import_path_controller_and_registration(user_module):
    world = marl_crowd.make_world(4, num_pedestrians=3, max_steps=5)
    controller = marl_crowd.make_controller("my_robot_controllers:Stand", world, speed=0.0)
    runs = run_protocol(controller, [world])
    assert runs[0]["timeout_rate"] == 100.0 and type(controller).resets == 4
    register_controller("stand", type(controller))
    try:
        assert "stand" in marl_crowd.CONTROLLERS
        assert type(marl_crowd.make_controller("stand", world)).__name__ == "Stand"
        with pytest.raises(ValueError, match="already registered"):
            register_controller("stand", type(controller))
    finally:
        CONTROLLERS.pop("stand")
    for bad, message in [
        ("my_robot_controllers:Nope", "has no attribute 'Nope'"),
        ("no_such_module_xyz:Thing", "cannot import module 'no_such_module_xyz'"),
        ("my_robot_controllers:", "must look like"),
    ]:
        with pytest.raises(ValueError, match=message):
            marl_crowd.make_controller(bad, world)


def test_a_controller_outside_the_package_runs_through_evaluate_script(user_module, tmp_path):
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(user_module), ROOT])}
    out = tmp_path / "results"
    done = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "scripts", "evaluate.py"),
            "my_robot_controllers:Stand",
            "goal_seeking",
            "--seeds",
            "2",
            "--episodes",
            "3",
            "--num-pedestrians",
            "2",
            "--max-steps",
            "20",
            "--out-dir",
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    table = (out / "metrics.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| my_robot_controllers:Stand |"))
    assert row.split("|")[4].strip() == "100.00 ± 0.00 {100.00, 100.00}"  # TR: it never moves


def test_protocol_errors_name_what_is_wrong():
    world = marl_crowd.make_world(2, num_pedestrians=2)

    class NoReset:
        safety_pass = None

        def __init__(self, context):
            pass

        def __call__(self, observations):
            return torch.zeros(observations.shape[0], 2)

    register_controller("no_reset", NoReset)
    try:
        with pytest.raises(TypeError, match="without reset"):
            marl_crowd.make_controller("no_reset", world)
    finally:
        CONTROLLERS.pop("no_reset")

    class ThreeControls(Controller):
        def __call__(self, observations):
            return torch.zeros(observations.shape[0], 3)

    with pytest.raises(ValueError, match=r"returned \(2, 3\).*shape \(N, 2\)"):
        run_protocol(ThreeControls(), [world], name="three")


def test_controller_takes_a_view_of_a_world():
    env = marl_crowd.parallel_env(num_pedestrians=3)
    observations, _ = env.reset(seed=0)
    controller = marl_crowd.make_controller("cbf_qp", env)
    action = controller(torch.as_tensor(observations["robot_0"])[None])[0].numpy()
    assert env.action_space("robot_0").contains(action)


def test_observation_writer_and_reader_agree_with_a_brute_force_reference():
    gen = torch.Generator().manual_seed(0)
    B, N, R, K = 3, 7, 2, 3
    positions = torch.rand(B, N, 2, generator=gen) * 8 - 4
    velocities, goals = torch.randn(B, N, 2, generator=gen), torch.randn(B, N, 2, generator=gen)
    headings, radii = torch.rand(B, N, generator=gen) * 6 - 3, 0.2 + torch.rand(B, N, generator=gen) * 0.3
    present = torch.rand(B, N, generator=gen) > 0.2
    layout = ObservationLayout(K, "world", "unicycle")
    obs = robot_observations(positions, velocities, headings, radii, goals, present, R, layout, sensing_radius=4.0)
    assert obs.shape == (B, R, layout.size)
    parts = split_observation(obs.reshape(B * R, -1), layout)
    for b in range(B):
        for r in range(R):
            i = b * R + r
            assert torch.equal(parts.position[i], positions[b, r]) and torch.equal(parts.goal[i], goals[b, r])
            assert torch.equal(parts.velocity[i], velocities[b, r]) and parts.heading[i] == headings[b, r]
            assert parts.radius[i] == radii[b, r]
            others = [
                j for j in range(N) if j != r and present[b, j] and (positions[b, j] - positions[b, r]).norm() <= 4.0
            ]
            others.sort(key=lambda j: float((positions[b, j] - positions[b, r]).norm()))
            nearest = others[:K]
            assert parts.obstacle_mask[i].tolist() == [True] * len(nearest) + [False] * (K - len(nearest))
            for slot, j in enumerate(nearest):
                assert torch.equal(parts.obstacle_pos[i, slot], positions[b, j])
                assert torch.equal(parts.obstacle_vel[i, slot], velocities[b, j])
                assert parts.obstacle_radius[i, slot] == radii[b, j]
            assert (parts.obstacle_pos[i, len(nearest) :] == 0).all()
    with pytest.raises(ValueError, match="needs 26"):
        split_observation(obs.reshape(B * R, -1)[:, :-1], layout)
    assert ObservationLayout.from_dict(layout.to_dict()) == layout


def test_observation_layout_rejects_what_this_code_cannot_read():
    with pytest.raises(ValueError, match="num_obstacles"):
        ObservationLayout(0, "world", "unicycle")
    with pytest.raises(ValueError, match="frame"):
        ObservationLayout(1, "body", "unicycle")
    with pytest.raises(ValueError, match="this code reads"):
        ObservationLayout.from_dict(
            {"num_obstacles": 1, "frame": "world", "robot_model": "unicycle", "robot_state_dim": 9, "obstacle_dim": 6}
        )


def test_goal_seeking_refuses_the_robot_frame():
    with pytest.raises(ValueError, match="observation_frame='world'"):
        marl_crowd.make_controller("goal_seeking", marl_crowd.make_world(1, observation_frame="robot"))
    assert isinstance(marl_crowd.make_controller("goal_seeking", marl_crowd.make_world(1)), GoalSeeking)


def test_controller_specs_with_options_in_brackets():
    from marl_crowd.policies.robots.registry import required_obstacles, split_spec

    assert split_spec("cvar_bf_qp[beta=0.2, solver=piqp,obstacles=all]") == (
        "cvar_bf_qp",
        {"beta": 0.2, "solver": "piqp", "obstacles": "all"},
    )
    assert split_spec("cbf_qp[obstacles=3]+sf[beta=0.2]") == ("cbf_qp[obstacles=3]+sf", {"beta": 0.2})
    assert required_obstacles("cbf_qp[obstacles=3]+sf[beta=0.2]") == 3 and required_obstacles("cbf_qp") is None
    with pytest.raises(ValueError, match="key=value"):
        split_spec("cbf_qp[alpha]")
    with pytest.raises(ValueError, match="obstacles must be an integer >= 1 or 'all'"):
        required_obstacles("cbf_qp[obstacles=0]")
    world = marl_crowd.make_world(2, num_pedestrians=3)
    controller = marl_crowd.make_controller("cvar_bf_qp[beta=0.2,alpha=1.5]", world)
    assert (controller.beta, controller.filter.config.alpha) == (0.2, 1.5)


def test_obstacles_option_asks_the_world_and_never_changes_the_episodes():
    from marl_crowd.evaluation import evaluate

    world = marl_crowd.make_world(2, num_pedestrians=5)
    with pytest.raises(ValueError, match="needs observations of 5 agents.*--num-obstacles 5"):
        marl_crowd.make_controller("cbf_qp[obstacles=all]", world)
    seeing_all = marl_crowd.make_controller(
        "cbf_qp[obstacles=all]", marl_crowd.make_world(2, num_pedestrians=5, num_obstacles=5)
    )
    assert seeing_all.layout.num_obstacles == 5
    plain = evaluate("goal_seeking", seeds=2, episodes=6, num_pedestrians=5)
    wide = evaluate("goal_seeking[obstacles=all]", seeds=2, episodes=6, num_pedestrians=5)
    assert wide["world"]["num_obstacles"] == 5 and "num_obstacles" not in plain["world"]
    assert [r["success_rate"] for r in wide["runs"]] == [r["success_rate"] for r in plain["runs"]]
    assert [r["avg_return"] for r in wide["runs"]] == [r["avg_return"] for r in plain["runs"]]


def test_p_control_nominal_against_hand_computed_controls():
    world = marl_crowd.make_world(1)
    controller = marl_crowd.make_controller("p_control", world)
    obs = torch.zeros(2, world.layout.size)
    obs[0, :4] = torch.tensor([0.0, 0.0, 3.0, 4.0])  # far: (2.95, 3.95) saturated at 1.5 m/s
    obs[1, :4] = torch.tensor([0.0, 0.0, 0.5, 0.03])  # near: (0.45, 0), the y offset inside the dead zone
    far = torch.tensor([2.95, 3.95]) * 1.5 / math.hypot(2.95, 3.95)
    assert torch.allclose(controller(obs), torch.stack([far, torch.tensor([0.45, 0.0])]), atol=1e-6)
    unicycle = marl_crowd.make_world(1, robot_model="unicycle")
    uni = marl_crowd.make_controller("p_control", unicycle)
    obs[1, 6] = math.pi / 2  # facing +y: the x velocity turns it, v = 0
    expected = torch.tensor([[far[0], min(far[1] / 0.2, math.pi / 2)], [0.0, -math.pi / 2]])
    assert torch.allclose(uni(obs), expected, atol=1e-6)
    assert isinstance(marl_crowd.make_controller("cbf_qp[nominal=p_control]", world).inner, type(controller))
    with pytest.raises(ValueError, match="nominal must be one of"):
        marl_crowd.make_controller("cbf_qp[nominal=pid]", world)


def test_reported_beta_counts_only_observed_slots():
    from marl_crowd.evaluation import evaluate

    summary = evaluate("cvar_bf_qp", seeds=1, episodes=4, num_pedestrians=1, num_obstacles=3)["summary"]
    assert summary["mean_beta"]["mean"] == pytest.approx(0.1)  # one pedestrian in three slots: still beta


def test_controller_benchmark_runs(command, capsys):
    command("bench_controllers").main(
        ["--names", "cbf_qp", "orca[obstacles=all]", "--batch", "8", "--repeats", "1", "--warmup", "1"]
    )
    rows = [
        line
        for line in capsys.readouterr().out.splitlines()
        if line.startswith("| cbf_qp |") or line.startswith("| orca[obstacles=all] |")
    ]
    assert len(rows) == 2 and all(float(cell) > 0 for row in rows for cell in row.strip("|").split("|")[1:])


def test_an_import_path_finds_a_module_in_the_current_folder(tmp_path, monkeypatch):
    (tmp_path / "cwd_robot_controllers.py").write_text(USER_MODULE)
    monkeypatch.chdir(tmp_path)
    path_before = list(sys.path)
    try:
        world = marl_crowd.make_world(2, num_pedestrians=2, max_steps=3)
        controller = marl_crowd.make_controller("cwd_robot_controllers:Stand", world)
        assert type(controller).__module__ == "cwd_robot_controllers"
        assert sys.path == path_before  # the folder was importable only while the module was imported
    finally:
        sys.modules.pop("cwd_robot_controllers", None)
    # a script, whose own folder heads sys.path, finds it there too: no PYTHONPATH for the user's module
    (tmp_path / "cwd_script_controllers.py").write_text(USER_MODULE)
    env = {**os.environ, "PYTHONPATH": ROOT}
    done = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "scripts", "rollout.py"),
            "--controller",
            "cwd_script_controllers:Stand",
            "--episodes",
            "2",
            "--num-pedestrians",
            "2",
            "--max-steps",
            "5",
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "| TR | 100.00 % |" in done.stdout.splitlines(), done.stdout  # it stood still


@pytest.mark.parametrize(
    "spec, option",
    [
        ("cvar_bf_qp[beta=abc]", "beta"),
        ("cvar_bf_qp[alpha=x]", "alpha"),
        ("cvar_bf_qp[polygon_sides=x]", "polygon_sides"),
        ("cbf_qp[delta_r=x]", "delta_r"),
        ("goal_seeking[heading_gain=x]", "heading_gain"),
        ("p_control[dead_zone=x]", "dead_zone"),
        ("adaptive_cvar_bf[cone_rate=x]", "cone_rate"),
        ("goal_seeking+sf[beta=x]", "beta"),
        ("cvar_bf_qp[solver=piqp,beta=x]", "beta"),
    ],
)
def test_text_where_a_number_is_needed_names_the_option(spec, option):
    world = marl_crowd.make_world(1, num_pedestrians=2)
    base, _, inside = spec.rpartition("[")
    value = dict(item.split("=") for item in inside[:-1].split(","))[option]
    with pytest.raises(
        ValueError,
        match=rf"^controller '{re.escape(base)}': option {option} must be a number, "
        rf"got '{value}'$",
    ):
        marl_crowd.make_controller(spec, world)


def test_the_baselines_refuse_a_risk_of_their_own():
    world = marl_crowd.make_world(1, num_pedestrians=2)
    for name in ("cvar_bf_qp[risk=deterministic]", "cbf_qp[risk=cvar]"):
        with pytest.raises(ValueError, match=r"^risk is not an option of cvar_bf_qp or cbf_qp"):
            marl_crowd.make_controller(name, world)


def test_a_bad_controller_option_is_one_error_line_of_a_script():
    done = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "scripts", "rollout.py"),
            "--controller",
            "cvar_bf_qp[beta=abc]",
            "--episodes",
            "2",
            "--num-pedestrians",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.splitlines() == [
        "rollout.py: error: controller 'cvar_bf_qp': option beta must be a number, got 'abc'",
        "(see rollout.py --help for the options)",
    ]
