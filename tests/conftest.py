import importlib.util
import math
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture
def load_script():
    """Import ``scripts/<name>.py`` as a module (scripts are entry points, not a package)."""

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
