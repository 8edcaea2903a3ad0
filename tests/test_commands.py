"""marl-crowd <command>: the same command as python scripts/<command>.py, its --help lists every
command, an unknown command is one error line naming the allowed ones."""

import os
import pathlib
import re
import subprocess
import sys

import pytest

from marl_crowd import commands

ROOT = pathlib.Path(__file__).resolve().parents[1]
ROLLOUT = ["--episodes", "4", "--num-pedestrians", "3", "--controller", "cbf_qp", "--seed", "3", "--threads", "1"]


def metrics_table(out: str) -> list[str]:
    return [line for line in out.splitlines() if line.startswith("|")]


def test_the_script_and_the_command_print_the_same_metrics():
    script = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "rollout.py"), *ROLLOUT],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    command = subprocess.run(
        [sys.executable, "-m", "marl_crowd", "rollout", *ROLLOUT],
        capture_output=True,
        text=True,
        timeout=300,
        check=True,
    )
    assert len(metrics_table(script.stdout)) > 2
    assert metrics_table(script.stdout) == metrics_table(command.stdout)
    assert script.stdout.splitlines()[0] == command.stdout.splitlines()[0]  # what ran, seed 3


def test_every_command_has_a_script_and_a_line_in_the_help(capsys):
    with pytest.raises(SystemExit) as exit_:
        commands.main(["--help"])
    assert exit_.value.code == 0
    listed = re.findall(r"^  (\w+) ", capsys.readouterr().out, flags=re.M)
    assert listed == list(commands.COMMANDS)
    with pytest.raises(SystemExit):
        commands.main(["bench", "--help"])
    assert re.findall(r"^  (\w+) ", capsys.readouterr().out, flags=re.M) == list(commands.BENCHES)
    modules = [c for c in commands.COMMANDS if c != "bench"] + [f"bench_{b}" for b in commands.BENCHES]
    for module in modules:
        assert (ROOT / "scripts" / f"{module}.py").is_file()
        assert (ROOT / "marl_crowd" / "commands" / f"{module}.py").is_file()


@pytest.mark.parametrize(
    "argv, allowed", [(["nope"], commands.COMMANDS), (["bench", "nope"], commands.BENCHES), ([], commands.COMMANDS)]
)
def test_an_unknown_or_missing_command_is_one_line_naming_the_allowed_ones(capsys, argv, allowed):
    with pytest.raises(SystemExit) as exit_:
        commands.main(argv)
    assert exit_.value.code == 2
    first, *rest = capsys.readouterr().err.splitlines()
    assert first.startswith(f"marl-crowd{' bench' if argv[:1] == ['bench'] else ''}: error: ")
    assert all(name in first for name in allowed)
    assert rest == [f"(see {first.split(': error')[0]} --help for the options)"]


def test_a_command_names_itself_in_its_help_and_errors(capsys):
    with pytest.raises(SystemExit):
        commands.main(["rollout", "--help"])
    assert capsys.readouterr().out.startswith("usage: marl-crowd rollout ")
    with pytest.raises(SystemExit):
        commands.main(["bench", "qp", "--rows", "3"])
    assert capsys.readouterr().err.startswith("marl-crowd bench qp: error: --rows must exceed")
    assert os.path.basename(sys.argv[0]) != "marl-crowd rollout"  # the program name is restored
