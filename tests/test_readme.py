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
