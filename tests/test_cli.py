"""Command lines: no prefix matching, one error line for a bad option or value, no traceback."""

import pytest

SCRIPTS = (
    "rollout",
    "evaluate",
    "view",
    "train",
    "plot_training",
    "train_pedestrians",
    "train_predictor",
    "train_pedestrians_rl",
    "reproduce",
    "export_onnx",
)


def run_failing(command, capsys, name, argv):
    with pytest.raises(SystemExit) as exit_info:
        command(name).main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2, err
    assert "Traceback" not in err and "usage:" not in err  # one error line, not the whole usage text
    lines = err.strip().splitlines()
    assert len(lines) == 2 and ".py: error: " in lines[0] and "--help" in lines[1], err
    return lines[0]


@pytest.mark.parametrize("name", SCRIPTS)
def test_unknown_and_abbreviated_options_are_errors(command, capsys, name):
    positional = {
        "evaluate": ["goal_seeking"],
        "plot_training": ["some_run"],
        "train_pedestrians": ["--out", "never_written.pt"],
        "train_pedestrians_rl": ["--out", "never_written.pt"],
        "export_onnx": ["policy.pt"],
    }.get(name, [])
    line = run_failing(command, capsys, name, [*positional, "--no-such-option", "1"])
    assert "--no-such-option" in line
    line = run_failing(command, capsys, name, [*positional, "--overwr"])  # a prefix of --overwrite
    assert "--overwr" in line


@pytest.mark.parametrize("name", ["rollout", "evaluate", "view", "train"])
def test_bad_world_values_name_the_option(command, capsys, name):
    positional = ["goal_seeking"] if name == "evaluate" else []
    line = run_failing(command, capsys, name, [*positional, "--num-pedestrians", "-1"])
    assert "num_pedestrians must be an integer >= 0" in line
    line = run_failing(command, capsys, name, [*positional, "--robot-model", "tank"])
    assert "robot_model must be one of" in line


@pytest.mark.parametrize("name", ["rollout", "evaluate", "view"])
def test_bad_controllers_are_one_line(command, capsys, name, tmp_path):
    argv = ["teleport"] if name == "evaluate" else ["--controller", "teleport"]
    assert "controller must be one of" in run_failing(command, capsys, name, argv)
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    argv = [str(empty)] if name == "evaluate" else ["--controller", str(empty)]
    assert f"{empty} is not a readable" in run_failing(command, capsys, name, argv)


def test_evaluate_checks_every_controller_before_the_first_episode(command, capsys, tmp_path):
    line = run_failing(
        command, capsys, "evaluate", ["goal_seeking", "cvar_bf_qp", "nope", "--out-dir", str(tmp_path / "out")]
    )
    assert "'nope'" in line and not (tmp_path / "out" / "metrics.md").exists()


def test_threads_option_sets_the_budget_before_any_work():
    import torch

    from marl_crowd.cli import make_parser
    from marl_crowd.threads import apply_threads

    try:
        make_parser("x").parse_args(["--threads", "1"])
        assert torch.get_num_threads() == 1
    finally:
        apply_threads(None)  # back to the load-following default


def shipped_policy_with(tmp_path, name, change):
    """A copy of a shipped policy whose state dict ``change`` altered, saved as ``tmp_path/name``."""
    import pathlib

    import torch

    shipped = pathlib.Path(__file__).resolve().parents[1] / "docs/reproduction/policies/ppo_single_integrator_s0.pt"
    data = torch.load(shipped, weights_only=True)
    change(data["state_dict"])
    torch.save(data, tmp_path / name)
    return str(tmp_path / name)


def _misfit(state):
    state["mlp.0.weight"] = state["mlp.0.weight"][:, :-1].clone()  # one input too few


def _nan_weight(state):
    state["mlp.2.weight"][0, 0] = float("nan")


@pytest.mark.parametrize("case", ["device", "v_max", "misfit", "nan_weights"])
def test_evaluate_setup_errors_are_one_line_and_leave_no_out_dir(command, capsys, tmp_path, case):
    import torch

    if case == "device" and torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    out = tmp_path / "new" / "eval"
    argv = {
        "device": ["goal_seeking", "--device", "cuda"],
        "v_max": ["goal_seeking", "--v-max", "inf"],
        "misfit": [shipped_policy_with(tmp_path, "misfit.pt", _misfit)],
        "nan_weights": [shipped_policy_with(tmp_path, "nan.pt", _nan_weight)],
    }[case]
    line = run_failing(command, capsys, "evaluate", [*argv, "--seeds", "1", "--episodes", "4", "--out-dir", str(out)])
    expected = {
        "device": ["device 'cuda' is not available"],
        "v_max": ["v_max", "inf"],
        "misfit": ["misfit.pt is not a readable robot policy"],
        "nan_weights": ["nan.pt", "NaN"],
    }[case]
    assert all(text in line for text in expected), line
    assert not (tmp_path / "new").exists()  # checked before any folder was made
