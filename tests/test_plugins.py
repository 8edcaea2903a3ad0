"""Plug-ins of every kind from outside the repository: a distribution the test writes (a scenario, a
pedestrian model, a controller, a training method and a metric behind entry points), made
importable as an installed distribution is (a ``.dist-info`` folder with its ``entry_points.txt``
on ``sys.path``) and used by name through the commands, with no edit to the package.

The plug-ins make their effects checkable by hand: the scenario puts the robot at (-5, 0) with its
goal at (5, 0) and one pedestrian standing on that line at the origin; Social Force pedestrians
stand there (their goal is where they are), so the goal-seeking robot runs into them, while the
plug-in's pedestrians walk away north and the robot arrives. At 1.5 m/s and dt 0.1 s it is within
the 0.3 m goal radius after 65 steps (10 - 0.15 k < 0.3), 6.5 s; the plug-in's controller drives at
half the speed, 130 steps (10 - 0.075 k < 0.3), 13.0 s. The scenario's own options (its ``Options``
dataclass) are set by name, ``lineup[distance=9.5]``."""

import importlib.metadata
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

from marl_crowd.config import world_config
from marl_crowd.methods import METHODS
from marl_crowd.metrics import EPISODE_METRICS
from marl_crowd.pedestrians import PEDESTRIAN_POLICIES
from marl_crowd.policies.pedestrians import SocialForceConfig
from marl_crowd.policies.registry import Registry
from marl_crowd.policies.robots import CONTROLLERS, GoalSeeking
from marl_crowd.scenarios import SCENARIOS, PaperScenario, RandomScenario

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
from marl_crowd.scenarios import Scenario, ScenarioOptions


class Lineup(Scenario):
    """The robot from (-d/2, 0) to (d/2, 0); every pedestrian stands at the origin, its goal where it is."""

    @dataclass(frozen=True)
    class Options(ScenarioOptions):
        distance: float = 10.0

    def robot_pairs(self, gen, n, count):
        half = self.options.distance / 2
        pair = torch.tensor([-half, 0.0, half, 0.0], device=self.device)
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


def plugin_env(plugin):
    """The environment of a process that has the plug-in installed (its folder heads ``PYTHONPATH``)."""
    path = os.pathsep.join(filter(None, [str(plugin), os.environ.get("PYTHONPATH")]))
    return {**os.environ, "PYTHONPATH": path, "MARL_CROWD_THREADS": "1"}


def run(plugin, tmp_path, *args):
    """``python -m marl_crowd *args`` outside the checkout, with the plug-in installed; its stdout."""
    env = plugin_env(plugin)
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

    # the scenario's own option, set by name: 9.5 m, 62 steps (9.5 - 0.15 k < 0.3)
    out = tmp_path / "shorter"
    flee = ["--pedestrian-policy", "flee", "--out-dir", str(out)]
    run(plugin, tmp_path, "evaluate", "goal_seeking", *WORLD, "--scenario", "lineup[distance=9.5]", *flee)
    (result,) = json.loads((out / "metrics.json").read_text())["results"]
    assert result["summary"]["traj_time"]["mean"] == pytest.approx(6.2, abs=1e-4)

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
    env = plugin_env(plugin)
    done = subprocess.run(
        [sys.executable, "-c", code, str(run_dir / "policy.pt")], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "(7, " in done.stdout, done.stdout  # the method's one hidden layer of 7 units


def test_an_unknown_plugin_name_lists_the_plugins(plugin, tmp_path):
    env = plugin_env(plugin)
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


# ---------------------------------------------------------------------- the Registry type, in process


def entry_points_dir(tmp_path, lines: str):
    """A folder with a distribution whose entry_points.txt is ``lines``, for ``sys.path``."""
    info = tmp_path / "demo_dist-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: demo-dist\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(lines))
    return tmp_path


def test_register_resolve_and_the_errors():
    registry = Registry("scenario", entries={"paper": PaperScenario}, group="marl_crowd.tests.none")
    registry.register("mine", RandomScenario)
    assert registry.names() == ["paper", "mine"] and registry.resolve("mine") is RandomScenario
    assert "mine" in registry and len(registry) == 2 and sorted(registry) == ["mine", "paper"]
    with pytest.raises(ValueError, match="'mine' is already registered; pass overwrite=True"):
        registry.register("mine", PaperScenario)
    registry.register("mine", PaperScenario, overwrite=True)
    assert registry["mine"] is PaperScenario
    with pytest.raises(ValueError, match=r"unknown scenario 'mien' \(did you mean 'mine'\?\); known: paper, mine"):
        registry.resolve("mien")
    for bad in ("", "a:b", 3):
        with pytest.raises(ValueError, match="a scenario name must be a non-empty string without ':'"):
            registry.register(bad, PaperScenario)
    del registry["mine"]
    assert registry.names() == ["paper"]


def test_each_kind_checks_what_it_is_given():
    with pytest.raises(TypeError, match="scenario 'x' must be a subclass of marl_crowd.scenarios.Scenario"):
        SCENARIOS.register("x", object)
    with pytest.raises(TypeError, match="must be a marl_crowd.pedestrians.PedestrianModel"):
        PEDESTRIAN_POLICIES.register("x", SocialForceConfig)
    with pytest.raises(ValueError, match="an identifier other than 'external'"):
        PEDESTRIAN_POLICIES.register("external", PEDESTRIAN_POLICIES["sfm"])
    with pytest.raises(TypeError, match="must be a marl_crowd.methods.Method"):
        METHODS.register("x", "ppo")
    with pytest.raises(TypeError, match="must be a marl_crowd.metrics.Metric"):
        EPISODE_METRICS.register("x", lambda records: 0.0)
    with pytest.raises(ValueError, match="not ending in .pt or \\+sf"):
        CONTROLLERS.register("x+sf", GoalSeeking)
    assert "x" not in SCENARIOS and "x" not in METHODS and "x" not in EPISODE_METRICS


def test_import_paths_only_where_they_were_allowed():
    # the controllers took import paths before the registries were one type; the others take none
    assert CONTROLLERS.resolve("marl_crowd.policies.robots:GoalSeeking") is GoalSeeking
    assert "marl_crowd.policies.robots:GoalSeeking" not in CONTROLLERS.names()  # resolved, not registered
    for registry, path in (
        (SCENARIOS, "marl_crowd.scenarios:RandomScenario"),
        (PEDESTRIAN_POLICIES, "marl_crowd.pedestrians:PEDESTRIAN_POLICIES"),
        (METHODS, "marl_crowd.methods:METHODS"),
        (EPISODE_METRICS, "marl_crowd.metrics:summarize"),
    ):
        with pytest.raises(ValueError, match=f"unknown {registry.kind} '{path}'"):
            registry.resolve(path)
    with pytest.raises(ValueError, match="scenario must be one of"):
        world_config(scenario="marl_crowd.scenarios:RandomScenario")


def test_entry_points_are_read_once_loaded_on_first_use_and_lose_to_registered_names(tmp_path, monkeypatch):
    (tmp_path / "demo_scenarios.py").write_text(
        "import marl_crowd.scenarios as s\nLOADS = []\nclass Wide(s.RandomScenario):\n    pass\nLOADS.append(1)\n"
    )
    entry_points_dir(
        tmp_path,
        """
        [marl_crowd.tests.demo]
        wide = demo_scenarios:Wide
        paper = demo_scenarios:Wide
        broken = demo_scenarios:Missing
        wrong = demo_scenarios:LOADS
        """,
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    reads = []
    real = importlib.metadata.entry_points
    monkeypatch.setattr(importlib.metadata, "entry_points", lambda **kw: reads.append(kw) or real(**kw))
    registry = Registry("scenario", SCENARIOS.check, group="marl_crowd.tests.demo", entries={"paper": PaperScenario})
    assert "demo_scenarios" not in sys.modules
    assert registry.names() == ["paper", "wide", "broken", "wrong"]  # read, nothing imported
    assert "demo_scenarios" not in sys.modules
    wide = registry.resolve("wide")
    assert wide.__name__ == "Wide" and registry.resolve("wide") is wide and registry["wide"] is wide
    assert sys.modules["demo_scenarios"].LOADS == [1] and reads == [{"group": "marl_crowd.tests.demo"}]
    assert registry.resolve("paper") is PaperScenario  # a plug-in cannot replace a registered name
    with pytest.raises(ValueError, match=r"scenario 'broken': the plug-in's entry point 'demo_scenarios:Missing'"):
        registry.resolve("broken")
    with pytest.raises(TypeError, match="scenario 'wrong' must be a subclass"):
        registry.resolve("wrong")
    monkeypatch.delitem(sys.modules, "demo_scenarios")


def test_the_viewer_offers_plugin_names_but_no_import_path(plugin, monkeypatch):
    from marl_crowd.viewer.access import Refused, ViewerAccess

    monkeypatch.syspath_prepend(str(plugin))
    monkeypatch.setattr(PEDESTRIAN_POLICIES, "_plugins", None)  # read the groups again, with the plug-in
    monkeypatch.setattr(CONTROLLERS, "_plugins", None)
    access = ViewerAccess.build("goal_seeking")
    assert access.pedestrian_policy("flee") == "flee" and access.controller("creep") == "creep"
    with pytest.raises(Refused):
        access.controller("crowd_plugin:Creep")


def test_a_scenario_takes_its_options_by_name():
    import torch

    from marl_crowd.scenarios import CircleCrossing, ScenarioConfig, build_scenario

    config = ScenarioConfig(12.0, 0.3, 0.4, "single_integrator", 8.0)
    default = build_scenario("circle_crossing", config, torch.device("cpu"))
    assert isinstance(default, CircleCrossing) and default.options == CircleCrossing.Options(jitter=0.25)
    exact = build_scenario("circle_crossing[jitter=0]", config, torch.device("cpu"))
    gen = torch.Generator().manual_seed(0)
    starts = exact.pedestrian_candidates(gen, 2, 5)
    torch.testing.assert_close(starts.norm(dim=-1), torch.full((2, 5), 0.4 * 12.0))  # on the circle, no jitter
    assert exact.placement_extent == 0.4 * 12.0 and default.placement_extent == 0.4 * 12.0 + 0.5
    with pytest.raises(
        ValueError, match=r"scenario 'circle_crossing' has no option\(s\) \['jiter'\]; its options: \['jitter'\]"
    ):
        build_scenario("circle_crossing[jiter=0]", config, torch.device("cpu"))
    with pytest.raises(ValueError, match="option jitter must be a finite number >= 0, got -1"):
        world_config(scenario="circle_crossing[jitter=-1]")
    with pytest.raises(ValueError, match="has no option"):
        world_config(scenario="random[jitter=1]")
    with pytest.raises(ValueError, match="scenario must be one of"):
        world_config(scenario="circle_crossing[jitter]")
    assert world_config(scenario="paper[goal_tries=5]").scenario == "paper[goal_tries=5]"


def test_a_pedestrian_model_takes_its_parameters_by_name():
    import marl_crowd

    # a plug-in model's own config dataclass, and a built-in's parameters over the world's block
    world = marl_crowd.make_world(2, seed=0, preset="uniform", pedestrian_policy={"sfm[ki=2.5]": 0.5, "sfm": 0.5})
    first, second = (group.policy for group in world.drivers)
    assert first.config.ki == 2.5 and second.config.ki == 3.0 and first.config.a == second.config.a == 8.0
    with pytest.raises(ValueError, match=r"pedestrian policy 'sfm' has no parameter\(s\) \['k'\]; its parameters"):
        world_config(pedestrian_policy="sfm[k=1]")
    with pytest.raises(ValueError, match="SocialForceConfig.ki must be > 0"):
        world_config(pedestrian_policy="sfm[ki=-1]")


def test_an_unknown_metric_is_a_command_line_error_before_any_episode(capsys, tmp_path):
    from marl_crowd.commands import evaluate

    with pytest.raises(SystemExit) as exit_info:
        evaluate.main(["goal_seeking", "--metric", "succes_rate", "--out-dir", str(tmp_path / "out")])
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert "unknown metric 'succes_rate'" in message and "marl_crowd.metrics" in message
    with pytest.raises(SystemExit):
        evaluate.main(["goal_seeking", "--metric", "success_rate", "--out-dir", str(tmp_path / "out")])
    assert "one of the paper's metrics" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
