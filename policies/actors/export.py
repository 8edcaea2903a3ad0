"""Save a trained robot actor as one self-contained file and load it back as a controller.

rsl-rl's own exports (TorchScript / ONNX) trace ``MLPModel``'s plain MLP forward and would drop
the safety layer of the CVaR-BF actor (a numba QP that TorchScript cannot script), so a policy is
saved as its actor config + state dict and rebuilt here with its real forward.

File format (``torch.save`` dict): ``{"format": "marl_crowd.robot_policy", "version": 1,
"method", "layout", "actor_cfg", "obs_dim", "num_actions", "state_dict", "metadata"}``.

Only torch is imported at module level (rsl-rl and tensordict where an actor is built or run), so
:func:`read_policy_file` gives a policy's layout and metadata without the ``rl`` extra.
"""

from __future__ import annotations

import copy
import math
import os
import sys
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from marl_crowd.policies.files import STATE_DICT, UnreadableFileError, load_weights, read_torch_file, save_torch_file
from marl_crowd.policies.observation import ObservationLayout
from marl_crowd.policies.safety_pass import SafetyPass

if TYPE_CHECKING:  # rsl-rl is imported where an actor is built or run
    from rsl_rl.models import MLPModel

FORMAT_NAME = "marl_crowd.robot_policy"
FORMAT_VERSION = 1
FILE_KEYS = {
    "method": str,
    "layout": dict,
    "actor_cfg": dict,
    "obs_dim": int,
    "num_actions": int,
    "state_dict": STATE_DICT,
    "metadata": dict,
}
#: Packages whose model classes a policy file may name (``class_name``) though nothing imported them yet.
MODEL_PACKAGES = ("marl_crowd.policies", "rsl_rl")
#: Top-level packages of earlier releases, now ``marl_crowd.<name>``: the files they wrote (the shipped
#: policies among them) name their classes ``policies.actors...``, which :func:`current_class_name` maps.
LEGACY_PACKAGES = ("policies", "safety")
HINT = "export one with scripts/train.py --export RUN_DIR or marl_crowd.training.export_run_policy"


def export_policy(
    actor: MLPModel,
    path: str,
    method: str,
    layout: dict,
    actor_cfg: dict,
    metadata: dict[str, Any] | None = None,
    overwrite: bool = False,
) -> None:
    """Write ``actor`` (an rsl-rl model built from ``actor_cfg``) to ``path``."""
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    save_torch_file(
        {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "method": method,
            "layout": dict(layout),
            "actor_cfg": copy.deepcopy(actor_cfg),
            "obs_dim": ObservationLayout.from_dict(dict(layout)).size,
            "num_actions": int(actor.distribution.output_dim if actor.distribution is not None else 2),
            "state_dict": {k: v.cpu() for k, v in actor.state_dict().items()},
            "metadata": metadata or {},
        },
        path,
    )


class RobotPolicy:
    """A loaded policy: ``policy(observations (N, D)) -> controls (N, 2)``, deterministic (or with its
    own exploration noise after :meth:`sample_with`).

    A robot controller (``marl_crowd.policies.robots.base.RobotController``): after each call
    ``safety_pass`` is what the actor's safety layer did (None for an actor without one).
    """

    def __init__(self, actor: MLPModel, method: str, layout: dict, metadata: dict) -> None:
        self.actor, self.method, self.layout, self.metadata = actor.eval(), method, layout, metadata
        self.safety_pass: SafetyPass | None = None
        self.noise: torch.Generator | None = None

    def sample_with(self, seed: int) -> None:
        """Act with the policy's own exploration noise from now on, as in training (the sampled action
        through the actor's ``controls``: a safety-layer actor projects it again), drawn from a
        generator seeded with ``seed`` (the same seed, the same run); the global RNG is left as it was."""
        self.noise = torch.Generator().manual_seed(seed)

    @torch.inference_mode()
    def __call__(self, observations: Tensor) -> Tensor:
        from tensordict import TensorDict

        obs = TensorDict({"policy": observations}, batch_size=[observations.shape[0]])
        if self.noise is not None:
            # rsl-rl samples from torch's global RNG: run it on this policy's own stream
            with torch.random.fork_rng(devices=[]):
                torch.set_rng_state(self.noise.get_state())
                actions = self.actor(obs, stochastic_output=True)
                self.noise.set_state(torch.get_rng_state())
            controls = self.actor.controls(actions)[0] if hasattr(self.actor, "controls") else actions
        elif hasattr(self.actor, "deterministic_controls"):
            controls = self.actor.deterministic_controls(obs)
        else:
            controls = self.actor(obs)
        last = getattr(self.actor, "_last", None)  # (observation parts, layer output) of that pass
        if last is None or last[1] is None:
            self.safety_pass = None
        else:
            parts, layer = last
            self.safety_pass = SafetyPass(
                layer.u_nom,
                layer.beta,
                layer.delta_r,
                layer.u_safe,
                layer.info.qp.infeasible,
                parts.obstacle_mask.bool(),
            )
        return controls

    def reset(self, mask: Tensor) -> None:
        """Nothing to forget: the exported actors have no memory."""


def read_policy_content(path: str) -> dict:
    """The content of a policy file as saved, checked: only tensors and plain containers (see
    :func:`~marl_crowd.policies.files.read_torch_file`), every entry of its type, finite weights.
    UnreadableFileError names what is wrong."""
    return read_torch_file(
        path, "robot policy", keys=FILE_KEYS, format_name=FORMAT_NAME, version=FORMAT_VERSION, hint=HINT
    )


def read_policy_file(path: str) -> dict:
    """The checked content of a policy file (layout, metadata, ...) without building its actor;
    needs only torch. The layout gets the fields added since the file was written, at their
    defaults (``num_robot_obstacles`` = 0), so it compares equal to the world's, and the actor
    config's class names are today's (:func:`current_class_names`)."""
    data = read_policy_content(path)
    data["actor_cfg"] = current_class_names(data["actor_cfg"])
    try:
        data["layout"] = ObservationLayout.from_dict(data["layout"]).to_dict()
    except (TypeError, ValueError, KeyError) as error:
        raise UnreadableFileError(
            f"{path} is not a readable robot policy: its layout {data['layout']!r} is not an "
            f"observation layout ({error}); {HINT}"
        ) from error
    return data


def current_class_name(name: Any) -> Any:
    """``policies.X`` -> ``marl_crowd.policies.X`` (and ``safety.X``), the path of the same class
    since the packages moved under ``marl_crowd``; any other value as it is. Never the legacy
    top-level module: that name now belongs to whatever else is installed as ``policies``."""
    if isinstance(name, str) and name.partition(":")[0].split(".")[0] in LEGACY_PACKAGES:
        return f"marl_crowd.{name}"
    return name


def current_class_names(cfg: Any) -> Any:
    """``cfg`` (a model config: dicts and lists) with every ``class_name`` entry through
    :func:`current_class_name`; a new object, ``cfg`` is left as it is."""
    if isinstance(cfg, dict):
        return {
            key: current_class_name(value) if key == "class_name" else current_class_names(value)
            for key, value in cfg.items()
        }
    if isinstance(cfg, (list, tuple)):
        return type(cfg)(current_class_names(item) for item in cfg)
    return cfg


def check_model_classes(cfg: Any, path: str) -> None:
    """Refuse a config whose ``class_name`` entries (rsl-rl builds each model from one) name anything
    but a ``torch.nn.Module`` subclass, or a module outside :data:`MODEL_PACKAGES` that nothing has
    imported: building the actor calls that class, and importing a module runs it."""
    if isinstance(cfg, (list, tuple)):
        for item in cfg:
            check_model_classes(item, path)
    if not isinstance(cfg, dict):
        return
    for key, value in cfg.items():
        if key == "class_name":
            _check_model_class(value, path)
        else:
            check_model_classes(value, path)


def _check_model_class(name: Any, path: str) -> None:
    def refuse(why: str) -> UnreadableFileError:
        return UnreadableFileError(f"{path} is not a readable robot policy: its model class {name!r} {why}")

    if not isinstance(name, str) or not name:
        raise refuse("is not an import path")
    module_name = name.rpartition(":")[0] if ":" in name else name.rpartition(".")[0]
    allowed = any(module_name == package or module_name.startswith(f"{package}.") for package in MODEL_PACKAGES)
    if module_name and not allowed and module_name not in sys.modules:
        raise refuse(
            f"lies outside the packages {', '.join(MODEL_PACKAGES)} and nothing imported its module; "
            "import it before loading the file"
        )
    from rsl_rl.utils import resolve_callable

    try:
        found = resolve_callable(name)
    except (ImportError, AttributeError, ValueError) as error:
        raise refuse(f"does not resolve ({error})") from error
    if not (isinstance(found, type) and issubclass(found, torch.nn.Module)):
        raise refuse("is not a torch.nn.Module class")


def hold_unseen_inputs(actor: torch.nn.Module) -> int:
    """Make ``actor``'s observation normalisers map every input that never varied in training
    (its running std is 0, e.g. the pedestrian radius in a world of equal pedestrians) to 0, the
    value it always had; returns how many inputs that holds.

    Why: rsl-rl's normaliser divides by ``std + eps`` (eps 0.01), so a change the policy never saw
    (radius 0.4 -> 0.5 m) reaches the network as a 10-sigma input, through first-layer weights that
    never got a gradient. Holding such inputs asks what the policy does when only the world changes
    (a safety layer still reads the true observation); the default leaves the policy as trained."""
    from rsl_rl.modules import EmpiricalNormalization

    held = 0
    for module in actor.modules():
        if isinstance(module, EmpiricalNormalization):
            unseen = module._std == 0
            module._std[unseen] = math.inf  # (x - mean) / (inf + eps) = 0 for any finite input
            held += int(unseen.sum())
    return held


def load_policy(path: str, hold_unseen: bool = False) -> RobotPolicy:
    """Rebuild the actor of a policy file as a deterministic controller; ``hold_unseen``: see
    :func:`hold_unseen_inputs`."""
    from rsl_rl.utils import resolve_class
    from tensordict import TensorDict

    data = read_policy_file(path)
    if "class_name" not in data["actor_cfg"]:
        raise UnreadableFileError(
            f"{path} is not a readable robot policy: its actor config names no class_name; {HINT}"
        )
    check_model_classes(data["actor_cfg"], path)
    actor_class, actor_cfg = resolve_class(data["actor_cfg"])
    try:
        obs = TensorDict({"policy": torch.zeros(1, data["obs_dim"])}, batch_size=[1])
        actor = actor_class(obs, {"actor": ["policy"]}, "actor", data["num_actions"], **actor_cfg)
    except (TypeError, ValueError, KeyError, RuntimeError) as error:  # what a config the class cannot take raises
        raise UnreadableFileError(
            f"{path} is not a readable robot policy: its actor config does not build a "
            f"{data['actor_cfg']['class_name']} ({type(error).__name__}: "
            f"{str(error).splitlines()[0] if str(error) else ''}); {HINT}"
        ) from error
    load_weights(actor, data["state_dict"], path, "robot policy")
    if hold_unseen:
        hold_unseen_inputs(actor)
    return RobotPolicy(actor, data["method"], data["layout"], data["metadata"])
