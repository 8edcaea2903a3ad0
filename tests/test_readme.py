"""The README works as written: its Python blocks run, and its test command is what CI runs.

Every ```python block of README.md runs, in order, in one namespace (a later block may use what an
earlier one defined), in a temporary working directory so that nothing is written into the tree.
Each block is its own test, named by its first line; tracebacks point at README.md's own lines.
"""

from __future__ import annotations

import pathlib
import re

import pytest

from marl_crowd.policies.robots import CONTROLLERS

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI = ROOT / ".ci" / "run"
TEXT = README.read_text(encoding="utf-8")
#: The controllers the package registers, before the README's blocks register their own.
BUILT_IN_CONTROLLERS = sorted(CONTROLLERS)
FENCE = re.compile(r"^```(\w*)\n(.*?)^```$", re.MULTILINE | re.DOTALL)


def blocks(language: str) -> list[tuple[int, str]]:
    """(first line number of the code, code) of every ``language`` block of the README."""
    return [
        (TEXT.count("\n", 0, match.start(2)) + 1, match.group(2))
        for match in FENCE.finditer(TEXT)
        if match.group(1) == language
    ]


PYTHON = blocks("python")


def block_id(line: int, code: str) -> str:
    first = next((text.strip() for text in code.splitlines() if text.strip()), "")
    return f"L{line}: {first[:60]}"


@pytest.fixture(scope="module")
def readme_namespace(tmp_path_factory):
    """The namespace the blocks share, and the registry left as it was after them."""
    registered = dict(CONTROLLERS)
    namespace = {
        "__name__": "readme",
        "__next__": 0,
        "__failed__": None,
        "__workdir__": tmp_path_factory.mktemp("readme"),
    }
    yield namespace
    CONTROLLERS.clear()
    CONTROLLERS.update(registered)


def run_block(index: int, namespace: dict) -> None:
    line, code = PYTHON[index]
    exec(compile("\n" * (line - 1) + code, str(README), "exec"), namespace)  # line numbers as in README.md
    namespace["__next__"] = index + 1


def test_readme_has_python_blocks():
    assert len(PYTHON) >= 4, "README.md lost its Python examples"


@pytest.mark.parametrize("index", range(len(PYTHON)), ids=[block_id(*block) for block in PYTHON])
def test_readme_block_runs(index, readme_namespace, monkeypatch):
    if readme_namespace["__failed__"] is not None:
        pytest.skip(f"an earlier block failed ({readme_namespace['__failed__']})")
    monkeypatch.chdir(readme_namespace["__workdir__"])
    while readme_namespace["__next__"] < index:  # earlier blocks deselected (-k): they set up this one
        run_block(readme_namespace["__next__"], readme_namespace)
    try:
        run_block(index, readme_namespace)
    except BaseException:
        readme_namespace["__failed__"] = block_id(*PYTHON[index])
        raise


def test_readme_test_command_is_what_ci_runs():
    top = FENCE.search(TEXT)
    assert TEXT[: top.start()] == "# marl_crowd\n\n" and top.group(1) == "bash", "README.md must open with its commands"
    setup, test = top.group(2).splitlines()
    install = 'pip install torch==2.13.0 -e ".[dev]"'
    assert setup == f"{install} && python scripts/rollout.py"
    assert test == f"{install} && python -m pytest"
    commands = [
        text.strip()
        for text in CI.read_text(encoding="utf-8").splitlines()
        if text.strip() and not text.lstrip().startswith("#")
    ]
    assert commands[-1] == test, f".ci/run must end with the README's test command {test!r}, ends with {commands[-1]!r}"


# ---------------------------------------------------------------------------- the layout cannot drift

LAYOUT = {match.group(1): match.group(2) for match in re.finditer(r"^\| `(\w+)/` \| (.*) \|$", TEXT, re.MULTILINE)}


def test_layout_table_has_a_row_per_top_folder():
    assert {"marl_crowd", "policies", "safety", "scripts", "docs"} <= set(LAYOUT)


def test_layout_names_every_script():
    scripts = sorted(path.name for path in (ROOT / "scripts").iterdir() if path.suffix in {".py", ".sh"})
    missing = [name for name in scripts if f"`{name}`" not in LAYOUT["scripts"]]
    assert not missing, f"README.md's layout row for scripts/ misses {missing}"


@pytest.mark.parametrize("top", ["marl_crowd", "policies", "safety"])
def test_layout_names_every_subpackage(top):
    subpackages = sorted(path.parent.name for path in (ROOT / top).glob("*/__init__.py"))
    missing = [name for name in subpackages if f"`{name}/`" not in LAYOUT[top]]
    assert not missing, f"README.md's layout row for {top}/ misses the subpackages {missing}"


def test_layout_names_every_controller_solver_and_mode_rows_option():
    from marl_crowd.safety.barrier import MODE_ROWS
    from marl_crowd.safety.qp._problem import SOLVERS

    named = {
        "policies": BUILT_IN_CONTROLLERS,
        "safety": [solver for solver in SOLVERS if solver != "auto"] + list(MODE_ROWS) + ["mode_rows"],
    }
    missing = {top: [name for name in names if f"`{name}`" not in LAYOUT[top]] for top, names in named.items()}
    assert not any(missing.values()), f"README.md's layout table misses {missing}"


def test_readme_names_every_choice_of_the_world_options():
    """Each name a world option takes appears in README.md, backticked or quoted, so a new scenario,
    preset, pedestrian model or mode cannot land undocumented."""
    from marl_crowd import config
    from marl_crowd.pedestrians import PEDESTRIAN_POLICIES
    from marl_crowd.presets import PRESETS
    from marl_crowd.scenarios import SCENARIOS

    choices = {
        "scenario": SCENARIOS,
        "preset": PRESETS,
        "pedestrian_policy": PEDESTRIAN_POLICIES,
        "reward_set": config.REWARD_SETS,
        "observation_frame": config.OBSERVATION_FRAMES,
        "robot_model": config.ROBOT_MODELS,
        "robot_heading": config.ROBOT_HEADINGS,
        "step_path": config.STEP_PATHS,
        "pedestrian_objective": config.PEDESTRIAN_OBJECTIVES,
    }
    missing = {
        option: [name for name in names if not re.search(rf"[`\"]{re.escape(name)}[`\"]", TEXT)]
        for option, names in choices.items()
    }
    assert not any(missing.values()), f"README.md does not name {missing}"
