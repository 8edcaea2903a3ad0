"""Save a trained robot actor as one self-contained file and load it back as a controller.

rsl-rl's own exports (TorchScript / ONNX) trace ``MLPModel``'s plain MLP forward and would drop
the safety layer of the CVaR-BF actor (a numba QP that TorchScript cannot script), so a policy is
saved as its actor config + state dict and rebuilt here with its real forward.

File format (``torch.save`` dict): ``{"format": "marl_crowd.robot_policy", "version": 1,
"method", "layout", "actor_cfg", "obs_dim", "num_actions", "state_dict", "metadata"}``.
"""

from __future__ import annotations

import copy
import os
from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor

from policies.safety_pass import SafetyPass

FORMAT_NAME = "marl_crowd.robot_policy"
FORMAT_VERSION = 1


def export_policy(actor: torch.nn.Module, path: str, method: str, layout: dict, actor_cfg: dict,
                  metadata: dict[str, Any] | None = None, overwrite: bool = False) -> None:
    """Write ``actor`` (an rsl-rl model built from ``actor_cfg``) to ``path``."""
    if os.path.exists(path) and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
    torch.save({"format": FORMAT_NAME, "version": FORMAT_VERSION, "method": method, "layout": dict(layout),
                "actor_cfg": copy.deepcopy(actor_cfg),
                "obs_dim": layout["robot_state_dim"] + layout["num_obstacles"] * layout["obstacle_dim"],
                "num_actions": int(actor.distribution.output_dim if actor.distribution is not None else 2),
                "state_dict": {k: v.cpu() for k, v in actor.state_dict().items()}, "metadata": metadata or {}}, path)


class RobotPolicy:
    """A loaded policy: ``policy(observations (N, D)) -> controls (N, 2)``, deterministic."""

    def __init__(self, actor: torch.nn.Module, method: str, layout: dict, metadata: dict) -> None:
        self.actor, self.method, self.layout, self.metadata = actor.eval(), method, layout, metadata

    @torch.inference_mode()
    def __call__(self, observations: Tensor) -> Tensor:
        obs = TensorDict({"policy": observations}, batch_size=[observations.shape[0]])
        if hasattr(self.actor, "deterministic_controls"):
            return self.actor.deterministic_controls(obs)
        return self.actor(obs)

    @property
    def safety_layer(self) -> SafetyPass | None:
        """What the actor's safety layer did at the last call (None without a layer)."""
        last = getattr(self.actor, "_last", None)
        if last is None or last[1] is None:
            return None
        parts, layer = last
        return SafetyPass(layer.u_nom, layer.beta, layer.delta_r, layer.u_safe, layer.info.qp.infeasible,
                          parts.obstacle_mask.any(1))


def load_policy(path: str) -> RobotPolicy:
    from rsl_rl.utils import resolve_class

    if not os.path.isfile(path):
        raise FileNotFoundError(f"no policy file at {path}")
    data = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a marl_crowd robot policy (format {FORMAT_NAME!r}); export one with "
                         "scripts/train.py --export or marl_crowd.training.export_run_policy")
    if data.get("version") != FORMAT_VERSION:
        raise ValueError(f"{path} has policy format version {data.get('version')}, this code reads {FORMAT_VERSION}")
    actor_class, actor_cfg = resolve_class(data["actor_cfg"])
    obs = TensorDict({"policy": torch.zeros(1, data["obs_dim"])}, batch_size=[1])
    actor = actor_class(obs, {"actor": ["policy"]}, "actor", data["num_actions"], **actor_cfg)
    actor.load_state_dict(data["state_dict"])
    return RobotPolicy(actor, data["method"], data["layout"], data["metadata"])
