"""Loading a file never runs code from it: a pickle whose ``__reduce__`` would create a marker file
is refused, bare, hidden in a genuine policy's metadata and as a run's last checkpoint, by every
loader and every script that reads a file the user names, with one error line naming the file;
weights that are not finite or do not fit the file's architecture are refused at load."""

import os
import shutil
import subprocess
import sys

import pytest
import torch

from marl_crowd import make_world
from marl_crowd.controllers import make_controller
from marl_crowd.policies.actors.export import load_policy, read_policy_file
from marl_crowd.policies.files import UnreadableFileError, UnsafeFileError, read_torch_file
from marl_crowd.policies.pedestrians import LearnedPedestrian, PedestrianNet, PedestrianObservationSpec
from marl_crowd.policies.prediction import read_predictor_file
from marl_crowd.reproduction.run import ship_policy
from marl_crowd.training import TrainConfig, make_runner, read_checkpoint, save_config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHIPPED = os.path.join(ROOT, "docs", "reproduction", "policies", "ppo_single_integrator_s0.pt")
TINY = {
    "method": "ppo",
    "num_envs": 4,
    "steps_per_env": 4,
    "num_mini_batches": 1,
    "num_learning_epochs": 1,
    "hidden_dims": (8,),
    "world": {"num_pedestrians": 2},
}
REFUSED = "holds objects other than tensors and plain containers"


class RunsCommand:
    """Unpickling this calls ``os.system(command)``."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return os.system, (self.command,)


class OpensFile:
    """Unpickling this calls ``open(path, "w")``: creates the file without any import."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return open, (self.path, "w")


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """{name: path} of the malicious files (and "marker", the file any of them would create), a
    genuine run with a good first and a malicious last checkpoint ("run"), and a policy file."""
    folder = tmp_path_factory.mktemp("malicious")
    marker = str(folder / "MARKER")
    payload = RunsCommand(f"touch {marker}")
    paths = {
        "marker": marker,
        **{name: str(folder / f"{name}.pt") for name in ("bare", "opens", "hidden", "nested", "raw_pickle")},
    }
    torch.save(payload, paths["bare"])
    torch.save({"format": "marl_crowd.robot_policy", "payload": OpensFile(marker)}, paths["opens"])
    policy = torch.load(SHIPPED, weights_only=True)
    torch.save({**policy, "metadata": {**policy["metadata"], "note": payload}}, paths["hidden"])
    torch.save({**policy, "actor_cfg": {**policy["actor_cfg"], "distribution_cfg": payload}}, paths["nested"])
    import pickle

    with open(paths["raw_pickle"], "wb") as f:  # a plain pickle, not torch.save's zip
        pickle.dump(payload, f, protocol=2)

    run = folder / "run"
    run.mkdir()
    cfg = TrainConfig(**TINY)
    runner, _ = make_runner(cfg)
    runner.save(str(run / "model_0.pt"))
    save_config(cfg, str(run))
    checkpoint = torch.load(run / "model_0.pt", weights_only=True)  # what training saves reads safely
    torch.save({**checkpoint, "iter": 1, "infos": {**checkpoint["infos"], "note": payload}}, run / "model_1.pt")
    paths["run"], paths["checkpoint"] = str(run), str(run / "model_1.pt")
    return paths


def test_the_payload_is_real(tmp_path):
    # what every test below guards against: an unguarded load creates the marker
    for payload in (RunsCommand(f"touch {tmp_path / 'ran'}"), OpensFile(str(tmp_path / "opened"))):
        torch.save({"metadata": payload}, tmp_path / "p.pt")
        torch.load(tmp_path / "p.pt", weights_only=False)
    assert (tmp_path / "ran").exists() and (tmp_path / "opened").exists()


def in_process_loaders(files):
    world = make_world(1, seed=0, robot_model="single_integrator", num_pedestrians=2)
    return {
        "read_torch_file": lambda path: read_torch_file(path, "robot policy"),
        "read_policy_file": read_policy_file,
        "load_policy": load_policy,
        "make_controller": lambda path: make_controller(path, world),
        "read_checkpoint": read_checkpoint,
        "ship_policy": lambda path: ship_policy(path, path + ".shipped"),
        "read_predictor_file": read_predictor_file,
        "learned_pedestrian": LearnedPedestrian.from_checkpoint,
    }


@pytest.mark.parametrize("name", ["bare", "opens", "hidden", "nested", "raw_pickle", "checkpoint"])
def test_no_loader_runs_a_pickled_call(files, name):
    for loader_name, loader in in_process_loaders(files).items():
        with pytest.raises(UnsafeFileError) as caught:
            loader(files[name])
        message = str(caught.value)
        assert message.startswith(f"{files[name]} is not a readable") and REFUSED in message, (loader_name, message)
        assert "\n" not in message
        assert not os.path.exists(files["marker"]), loader_name
        assert not os.path.exists(files[name] + ".shipped")
    assert "(posix.system)" in str(caught.value) or "(io.open)" in str(caught.value)  # what it would have called


@pytest.fixture
def run_script(command, capsys, monkeypatch, tmp_path):
    """``run(script, argv, own_process)`` in ``tmp_path`` -> (exit status, stderr): in a process of
    its own, or the script's main() in this one (quicker, and a payload would run there just the same)."""

    def run(script, argv, own_process):
        if own_process:
            env = {**os.environ, "MARL_CROWD_THREADS": "1"}
            done = subprocess.run(
                [sys.executable, os.path.join(ROOT, "scripts", f"{script}.py"), *argv],
                env=env,
                cwd=tmp_path,
                capture_output=True,
                text=True,
                timeout=120,
            )
            return done.returncode, done.stderr
        monkeypatch.chdir(tmp_path)
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_info:
            command(script).main(argv)
        return exit_info.value.code, capsys.readouterr().err

    return run


def assert_one_error_line(code, stderr, prog, *expected):
    """``prog: error: ...`` (all of ``expected`` in it) and the parser's hint line; ``prog`` None:
    any script's name (in this process argparse names it after pytest's argv)."""
    lines = stderr.strip().splitlines()
    assert code not in (0, None) and "Traceback" not in stderr, stderr
    assert len(lines) == 2 and "--help" in lines[1], stderr
    assert lines[0].startswith(f"{prog}: error: " if prog else "") and ".py: error: " in lines[0], stderr
    assert all(text in lines[0] for text in expected), lines[0]


# (script, malicious file, its arguments, in a process of its own)
SCRIPT_CASES = [
    ("evaluate", "hidden", lambda path, out: [path, "--episodes", "1", "--seeds", "1", "--out-dir", out], True),
    ("evaluate", "bare", lambda path, out: [path, "--episodes", "1", "--seeds", "1", "--out-dir", out], False),
    ("rollout", "hidden", lambda path, out: ["--controller", path, "--episodes", "1", "--num-pedestrians", "2"], False),
    ("view", "hidden", lambda path, out: ["--controller", path, "--record", os.path.join(out, "episode.npz")], True),
    ("train", "run", lambda path, out: ["--resume", path, "--iterations", "1"], True),
    (
        "evaluate_checkpoints",
        "run",
        lambda path, out: [path, "--seeds", "1", "--episodes", "1", "--out-dir", out],
        False,
    ),
    (
        "train",
        "bare",
        lambda path, out: [
            "--run-dir",
            os.path.join(out, "run"),
            "--method",
            "crowdnav_inferred",
            "--predictor",
            path,
            "--num-envs",
            "2",
            "--iterations",
            "1",
        ],
        False,
    ),
]


@pytest.mark.parametrize(
    "script, name, argv, own_process", SCRIPT_CASES, ids=[f"{s}-{n}" for s, n, _, _ in SCRIPT_CASES]
)
def test_scripts_refuse_a_malicious_file_in_one_line(files, tmp_path, run_script, script, name, argv, own_process):
    out = str(tmp_path / "out")
    with open(files["checkpoint"], "rb") as f:
        checkpoint = f.read()
    code, stderr = run_script(script, argv(files[name], out), own_process)
    refused = files["checkpoint"] if name == "run" else files[name]
    assert_one_error_line(
        code, stderr, f"{script}.py" if own_process else None, f"{refused} is not a readable", REFUSED
    )
    assert not os.path.exists(files["marker"])
    assert not [name for _, _, names in os.walk(out) for name in names]  # nothing written: no metrics, recording, run
    with open(files["checkpoint"], "rb") as f:  # the refused checkpoint is kept for the user to look at
        assert f.read() == checkpoint
    assert sorted(n for n in os.listdir(files["run"]) if n.endswith(".pt")) == ["model_0.pt", "model_1.pt"]


def test_checkpoints_training_writes_load_safely(files, tmp_path):
    # rsl-rl's checkpoint as CrowdRunner saves it (state dicts, optimizer state, iteration, logger
    # totals) holds only tensors and plain containers
    run = tmp_path / "run"
    shutil.copytree(files["run"], run)
    os.remove(run / "model_1.pt")
    cfg = TrainConfig(**TINY)
    runner, _ = make_runner(cfg)
    runner.learn(1)
    runner.save(str(run / "model_1.pt"))
    data = read_checkpoint(str(run / "model_1.pt"))
    assert data["iter"] == 0 and set(data["infos"]) >= {"tot_time", "tot_timesteps"}


def test_every_shipped_policy_loads_safely():
    shipped = sorted(
        os.path.join(folder, name)
        for folder, _, names in os.walk(os.path.join(ROOT, "docs"))
        for name in names
        if name.endswith(".pt")
    )
    assert len(shipped) >= 30
    for path in shipped:
        policy = load_policy(path)
        assert policy.method == read_policy_file(path)["method"]


# ----- weights that are not finite, or do not fit the architecture -----


def policy_variant(tmp_path, name, change):
    data = torch.load(SHIPPED, weights_only=True)
    change(data)
    path = str(tmp_path / f"{name}.pt")
    torch.save(data, path)
    return path


def set_nan(data):
    data["state_dict"]["mlp.2.weight"][3, 4] = float("nan")


def narrow(data):
    data["actor_cfg"]["hidden_dims"] = [64, 64]


def test_a_policy_with_nan_weights_is_refused_at_load_naming_the_tensor(tmp_path):
    path = policy_variant(tmp_path, "nan", set_nan)
    world = make_world(1, seed=0, robot_model="single_integrator", num_pedestrians=2)
    for loader in (read_policy_file, load_policy, lambda p: make_controller(p, world)):
        with pytest.raises(UnreadableFileError, match=f"^{path} .*holds NaN or inf in 'mlp.2.weight'"):
            loader(path)
    infinite = policy_variant(tmp_path, "inf", lambda data: data["state_dict"]["mlp.0.bias"].fill_(float("inf")))
    with pytest.raises(UnreadableFileError, match="holds NaN or inf in 'mlp.0.bias'"):
        load_policy(infinite)


def test_a_policy_whose_weights_do_not_fit_its_architecture_is_one_error(tmp_path):
    path = policy_variant(tmp_path, "narrow", narrow)
    with pytest.raises(UnreadableFileError) as caught:
        load_policy(path)
    message = str(caught.value)
    assert message.startswith(f"{path} is not a readable robot policy: its weights do not fit") and "\n" not in message
    assert "mlp.0.weight 128x22 where the architecture has 64x22" in message
    missing = policy_variant(tmp_path, "missing", lambda data: data["state_dict"].pop("mlp.0.bias"))
    with pytest.raises(UnreadableFileError, match="missing mlp.0.bias"):
        load_policy(missing)
    extra = policy_variant(tmp_path, "extra", lambda data: data["state_dict"].update(spare=torch.zeros(2)))
    with pytest.raises(UnreadableFileError, match="unexpected spare"):
        load_policy(extra)


@pytest.mark.parametrize(
    "name, change, expected, own_process",
    [
        ("nan", set_nan, "holds NaN or inf in 'mlp.2.weight'", True),
        ("narrow", narrow, "its weights do not fit the architecture", False),
    ],
)
def test_evaluate_refuses_bad_weights_in_one_line_and_writes_nothing(
    tmp_path, run_script, name, change, expected, own_process
):
    path = policy_variant(tmp_path, name, change)
    out = str(tmp_path / "out")
    code, stderr = run_script("evaluate", [path, "--episodes", "1", "--seeds", "1", "--out-dir", out], own_process)
    assert_one_error_line(code, stderr, "evaluate.py" if own_process else None, path, expected)
    assert not os.path.exists(out)


@pytest.mark.parametrize(
    "class_name, why",
    [
        ("os:system", "is not a torch.nn.Module class"),
        ("subprocess:Popen", "is not a torch.nn.Module class"),
        ("never_imported_module:Actor", "lies outside the packages"),
    ],
)
def test_a_policy_names_only_model_classes(tmp_path, class_name, why):
    path = policy_variant(tmp_path, "class", lambda data: data["actor_cfg"].update(class_name=class_name))
    with pytest.raises(UnreadableFileError, match=f"its model class '{class_name}' {why}"):
        load_policy(path)
    assert "never_imported_module" not in sys.modules


def test_a_legacy_class_name_loads_as_todays_class(tmp_path):
    # files written while the packages were top-level (the shipped ones) name policies.X
    from marl_crowd.policies.actors.features import PolicyMLP

    assert torch.load(SHIPPED, weights_only=True)["actor_cfg"]["class_name"] == "policies.actors.features:PolicyMLP"
    assert read_policy_file(SHIPPED)["actor_cfg"]["class_name"] == "marl_crowd.policies.actors.features:PolicyMLP"
    renamed = policy_variant(
        tmp_path,
        "renamed",
        lambda data: data["actor_cfg"].update(class_name="marl_crowd.policies.actors.features:PolicyMLP"),
    )
    legacy, current = load_policy(SHIPPED), load_policy(renamed)
    assert type(legacy.actor) is type(current.actor) is PolicyMLP
    observations = torch.randn(5, read_policy_file(SHIPPED)["obs_dim"], generator=torch.Generator().manual_seed(0))
    assert torch.equal(legacy(observations), current(observations))


def test_a_legacy_class_name_never_imports_a_top_level_module(tmp_path, monkeypatch):
    # a top-level "policies" may now be anyone's package: the old name maps into marl_crowd, never to it
    marker = tmp_path / "IMPORTED"
    package = tmp_path / "site" / "policies"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "evil.py").write_text(
        f"open({str(marker)!r}, 'w').close()\nimport torch\n\n\nclass Actor(torch.nn.Module):\n    pass\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    path = policy_variant(tmp_path, "evil", lambda data: data["actor_cfg"].update(class_name="policies.evil:Actor"))
    with pytest.raises(UnreadableFileError, match="its model class 'marl_crowd.policies.evil:Actor' does not resolve"):
        load_policy(path)
    assert not marker.exists() and "policies.evil" not in sys.modules


def test_predictor_and_pedestrian_weights_are_checked(tmp_path):
    from marl_crowd.policies.prediction import PredictorNet, PredictorSpec

    net = PredictorNet(PredictorSpec(hidden_sizes=(8,)))
    net.mlp[0].weight.data[0, 0] = float("nan")
    net.save(tmp_path / "predictor.pt")
    with pytest.raises(UnreadableFileError, match="holds NaN or inf in 'mlp.0.weight'"):
        read_predictor_file(tmp_path / "predictor.pt")
    data = torch.load(tmp_path / "predictor.pt", weights_only=True)
    data["spec"]["hidden_sizes"] = [16]
    data["state_dict"]["mlp.0.weight"].nan_to_num_(0.0)
    torch.save(data, tmp_path / "predictor.pt")
    with pytest.raises(UnreadableFileError, match="weights do not fit the architecture.*mlp.0.weight 8x"):
        read_predictor_file(tmp_path / "predictor.pt")

    pedestrian = PedestrianNet(PedestrianObservationSpec(num_neighbors=2), (8,))
    pedestrian.save(tmp_path / "pedestrian.pt")
    data = torch.load(tmp_path / "pedestrian.pt", weights_only=True)
    torch.save({**data, "hidden_sizes": [4]}, tmp_path / "narrow.pt")
    with pytest.raises(UnreadableFileError, match="narrow.pt is not a readable learned-pedestrian .* do not fit"):
        LearnedPedestrian.from_checkpoint(tmp_path / "narrow.pt")
    data["state_dict"]["mlp.2.bias"][0] = float("-inf")
    torch.save(data, tmp_path / "inf.pt")
    with pytest.raises(UnreadableFileError, match="holds NaN or inf in 'mlp.2.bias'"):
        LearnedPedestrian.from_checkpoint(tmp_path / "inf.pt")


def test_entries_of_the_wrong_type_are_named(tmp_path):
    path = policy_variant(tmp_path, "typed", lambda data: data.update(obs_dim="22"))
    with pytest.raises(UnreadableFileError, match="its 'obs_dim' is a str"):
        read_policy_file(path)
    path = policy_variant(tmp_path, "listed", lambda data: data.update(state_dict=[1, 2]))
    with pytest.raises(UnreadableFileError, match="its 'state_dict' is a list, not a dict of tensors"):
        read_policy_file(path)
