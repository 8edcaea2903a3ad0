"""The scenario and pedestrian registries: leaf modules, and the worlds they build stay the same.

The pins are of the uniform worlds (``preset="uniform"``, the default world before the world of the
paper's code); the paper world has its own in tests/test_paper_world.py."""

import ast
import importlib
import inspect
import pathlib
import subprocess
import sys

import pytest
import torch

import marl_crowd
from marl_crowd import config

# Sampled with seed 3 before the registries became leaf modules, and kept when the paper world became
# the default: a refactoring must not move an agent.
PINNED_RESETS = {
    "random": {
        "robot_start": [[-2.441396, -5.392715], [-4.940238, -2.804886], [1.299061, 3.835137], [1.059901, -2.205479]],
        "robot_goal": [[5.211319, 0.061933], [1.585732, 2.866497], [4.071856, -4.159797], [4.391457, 5.278576]],
        "pedestrian_start": [[-5.235136, 4.593567], [2.280146, 3.883097], [2.84955, -5.435826]],
        "pedestrian_goal": [[-1.46576, 0.908395], [-2.449318, -2.451171], [5.161533, -0.97847]],
    },
    "circle_crossing": {
        "robot_start": [[-4.985513, -0.335631], [-2.331753, -4.147122], [-3.121118, -3.670815], [4.144673, -2.015798]],
        "robot_goal": [[4.844706, 0.361775], [2.483932, 4.143538], [3.348079, 3.873205], [-3.939353, 2.149315]],
        "pedestrian_start": [[4.000784, -2.048326], [-1.24926, -4.669178], [-2.501735, 4.168181]],
        "pedestrian_goal": [[-3.912318, 2.07014], [1.167935, 4.714833], [2.528194, -4.370379]],
    },
    "square_crossing": {
        "robot_start": [[-2.441396, -5.392715], [-4.940238, -2.804886], [1.299061, 3.835137], [1.059901, -2.205479]],
        "robot_goal": [[5.211319, 0.061933], [1.585732, 2.866497], [4.071856, -4.159797], [4.391457, 5.278576]],
        "pedestrian_start": [[-4.181706, -1.082386], [4.414385, -0.732484], [-5.468668, 4.707775]],
        "pedestrian_goal": [[4.8, -3.605626], [-4.8, -2.613817], [4.8, 0.649825]],
    },
}
PINNED_PEDESTRIANS = (1, 2, 20)  # agents of world 1 whose start and goal are pinned


@pytest.mark.parametrize("scenario", sorted(PINNED_RESETS))
def test_same_seed_same_world(scenario):
    world = marl_crowd.make_world(4, seed=3, preset="uniform", scenario=scenario)
    pinned, peds = PINNED_RESETS[scenario], list(PINNED_PEDESTRIANS)
    close = lambda actual, expected: torch.testing.assert_close(actual, torch.tensor(expected), atol=1e-5, rtol=0)  # noqa: E731
    close(world.positions[:, 0], pinned["robot_start"])
    close(world.goals[:, 0], pinned["robot_goal"])
    close(world.positions[1, peds], pinned["pedestrian_start"])
    close(world.goals[1, peds], pinned["pedestrian_goal"])


def test_same_seed_same_crowd_motion():
    # a mixed crowd with non-default parameters: the models get the parameters they got before
    world = marl_crowd.make_world(
        4,
        seed=3,
        preset="uniform",
        pedestrian_policy={"sfm": 0.5, "orca": 0.5},
        pedestrians_react_to_robots=True,
        sfm_ki=2.5,
        orca_time_horizon=3.0,
    )
    for _ in range(10):
        world.step(torch.full((4, 1, 2), 0.5))
    expected = [[5.035413, 3.626088], [2.538182, -3.185823], [3.736088, -4.968913], [4.356012, -2.537237]]
    torch.testing.assert_close(world.positions[0, [1, 2, 19, 20]], torch.tensor(expected), atol=1e-4, rtol=0)


REGISTRIES = ("marl_crowd.scenarios", "marl_crowd.pedestrians", "marl_crowd.drivers", "marl_crowd.presets")
PACKAGE_DIR = pathlib.Path(config.__file__).parent


@pytest.mark.parametrize("module", REGISTRIES)
def test_registries_do_not_import_the_config(module):
    # The package's __init__ imports the config itself, so the registry is imported under a bare
    # package: what lands in sys.modules is what the registry module imports.
    code = (
        "import importlib, sys, types\n"
        f"package = types.ModuleType('marl_crowd'); package.__path__ = [{str(PACKAGE_DIR)!r}]\n"
        "sys.modules['marl_crowd'] = package\n"
        f"importlib.import_module({module!r})\n"
        "print(sorted(name for name in sys.modules if name.startswith('marl_crowd')))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "marl_crowd.config" not in result.stdout, result.stdout


@pytest.mark.parametrize("module", [config, *(importlib.import_module(name) for name in REGISTRIES)])
def test_imports_are_at_the_top_and_not_for_type_checking_only(module):
    tree = ast.parse(inspect.getsource(module))
    functions = [node for node in ast.walk(tree) if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))]
    nested = [
        f"{function.name}: line {node.lineno}"
        for function in functions
        for node in ast.walk(function)
        if isinstance(node, (ast.Import, ast.ImportFrom))
    ]
    assert nested == []
    assert "TYPE_CHECKING" not in {node.id for node in ast.walk(tree) if isinstance(node, ast.Name)}
