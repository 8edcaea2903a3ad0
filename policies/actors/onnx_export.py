"""Export a policy file's network to ONNX for :class:`marl_crowd.safety.deploy.DeployedPolicy`.

The graph is the actor's deterministic pass up to, not including, any QP: observation ->
normaliser, relative features -> network -> for a plain actor (PPO, CrowdNav++) the control
``controls (N, 2)``; for an actor with a safety layer (the CVaR-BF actor, BarrierNet) the QP's
parameters ``u_nom (N, 2)``, ``beta (N, K)``, ``delta_r (N, K)`` m, ``alpha (N, K)`` 1/s
(``layer_parameters``). The QP is not in the graph -- an active-set solve has no ONNX form -- so
the runtime solves it in numpy from the observation and the settings stored in the file's
metadata (:data:`marl_crowd.safety.deploy.METADATA_KEY`). docs/deploy.md has the example.

Needs ``onnx`` (the ``deploy`` extra) besides the ``rl`` extra that builds the actor.
"""

from __future__ import annotations

import dataclasses
import json
import os
import warnings
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from marl_crowd.policies.actors.export import RobotPolicy, load_policy
from marl_crowd.policies.observation import ObservationLayout
from marl_crowd.safety.deploy import METADATA_KEY

if TYPE_CHECKING:  # rsl-rl is imported where an actor is built or run
    from rsl_rl.models import MLPModel

#: ONNX opset of the export (onnxruntime >= 1.16 runs it).
OPSET = 17
#: The precisions a graph can be exported in.
DTYPES = {"float32": torch.float32, "float64": torch.float64}


class ExportError(ValueError):
    """The policy cannot be exported as a graph that the numpy runtime reproduces."""


class _Network(nn.Module):
    """The actor's pass from observations ``(N, D)`` to its pre-QP outputs, as traceable torch."""

    def __init__(self, actor: MLPModel) -> None:
        super().__init__()
        self.actor = actor
        self.layered = hasattr(actor, "layer_parameters")

    def forward(self, observations: Tensor) -> Tensor | tuple[Tensor, ...]:
        # a plain dict stands in for the TensorDict: the actors only index it by group name
        obs = dict.fromkeys(self.actor.obs_groups, observations)
        if hasattr(self.actor, "geometry_group"):
            obs[self.actor.geometry_group] = observations
        out = self.actor.mlp(self.actor.get_latent(obs))
        if not self.layered:
            return out
        return self.actor.layer_parameters(out, self.actor._parts(obs))


class _ELU(nn.Module):
    """``nn.ELU`` written out: onnxruntime has no double ``Elu`` kernel, and a float64 graph needs one."""

    def __init__(self, alpha: float) -> None:
        super().__init__()
        self.alpha = alpha

    def forward(self, x: Tensor) -> Tensor:
        return torch.where(x > 0, x, self.alpha * (torch.exp(x) - 1.0))


def _spell_out_elu(module: nn.Module) -> None:
    """Replace every ``nn.ELU`` inside ``module`` by :class:`_ELU` (the float64 export)."""
    for name, child in list(module._modules.items()):  # not named_children: it skips a module shared by two slots
        if isinstance(child, nn.ELU):
            setattr(module, name, _ELU(child.alpha))
        elif child is not None:  # a slot registered as None holds no module
            _spell_out_elu(child)


def _check_exportable(actor: MLPModel, method: str) -> None:
    """Refuse what the numpy runtime would silently get wrong, naming the method."""
    groups = list(getattr(actor, "obs_groups", []))
    if len(groups) != 1:
        raise ExportError(f"method {method!r}: the export feeds one observation group, the actor reads {groups}")
    if getattr(actor, "mode", "through_layer") != "through_layer":
        raise ExportError(
            f"method {method!r}: a latent-mode actor's deterministic control maps its heads through "
            "the QP after the Gaussian; only through_layer actors are exported"
        )
    if hasattr(actor, "layer_parameters") and actor.layout.get("frame") != "world":
        raise ExportError(f"method {method!r}: the safety layer needs world-frame observations")


def runtime_settings(policy: RobotPolicy, policy_file: str) -> dict:
    """What :class:`~marl_crowd.safety.deploy.DeployedPolicy` needs besides the graph: method,
    layout, and for a layered actor its ``FilterConfig`` (as a dict) and GMMs; JSON types."""
    actor = policy.actor
    settings = {"method": policy.method, "layout": policy.layout, "policy_file": os.path.basename(policy_file)}
    if hasattr(actor, "layer_parameters"):
        settings["filter"] = dataclasses.asdict(actor.filter.config)
        settings["gmm"], settings["robot_gmm"] = actor.gmm_params, actor.robot_gmm_params
    return json.loads(json.dumps(settings))  # tuples -> lists: what the runtime reads back


def export_onnx(policy_file: str, out_path: str, dtype: str = "float32") -> dict:
    """Write the network of ``policy_file`` (a ``marl_crowd.robot_policy`` file) to ``out_path``
    as ONNX, its runtime settings in the metadata; returns those settings.

    ``dtype``: ``"float32"`` (the network as trained and as the torch policy runs it) or
    ``"float64"`` (observations and weights in double: the graph then reproduces the torch actor
    run in float64 to rounding, which is how the tests tell the export's own error apart from
    float32's; docs/deploy.md, "Parity").

    Raises :class:`ExportError` (naming the method) for an actor the export does not cover:
    one whose network does not trace to ONNX (the error names the exporter's complaint, e.g. an
    operator it lacks), a latent-mode actor, or several observation groups."""
    import onnx

    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {tuple(DTYPES)}, got {dtype!r}")
    policy = load_policy(policy_file)
    method = policy.method
    _check_exportable(policy.actor, method)
    network = _Network(policy.actor.to(DTYPES[dtype])).eval()
    if dtype == "float64":
        _spell_out_elu(network)
    layered = network.layered
    outputs = ["u_nom", "beta", "delta_r", "alpha"] if layered else ["controls"]
    layout = policy.layout
    example = torch.zeros(2, ObservationLayout.from_dict(layout).size, dtype=DTYPES[dtype])
    axes = {"observations": {0: "batch"}, **{name: {0: "batch"} for name in outputs}}
    try:
        # traced with autograd on: under no_grad, nn.MultiheadAttention (CrowdNav++) takes its fused
        # fast path, an operator the TorchScript exporter lacks; with gradients it runs the plain one.
        # The TorchScript exporter (deprecated in torch 2.9) writes one self-contained file; the
        # torch.export one splits the weights off and converts the opset (docs/deploy.md, "What exports").
        with torch.enable_grad(), warnings.catch_warnings():
            # its TracerWarnings flag Python branches on the layout's fixed sizes, not on data
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                network,
                (example,),
                out_path,
                input_names=["observations"],
                output_names=outputs,
                dynamic_axes=axes,
                opset_version=OPSET,
                dynamo=False,
            )
    except Exception as error:  # the exporter raises many kinds; what matters is which method failed
        raise ExportError(
            f"method {method!r} ({type(policy.actor).__name__}): its network does not export to "
            f"ONNX ({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''})"
        ) from error
    settings = runtime_settings(policy, policy_file)
    model = onnx.load(out_path)
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(settings)
    onnx.save(model, out_path)
    return settings
