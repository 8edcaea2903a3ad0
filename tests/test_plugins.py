"""Plug-ins of every kind from outside the repository: a distribution the test writes (a scenario, a
pedestrian model, a controller, a training method and a metric behind entry points), made
importable as an installed distribution is (a ``.dist-info`` folder with its ``entry_points.txt``
on ``sys.path``) and used by name through the commands, with no edit to the package.

The plug-ins make their effects checkable by hand: the scenario puts the robot at (-5, 0) with its
goal at (5, 0) and one pedestrian standing on that line at the origin; Social Force pedestrians
stand there (their goal is where they are), so the goal-seeking robot runs into them, while the
plug-in's pedestrians walk away north and the robot arrives. At 1.5 m/s and dt 0.1 s it is within
the 0.3 m goal radius after 65 steps (10 - 0.15 k < 0.3), 6.5 s; the plug-in's controller drives at
half the speed, 130 steps (10 - 0.075 k < 0.3), 13.0 s."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

PLUGIN = '''
"""A plug-in of every kind for marl_crowd, outside the package."""

from dataclasses import dataclass

import torch

from marl_crowd.methods import Method
from marl_crowd.metrics import Metric
from marl_crowd.pedestrians import PedestrianModel
from marl_crowd.policies.pedestrians import PedestrianPolicy
from marl_crowd.policies.robots import GoalSeeking
from marl_crowd.scenarios import Scenario


class Lineup(Scenario):
    """The robot from (-5, 0) to (5, 0); every pedestrian stands at the origin, its goal where it is."""

    def robot_pairs(self, gen, n, count):
        pair = torch.tensor([-5.0, 0.0, 5.0, 0.0], device=self.device)
        return pair.expand(n, count, 4).clone()

    def pedestrian_candidates(self, gen, n, count):
        return torch.zeros(n, count, 2, device=self.device)

    def pedestrian_goals(self, gen, origin):
        return origin.clone()


@dataclass
class FleeConfig:
    direction: tuple = (0.0, 1.0)


class Flee(PedestrianPolicy):
    """Every pedestrian walks in ``config.direction`` at its preferred speed."""

    def __init__(self, config, react_to_robots):
        self.config, self.react_to_robots = config, react_to_robots

    def __call__(self, state):
        direction = torch.tensor(self.config.direction, dtype=state.positions.dtype, device=state.positions.device)
        return state.preferred_speeds.unsqueeze(-1) * direction


FLEE = PedestrianModel(Flee, FleeConfig)


class Creep(GoalSeeking):
    """Goal seeking at ``fraction`` of the top speed."""

    def __init__(self, context, fraction=0.5):
        super().__init__(context)
        self.fraction = fraction

    def __call__(self, observations):
        return super().__call__(observations) * self.fraction


FAILURE_RATE = Metric(lambda records: 100.0 * float((~records.success).double().mean()), unit="%", label="FR")

TINY_PPO = Method(
    "PPO with one hidden layer of 7 units",
    lambda cfg, world: {"class_name": "marl_crowd.policies.actors.features:PolicyMLP", "hidden_dims": [7]},
)
'''

ENTRY_POINTS = """
[marl_crowd.scenarios]
lineup = crowd_plugin:Lineup

[marl_crowd.pedestrians]
flee = crowd_plugin:FLEE

[marl_crowd.controllers]
creep = crowd_plugin:Creep

[marl_crowd.metrics]
failure_rate = crowd_plugin:FAILURE_RATE

[marl_crowd.methods]
tiny_ppo = crowd_plugin:TINY_PPO
"""


@pytest.fixture(scope="module")
def plugin(tmp_path_factory):
    """A folder holding the plug-in module and its distribution's metadata, as site-packages would."""
    site = tmp_path_factory.mktemp("site")
    (site / "crowd_plugin.py").write_text(textwrap.dedent(PLUGIN))
    info = site / "crowd_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: crowd-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    return site


def run(plugin, tmp_path, *args):
    """``python -m marl_crowd *args`` outside the checkout, with the plug-in installed; its stdout."""
    env = {**os.environ, "PYTHONPATH": str(plugin), "MARL_CROWD_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-m", "marl_crowd", *args], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


WORLD = ["--scenario", "lineup", "--num-pedestrians", "1", "--motion-noise", "false", "--seeds", "2", "--episodes", "2"]


def test_a_scenario_a_pedestrian_model_a_controller_and_a_metric_from_a_plugin(plugin, tmp_path):
    out = tmp_path / "eval"
    stdout = run(
        plugin, tmp_path, "evaluate", "goal_seeking", "creep", *WORLD, "--pedestrian-policy", "flee",
        "--metric", "failure_rate", "--out-dir", str(out),
    )  # fmt: skip
    assert "FR (%)" in stdout  # the metric's label heads its column
    results = {r["controller"]: r for r in json.loads((out / "metrics.json").read_text())["results"]}
    for name, seconds in (("goal_seeking", 6.5), ("creep", 13.0)):
        result = results[name]
        assert result["world"]["scenario"] == "lineup" and result["world"]["pedestrian_policy"] == "flee"
        assert result["summary"]["success_rate"]["mean"] == 100.0  # the pedestrian walked off the robot's line
        assert result["summary"]["traj_time"]["mean"] == pytest.approx(seconds, abs=1e-4)
        for one in result["runs"]:
            assert one["failure_rate"] == 100.0 - one["success_rate"]
        assert result["units"]["failure_rate"] == "%"
    assert "failure_rate (%)" in (out / "metrics.csv").read_text().splitlines()[0]

    # the same world with Social Force pedestrians, who stand at their goal on the line: every episode collides
    out = tmp_path / "sfm"
    run(plugin, tmp_path, "evaluate", "goal_seeking", *WORLD, "--metric", "failure_rate", "--out-dir", str(out))
    (result,) = json.loads((out / "metrics.json").read_text())["results"]
    assert result["summary"]["collision_rate"]["mean"] == 100.0
    assert result["summary"]["failure_rate"]["mean"] == 100.0


def test_a_training_method_from_a_plugin(plugin, tmp_path):
    run_dir = tmp_path / "run"
    run(
        plugin, tmp_path, "train", "--method", "tiny_ppo", "--run-dir", str(run_dir), "--iterations", "1",
        "--num-envs", "4", "--steps-per-env", "4", "--num-mini-batches", "1", "--num-pedestrians", "2",
    )  # fmt: skip
    assert json.loads((run_dir / "config.json").read_text())["method"] == "tiny_ppo"
    code = (
        "import sys; from marl_crowd.policies.actors.export import read_policy_file\n"
        "data = read_policy_file(sys.argv[1])\n"
        "print(sorted(tuple(v.shape) for k, v in data['state_dict'].items() if k.endswith('weight')))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(plugin)}
    done = subprocess.run(
        [sys.executable, "-c", code, str(run_dir / "policy.pt")], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "(7, " in done.stdout, done.stdout  # the method's one hidden layer of 7 units


def test_an_unknown_plugin_name_lists_the_plugins(plugin, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(plugin)}
    done = subprocess.run(
        [sys.executable, "-m", "marl_crowd", "evaluate", "goal_seeking", "--scenario", "lineupp"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 2
    assert "lineup" in done.stderr and "paper" in done.stderr
