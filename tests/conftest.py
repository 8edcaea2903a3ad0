import importlib.util
import math
import pathlib

import pytest

from marl_crowd import threads

ROOT = pathlib.Path(__file__).resolve().parents[1]


def pytest_configure(config):
    # the test run is a command: MARL_CROWD_THREADS (unset: auto) is its thread budget, as it is the
    # scripts' --threads default (importing marl_crowd applies none)
    threads.apply_environment()


@pytest.fixture
def command():
    """``command(name)``: the module of ``marl-crowd <name>`` (``python scripts/<name>.py``),
    ``marl_crowd.commands.<name>``."""
    return lambda name: importlib.import_module(f"marl_crowd.commands.{name}")


@pytest.fixture
def load_script():
    """Import ``scripts/<name>.py`` as a module: the development tools that stay scripts (they need
    a clone of another repository), such as ``cross_check.py``."""

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"scripts_{name}", ROOT / "scripts" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture
def learn_and_record(monkeypatch):
    """``learn(runner, iterations=2)``: rsl-rl's ``runner.learn``, returning the losses of each
    update, after checking that they are finite and that the surrogate changed between the first two."""

    def learn(runner, iterations: int = 2) -> list[dict]:
        losses = []
        update = runner.alg.update
        monkeypatch.setattr(runner.alg, "update", lambda: losses.append(update()) or losses[-1])
        runner.learn(iterations)
        assert len(losses) == iterations and losses[0]["surrogate"] != losses[1]["surrogate"]
        assert all(math.isfinite(v) for loss in losses for v in loss.values())
        return losses

    return learn


@pytest.fixture
def exported_policy(tmp_path):
    """``export(cfg)``: train ``cfg`` one iteration, export it to ``tmp_path/policy.pt``, load it back
    and check it acts as the trained actor does; returns (path, loaded policy, observations,
    the actor's deterministic controls)."""
    import torch

    from marl_crowd.policies.actors import load_policy
    from marl_crowd.training import export_run_policy, make_runner

    def export(cfg):
        runner, env = make_runner(cfg)
        runner.learn(1)
        path = str(tmp_path / "policy.pt")
        export_run_policy(runner, env, cfg, path)
        policy = load_policy(path)
        obs = env.get_observations()
        with torch.inference_mode():
            expected = runner.alg.get_policy().eval().deterministic_controls(obs)
        torch.testing.assert_close(policy(obs["policy"]), expected)
        return path, policy, obs, expected

    return export
