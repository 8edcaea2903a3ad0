"""The "inferred" predictor: a small MLP from an agent's state and neighbours to its next H positions.

Input: the agent's current position, velocity and radius and its M nearest neighbours
(:mod:`marl_crowd.policies.prediction.inputs`); output: its positions at t + dt, ..., t + H dt. No history:
the robot observation's slots are re-sorted by distance every step, so a slot is not the same
agent from one step to the next and a history would need a tracker the observation does not carry;
and the simulated pedestrians are Markov in what the network sees -- the velocity-level SFM relaxes
the *current* velocity toward the goal direction and pushes away from the *current* neighbours,
and the GMM noise is drawn afresh each step. What is hidden (goal, preferred speed) the network
infers from the position in the arena and the velocity. So the actor needs no memory.

The network works in the agent's heading frame (rotated so that its velocity points along +x),
which makes one fit serve every walking direction, and predicts the correction to constant
velocity, so an untrained correction is the constant-velocity predictor.

Checkpoint format (``torch.save`` of a dict, version :data:`FORMAT_VERSION`)::

    {"format": "marl_crowd.trajectory_predictor", "version": 1,
     "spec": {"horizon": 5, "dt": 0.1, "num_neighbors": 4, "sensing_radius": 5.0, "see_robots": False,
              "hidden_sizes": [64, 64], "activation": "tanh"},
     "state_dict": {...}, "metadata": {...free-form: how it was trained, held-out errors...}}

written by ``scripts/train_predictor.py`` and read with :func:`read_predictor_file`.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from marl_crowd.policies.files import STATE_DICT, UnreadableFileError, load_weights, read_torch_file, save_torch_file
from marl_crowd.policies.geometry import rotate
from marl_crowd.policies.observation import RobotObservation
from marl_crowd.policies.prediction.constant_velocity import constant_velocity
from marl_crowd.policies.prediction.inputs import NEIGHBOUR_DIM, inputs_from_observation

FORMAT_NAME = "marl_crowd.trajectory_predictor"
FORMAT_VERSION = 1
FILE_KEYS = {"spec": dict, "state_dict": STATE_DICT, "metadata": dict}
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}
HEADING_FEATURES = 4  # own [x, y] in the heading frame, speed, radius
MIN_SPEED = 1e-3  # m/s below which an agent has no heading: its frame is the world's


@dataclass(frozen=True)
class PredictorSpec:
    """A learned predictor: ``horizon`` steps of ``dt`` s; ``num_neighbors`` nearest agents within
    ``sensing_radius`` m as input, robots among them with ``see_robots``; the MLP's sizes."""

    horizon: int = 5
    dt: float = 0.1
    num_neighbors: int = 4
    sensing_radius: float = 5.0
    see_robots: bool = False
    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "tanh"

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        checks = [
            (isinstance(self.horizon, int) and self.horizon >= 1, "horizon", "an integer >= 1 (steps)"),
            (isinstance(self.dt, (int, float)) and self.dt > 0, "dt", "> 0 seconds"),
            (isinstance(self.num_neighbors, int) and self.num_neighbors >= 1, "num_neighbors", "an integer >= 1"),
            (isinstance(self.sensing_radius, (int, float)) and self.sensing_radius > 0, "sensing_radius", "> 0 m"),
            (isinstance(self.see_robots, bool), "see_robots", "True or False"),
            (all(isinstance(s, int) and s >= 1 for s in self.hidden_sizes), "hidden_sizes", "integers >= 1"),
            (self.activation in ACTIVATIONS, "activation", f"one of {sorted(ACTIVATIONS)}"),
        ]
        for ok, name, allowed in checks:
            if not ok:
                raise ValueError(f"PredictorSpec.{name} must be {allowed}, got {getattr(self, name)!r}")

    @property
    def input_size(self) -> int:
        return HEADING_FEATURES + self.num_neighbors * NEIGHBOUR_DIM


def heading_frame(velocities: Tensor) -> tuple[Tensor, Tensor]:
    """cos, sin (...) of each agent's heading from its velocity (..., 2); (1, 0) when it stands."""
    speed = velocities.norm(dim=-1)
    moving = speed > MIN_SPEED
    safe = torch.where(moving, speed, torch.ones_like(speed))
    cos = torch.where(moving, velocities[..., 0] / safe, torch.ones_like(speed))
    sin = torch.where(moving, velocities[..., 1] / safe, torch.zeros_like(speed))
    return cos, sin


class PredictorNet(nn.Module):
    """own (..., 5), neighbours (..., M, 6) -> positions (..., H, 2) m in the inputs' (world) frame."""

    input_mean: Tensor  # buffers (register_buffer), declared for the type checker
    input_std: Tensor

    def __init__(self, spec: PredictorSpec) -> None:
        super().__init__()
        self.spec = spec
        layers: list[nn.Module] = []
        width = spec.input_size
        for size in spec.hidden_sizes:
            layers += [nn.Linear(width, size), ACTIVATIONS[spec.activation]()]
            width = size
        head = nn.Linear(width, 2 * spec.horizon)
        self.mlp = nn.Sequential(*layers, head)
        nn.init.zeros_(head.weight)  # start as the constant-velocity predictor
        nn.init.zeros_(head.bias)
        # input standardisation, fitted to the training data (set_normalization) and saved with the weights
        self.register_buffer("input_mean", torch.zeros(spec.input_size))
        self.register_buffer("input_std", torch.ones(spec.input_size))

    def features(self, own: Tensor, neighbours: Tensor) -> Tensor:
        """(..., input_size) network inputs in each agent's heading frame, before standardisation."""
        return self._features(own, neighbours, *heading_frame(own[..., 2:4]))

    def _features(self, own: Tensor, neighbours: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        position = rotate(own[..., :2], cos, -sin)  # rotations by -heading
        speed = own[..., 2:4].norm(dim=-1, keepdim=True)
        vectors = rotate(neighbours[..., :4].unflatten(-1, (2, 2)), cos[..., None, None], -sin[..., None, None])
        others = torch.cat([vectors.flatten(-2), neighbours[..., 4:]], dim=-1)
        return torch.cat([position, speed, own[..., 4:5], others.flatten(-2)], dim=-1)

    def set_normalization(self, own: Tensor, neighbours: Tensor) -> None:
        """Standardise the inputs with the mean and std of these samples (S, 5), (S, M, 6)."""
        features = self.features(own, neighbours)
        self.input_mean.copy_(features.mean(0))
        self.input_std.copy_(features.std(0).clamp_min(1e-3))

    def forward(self, own: Tensor, neighbours: Tensor) -> Tensor:
        cos, sin = heading_frame(own[..., 2:4])
        x = (self._features(own, neighbours, cos, sin) - self.input_mean) / self.input_std
        correction = rotate(self.mlp(x).unflatten(-1, (self.spec.horizon, 2)), cos.unsqueeze(-1), sin.unsqueeze(-1))
        return constant_velocity(own[..., :2], own[..., 2:4], self.spec.horizon, self.spec.dt) + correction

    def save(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None, overwrite: bool = False) -> None:
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        save_torch_file(checkpoint(self, metadata), path)


def checkpoint(net: PredictorNet, metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    """The checkpoint dict of ``net`` (what :meth:`PredictorNet.save` writes)."""
    spec = asdict(net.spec)
    spec["hidden_sizes"] = list(spec["hidden_sizes"])
    return {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "spec": spec,
        "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
        "metadata": metadata or {},
    }


def read_predictor_file(path: str | os.PathLike) -> dict[str, Any]:
    """The checked content of a predictor checkpoint; FileNotFoundError without a file,
    :class:`~marl_crowd.policies.files.UnreadableFileError` naming what is wrong with a bad one."""
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"no trajectory-predictor checkpoint at {os.fspath(path)}; train one with "
            f"scripts/train_predictor.py --out {os.fspath(path)}"
        )
    data = read_torch_file(
        path,
        "trajectory-predictor checkpoint",
        keys=FILE_KEYS,
        format_name=FORMAT_NAME,
        version=FORMAT_VERSION,
        hint="train one with scripts/train_predictor.py",
    )
    net_from_checkpoint(data, path)  # the spec and the weights must build a network, here rather than mid-run
    return data


def net_from_checkpoint(
    data: dict[str, Any], path: str | os.PathLike = "the predictor checkpoint in its config"
) -> PredictorNet:
    """Rebuild the network of a checkpoint dict (:func:`read_predictor_file`, :func:`checkpoint`);
    ``path`` (where the dict came from) names it in the UnreadableFileError of a spec or weights
    that do not build one."""
    try:
        net = PredictorNet(PredictorSpec(**data["spec"]))
    except (TypeError, ValueError) as error:
        raise UnreadableFileError(
            f"{os.fspath(path)} is not a readable trajectory-predictor checkpoint: its spec "
            f"{data['spec']!r} is not a predictor's ({error})"
        ) from error
    load_weights(net, data["state_dict"], path, "trajectory-predictor checkpoint")
    return net.eval()


class LearnedPredictor(nn.Module):
    """``predictor(parts) -> (N, K, H, 2)``: a :class:`PredictorNet` applied to the K observed slots,
    each with its nearest observed neighbours; its weights are frozen (a pretrained predictor, as
    CrowdNav++'s), and travel in the state dict of the model that holds it."""

    needs_world_frame = True  # it reads absolute positions (where in the arena an agent walks)

    def __init__(self, net: PredictorNet) -> None:
        super().__init__()
        self.net = net.requires_grad_(False)
        self.horizon, self.dt = net.spec.horizon, net.spec.dt

    @classmethod
    def from_checkpoint(cls, data: dict[str, Any]) -> LearnedPredictor:
        return cls(net_from_checkpoint(data))

    def forward(self, parts: RobotObservation) -> Tensor:
        spec = self.net.spec
        return self.net(*inputs_from_observation(parts, spec.num_neighbors, spec.sensing_radius, spec.see_robots))
