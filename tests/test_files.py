"""Bad checkpoint, policy and learned-pedestrian files: one clear error naming the file and the fault."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from marl_crowd.policies.actors import load_policy
from marl_crowd.policies.actors.export import read_policy_file
from marl_crowd.policies.files import UnreadableFileError, read_torch_file, save_torch_file
from marl_crowd.policies.pedestrians import LearnedPedestrian, PedestrianNet, PedestrianObservationSpec
from marl_crowd.training import TrainConfig, export_run_policy, make_runner, read_checkpoint, resume

TINY = {
    "method": "ppo",
    "num_envs": 8,
    "steps_per_env": 4,
    "num_mini_batches": 1,
    "num_learning_epochs": 1,
    "hidden_dims": (8,),
    "world": {"num_pedestrians": 2},
}


@pytest.fixture(scope="module")
def good_files(tmp_path_factory):
    """A real file of each kind: {kind: path}."""
    folder = tmp_path_factory.mktemp("good")
    cfg = TrainConfig(**TINY)
    runner, env = make_runner(cfg)
    runner.learn(1)
    paths = {kind: str(folder / f"{kind}.pt") for kind in ("checkpoint", "policy", "pedestrian")}
    runner.save(paths["checkpoint"])
    export_run_policy(runner, env, cfg, paths["policy"])
    PedestrianNet(PedestrianObservationSpec(num_neighbors=2), (8,)).save(paths["pedestrian"])
    return paths


READERS = {"checkpoint": read_checkpoint, "policy": load_policy, "pedestrian": LearnedPedestrian.from_checkpoint}
WHAT = {"checkpoint": "training checkpoint", "policy": "robot policy", "pedestrian": "learned-pedestrian checkpoint"}
KEY = {"checkpoint": "actor_state_dict", "policy": "state_dict", "pedestrian": "state_dict"}


def write_case(case: str, kind: str, good: str, path: str) -> str:
    """Write a bad variant of the good file ``good`` to ``path``; returns the expected reason."""
    raw = Path(good).read_bytes()
    if case in ("empty", "truncated", "text"):
        content = {"empty": b"", "truncated": raw[: len(raw) // 2], "text": b"learning_rate: 0.001\n"}[case]
        with open(path, "wb") as f:
            f.write(content)
        return {
            "empty": "the file is empty",
            "truncated": "the file is truncated",
            "text": "it is not a file written by torch.save",
        }[case]
    data = torch.load(good, weights_only=True)
    if case == "other dict":
        torch.save({"weights": torch.zeros(3)}, path)
        return "it lacks 'actor_state_dict'" if kind == "checkpoint" else "its format is None"
    if case == "missing key":
        del data[KEY[kind]]
        torch.save(data, path)
        return f"it lacks '{KEY[kind]}'"
    data["version"] = 2
    torch.save(data, path)
    return "of format version 2; this code reads version 1"


CASES = [
    (kind, case)
    for kind in READERS
    for case in ("empty", "truncated", "text", "other dict", "missing key", "version")
    if (kind, case) != ("checkpoint", "version")
]  # rsl-rl checkpoints carry no format version


@pytest.mark.parametrize("kind, case", CASES)
def test_a_bad_file_gives_one_error_naming_it(kind, case, good_files, tmp_path):
    path = str(tmp_path / f"bad_{kind}.pt")
    reason = write_case(case, kind, good_files[kind], path)
    with pytest.raises(UnreadableFileError) as caught:
        READERS[kind](path)
    message = str(caught.value)
    assert message.startswith(path) and WHAT[kind] in message and reason in message, message


def test_good_files_read_and_missing_files_are_named(good_files, tmp_path):
    assert read_checkpoint(good_files["checkpoint"])["iter"] == 0
    assert read_policy_file(good_files["policy"])["method"] == "ppo"
    assert LearnedPedestrian.from_checkpoint(good_files["pedestrian"]).net.observation.num_neighbors == 2
    for kind, reader in READERS.items():
        missing = str(tmp_path / "missing.pt")
        with pytest.raises(FileNotFoundError, match=f"no {WHAT[kind]} at {re.escape(missing)}"):
            reader(missing)


def test_resume_from_a_bad_checkpoint_names_it(good_files, tmp_path):
    path = str(tmp_path / "model_3.pt")
    open(path, "wb").close()
    runner, _ = make_runner(TrainConfig(**TINY))
    with pytest.raises(
        UnreadableFileError, match=re.escape(f"{path} is not a readable training checkpoint: the file is empty")
    ):
        resume(runner, path)


def test_read_policy_file_needs_only_torch(good_files):
    # tensordict and rsl_rl made unimportable: a script that only reads a policy's layout still works
    code = (
        "import sys; sys.modules['tensordict'] = sys.modules['rsl_rl'] = None\n"
        "from marl_crowd.policies.actors.export import read_policy_file\n"
        f"print(read_policy_file({good_files['policy']!r})['layout']['robot_model'])"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "single_integrator"


class InterruptsPickling:
    def __reduce__(self):
        raise KeyboardInterrupt  # what a Ctrl-C in the middle of torch.save raises


def test_an_interrupted_write_leaves_the_previous_file(tmp_path):
    path = str(tmp_path / "model_1.pt")
    save_torch_file({"iter": 1}, path)
    with pytest.raises(KeyboardInterrupt):
        save_torch_file({"weights": torch.zeros(100_000), "late": InterruptsPickling()}, path)
    assert read_torch_file(path, "test file") == {"iter": 1}
    assert os.listdir(tmp_path) == ["model_1.pt"]  # no temporary left behind
