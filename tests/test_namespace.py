"""One import namespace: the repository's folders policies/ and safety/ install as marl_crowd.policies
and marl_crowd.safety, nothing top-level is called policies or safety (the PyPI package ``safety``
would clash), and no module of the repository imports or names the old top-level packages."""

import ast
import os
import pathlib
import re
import subprocess
import sys

import pytest

import marl_crowd
import marl_crowd.policies
import marl_crowd.safety
from marl_crowd.methods import METHODS
from marl_crowd.policies.actors.export import current_class_names
from marl_crowd.policies.observation import ObservationLayout
from marl_crowd.policies.prediction import PredictorNet, PredictorSpec
from marl_crowd.training import TrainConfig, rsl_rl_config

tomllib = pytest.importorskip("tomllib")

ROOT = pathlib.Path(__file__).resolve().parents[1]
LEGACY = ("policies", "safety")
#: A string that is a module path (or an rsl-rl ``module:Class`` path) in a legacy package.
LEGACY_PATH = re.compile(r"(policies|safety)(\.\w+)+(:\w+)?")
#: Files that name the legacy paths on purpose: the tests of how old files load.
LEGACY_NAMES_TESTED = {"tests/test_safe_loading.py"}
SOURCE_FOLDERS = ("marl_crowd", "policies", "safety", "scripts", "tests", "examples")
#: The imports rule (docs/design.md): a folder -> the packages of marl_crowd its modules may import.
LAYERS = {"safety": ("marl_crowd.safety",), "policies": ("marl_crowd.policies", "marl_crowd.safety")}


def setuptools_config() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["setuptools"]


def test_every_installed_package_is_under_marl_crowd():
    config = setuptools_config()
    names = [*config["packages"], *config["package-dir"]]
    assert names and all(name == "marl_crowd" or name.startswith("marl_crowd.") for name in names), names


def test_the_package_list_holds_every_package_folder():
    # the list is written out (automatic discovery would name the folders top-level): a new
    # subpackage missing from it would be missing from the wheel
    config = setuptools_config()
    folders = {folder: package for package, folder in config["package-dir"].items()}
    found = set()
    for folder, package in folders.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            parts = init.parent.relative_to(ROOT / folder).parts
            found.add(".".join((package, *parts)))
    assert found == set(config["packages"])


def test_the_subpackages_are_this_checkouts_folders():
    # an editable install of another checkout would otherwise mix two trees in one process
    folders = setuptools_config()["package-dir"]
    for package in (marl_crowd, marl_crowd.policies, marl_crowd.safety):
        expected = ROOT / folders[package.__name__] / "__init__.py"
        assert pathlib.Path(package.__file__).resolve() == expected, (
            f"{package.__name__} is imported from {package.__file__}, not {expected}: reinstall with pip install -e ."
        )
    assert marl_crowd.safety.__name__ == "marl_crowd.safety" and marl_crowd.policies.__name__ == "marl_crowd.policies"


def test_the_installed_package_has_no_top_level_policies_or_safety(tmp_path):
    # outside the checkout (whose folders are importable from its root), only the install counts
    code = (
        "import importlib.util, marl_crowd.policies, marl_crowd.safety\n"
        f"for name in {LEGACY!r}:\n"
        "    spec = importlib.util.find_spec(name)\n"
        "    print(name, spec.origin if spec else None)\n"
    )
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    for line in done.stdout.splitlines():
        name, origin = line.split(" ", 1)
        # another distribution may own the name (PyPI's safety); this project must not
        assert origin == "None" or not origin.startswith(str(ROOT)), line


def python_files() -> list[pathlib.Path]:
    files = sorted(ROOT.glob("*.py"))
    for folder in SOURCE_FOLDERS:
        files += sorted(path for path in (ROOT / folder).rglob("*.py") if "__pycache__" not in path.parts)
    return files


def legacy_references(source: str, name: str) -> list[str]:
    """``line: what`` for each import of a legacy top-level package in ``source`` (the file ``name``,
    relative to the root) and each string that is a module path in one (a ``class_name``, an
    ``import_module`` or monkeypatch target)."""
    strings_allowed = name in LEGACY_NAMES_TESTED
    found = []
    for node in ast.walk(ast.parse(source, name)):
        if isinstance(node, ast.Import):
            found += [
                f"{node.lineno}: import {alias.name}" for alias in node.names if alias.name.split(".")[0] in LEGACY
            ]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module.split(".")[0] in LEGACY:
            found.append(f"{node.lineno}: from {node.module} import ...")
        elif (
            isinstance(node, ast.Constant)
            and isinstance(node.value, str)
            and not strings_allowed
            and LEGACY_PATH.fullmatch(node.value)
        ):
            found.append(f"{node.lineno}: {node.value!r}")
    return found


def test_no_module_imports_or_names_a_top_level_policies_or_safety():
    files = python_files()
    assert len(files) > 100 and ROOT / "tests" / "safety" / "test_qp.py" in files
    found = {}
    for path in files:
        name = path.relative_to(ROOT).as_posix()
        if refs := legacy_references(path.read_text(encoding="utf-8"), name):
            found[name] = refs
    assert found == {}


def test_the_scan_finds_what_it_guards_against():
    source = (
        "import safety.qp\nfrom policies.actors import x\nimport marl_crowd.safety\n"
        "cfg = {'class_name': 'policies.actors.features:PolicyMLP'}\nfrom . import safety\n"
    )
    expected = ["1: import safety.qp", "2: from policies.actors import ...", "4: 'policies.actors.features:PolicyMLP'"]
    assert legacy_references(source, "tests/probe.py") == expected
    assert legacy_references(source, "tests/test_safe_loading.py") == expected[:2]  # its strings test old files


@pytest.mark.parametrize("method", sorted(METHODS))
def test_new_files_record_todays_class_names(method, tmp_path):
    predictor = str(tmp_path / "predictor.pt")  # what the crowdnav_inferred method reads
    PredictorNet(PredictorSpec(hidden_sizes=(8,))).save(predictor)
    cfg = TrainConfig(method=method, predictor=predictor)
    layout = ObservationLayout(1, "world", "single_integrator").to_dict()
    train_cfg = rsl_rl_config(cfg, layout)
    assert "marl_crowd.policies." in train_cfg["actor"]["class_name"]
    assert current_class_names(train_cfg) == train_cfg  # nothing legacy to map


def test_imports_run_one_way():
    # one namespace makes "from marl_crowd.world import ..." as easy to write in policies/ as in marl_crowd/
    found = []
    for folder, allowed in LAYERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0:
                    names = [node.module]
                else:
                    continue
                found += [
                    f"{path.relative_to(ROOT)}:{node.lineno}: {name}"
                    for name in names
                    if name.split(".")[0] == "marl_crowd"
                    and not any(name == package or name.startswith(f"{package}.") for package in allowed)
                ]
    assert found == []
