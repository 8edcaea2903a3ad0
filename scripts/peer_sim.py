"""The authors' simulator, from a clone of their repository, composed as their entry points compose it.

The paper's Table I was made with ``anonymousrobotics9666/Reinforcement-Learning-Adaptive-CVaR-Barrier-Function``
(``SocialNavVarNum``, ``config/config.yaml``'s default env). The fidelity tools run it beside our world:
``scripts/record_golden_transitions.py`` (single transitions) and ``scripts/cross_check.py`` (whole
evaluations). Their code is imported from the clone at run time; its dependencies (hydra-core,
omegaconf, gymnasium, matplotlib) are imported only here. This module imports nothing of ours (nor
torch), so the recorder can run in a Python that has only their pinned dependencies.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

#: The repository and the commit our fixture and tables were made from.
PEER_REPOSITORY = "anonymousrobotics9666/Reinforcement-Learning-Adaptive-CVaR-Barrier-Function"
PEER_COMMIT = "15e2af3e638ad6dcc2334fb9cb07bcaa78e3e16a"
#: Their evaluation seeds (``scripts/eval.py``: ``FIXED_EVAL_SEEDS``); episode k of seed s resets with s + k.
PEER_EVAL_SEEDS = tuple(range(100, 1001, 100))
#: Our robot models by their config names (``config/robot/<name>.yaml``): the same.
PEER_ROBOT_MODELS = ("single_integrator", "unicycle")
PEER_DEPENDENCIES = '"hydra-core==1.3.2" "omegaconf==2.3.0" gymnasium matplotlib'


def check_peer_repo(repo: str | Path) -> Path:
    """``repo`` resolved, or ValueError naming it when it is not a clone of the authors' repository."""
    path = Path(repo).expanduser().resolve()
    if not (path / "crowd_sim" / "env" / "social_nav_var_num.py").is_file() or not (path / "config").is_dir():
        raise ValueError(
            f"--peer-repo {repo} is not a clone of {PEER_REPOSITORY}: it has no "
            "crowd_sim/env/social_nav_var_num.py and config/"
        )
    return path


def peer_commit(repo: Path) -> str | None:
    """The clone's commit (None when it is not a git checkout)."""
    try:
        return subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


class PeerSimulator:
    """Builds the authors' env from ``repo`` (see :func:`check_peer_repo`)."""

    def __init__(self, repo: str | Path) -> None:
        self.repo = check_peer_repo(repo)
        self.commit = peer_commit(self.repo)
        if str(self.repo) not in sys.path:
            sys.path.insert(0, str(self.repo))
        os.environ.setdefault("MPLCONFIGDIR", tempfile.mkdtemp())  # social_nav.py imports matplotlib
        try:
            import hydra
            from crowd_sim.utils import build_env, resolve_env_name
            from omegaconf import OmegaConf
        except ImportError as error:
            raise ImportError(
                f"the authors' simulator needs {error.name}: run this with a Python that has their "
                f"dependencies (pip install {PEER_DEPENDENCIES})"
            ) from error
        self._hydra, self._build_env, self._resolve_env_name = hydra, build_env, resolve_env_name
        # their config.yaml uses a ${math:...} resolver that their entry points register (it evaluates the
        # expressions of their own config files, which the user chose to run by naming the clone)
        OmegaConf.register_new_resolver("math", lambda expr: eval(str(expr)), replace=True)

    def config(self, robot_model: str, overrides: tuple[str, ...] = ()) -> Any:
        """Their hydra config for ``robot_model``, with hydra ``overrides`` (e.g. ``env.humans.use_gmm=false``)."""
        if robot_model not in PEER_ROBOT_MODELS:
            raise ValueError(f"robot_model must be one of {PEER_ROBOT_MODELS}, got {robot_model!r}")
        with self._hydra.initialize_config_dir(version_base=None, config_dir=str(self.repo / "config")):
            return self._hydra.compose(config_name="config", overrides=[f"robot={robot_model}", *overrides])

    def make_env(self, robot_model: str, overrides: tuple[str, ...] = ()) -> Any:
        """Their env for ``robot_model``, as their ``scripts/test_env.py`` and ``scripts/eval.py`` build it."""
        cfg = self.config(robot_model, overrides)
        return self._build_env(self._resolve_env_name(cfg), render_mode=None, config=cfg)
