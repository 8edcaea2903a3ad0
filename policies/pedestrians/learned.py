"""Learned pedestrians: an MLP from the pedestrian observation to a velocity, saved as a checkpoint.

Checkpoint format (``torch.save`` of a dict, version :data:`FORMAT_VERSION`)::

    {"format": "marl_crowd.learned_pedestrian", "version": 1,
     "hidden_sizes": [64, 64], "activation": "tanh",
     "observation": {"num_neighbors": 4, "sensing_radius": 5.0, "see_robots": False},
     "state_dict": {...}, "metadata": {...free-form: how it was trained...}}

Everything needed to rebuild the observation travels with the weights, so a checkpoint drives
pedestrians in any world whatever that world's own observation settings are.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from marl_crowd.policies.files import STATE_DICT, UnreadableFileError, load_weights, read_torch_file, save_torch_file
from marl_crowd.policies.observation import NEIGHBOUR_DIM, PEDESTRIAN_STATE_DIM, pedestrian_observations
from marl_crowd.policies.pedestrians.base import CrowdState, PedestrianPolicy

FORMAT_NAME = "marl_crowd.learned_pedestrian"
FORMAT_VERSION = 1
FILE_KEYS = {
    "hidden_sizes": (list, tuple),
    "activation": str,
    "observation": dict,
    "state_dict": STATE_DICT,
    "metadata": dict,
}
ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


@dataclass
class PedestrianObservationSpec:
    """How the pedestrian observation is built (see :mod:`marl_crowd.policies.observation`)."""

    num_neighbors: int = 4
    sensing_radius: float = 5.0
    see_robots: bool = False

    @property
    def size(self) -> int:
        return PEDESTRIAN_STATE_DIM + self.num_neighbors * NEIGHBOUR_DIM


class PedestrianNet(nn.Module):
    """MLP: observation (..., D) -> velocity (..., 2) m/s, clipped to the preferred speed by the caller."""

    def __init__(
        self, observation: PedestrianObservationSpec, hidden_sizes: tuple[int, ...] = (64, 64), activation: str = "tanh"
    ) -> None:
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
        self.observation = observation
        self.hidden_sizes = tuple(hidden_sizes)
        self.activation = activation
        layers: list[nn.Module] = []
        width = observation.size
        for size in self.hidden_sizes:
            layers += [nn.Linear(width, size), ACTIVATIONS[activation]()]
            width = size
        layers.append(nn.Linear(width, 2))
        self.mlp = nn.Sequential(*layers)

    def forward(self, observations: Tensor) -> Tensor:
        return self.mlp(observations)

    def save(self, path: str | os.PathLike, metadata: dict[str, Any] | None = None, overwrite: bool = False) -> None:
        if os.path.exists(path) and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        save_torch_file(
            {
                "format": FORMAT_NAME,
                "version": FORMAT_VERSION,
                "hidden_sizes": list(self.hidden_sizes),
                "activation": self.activation,
                "observation": asdict(self.observation),
                "state_dict": self.state_dict(),
                "metadata": metadata or {},
            },
            path,
        )

    @staticmethod
    def load(path: str | os.PathLike) -> tuple[PedestrianNet, dict[str, Any]]:
        """Rebuild a saved net. Returns (net, metadata)."""
        data = read_torch_file(
            path,
            "learned-pedestrian checkpoint",
            keys=FILE_KEYS,
            format_name=FORMAT_NAME,
            version=FORMAT_VERSION,
            hint="train one with scripts/train_pedestrians.py",
        )
        what = "learned-pedestrian checkpoint"
        try:
            net = PedestrianNet(
                PedestrianObservationSpec(**data["observation"]), tuple(data["hidden_sizes"]), data["activation"]
            )
        except (TypeError, ValueError, RuntimeError) as error:  # RuntimeError: nn.Linear of a bad size
            raise UnreadableFileError(
                f"{os.fspath(path)} is not a readable {what}: its hidden_sizes, activation and "
                f"observation do not build a network ({error})"
            ) from error
        load_weights(net, data["state_dict"], path, what)
        return net.eval(), data["metadata"]


def observe(state: CrowdState, spec: PedestrianObservationSpec) -> Tensor:
    """(B, P, spec.size) pedestrian observations of a :class:`CrowdState`."""
    return pedestrian_observations(
        state.positions,
        state.velocities,
        state.radii,
        state.present,
        state.goals,
        state.preferred_speeds,
        state.num_robots,
        spec.num_neighbors,
        spec.see_robots,
        spec.sensing_radius,
    )


class LearnedPedestrian(PedestrianPolicy):
    """Drives pedestrians with a :class:`PedestrianNet`; velocities clipped to the preferred speed."""

    def __init__(self, net: PedestrianNet, metadata: dict[str, Any] | None = None) -> None:
        self.net = net
        self.metadata = metadata or {}
        self.react_to_robots = net.observation.see_robots

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike) -> LearnedPedestrian:
        return cls(*PedestrianNet.load(path))

    @torch.no_grad()
    def __call__(self, state: CrowdState) -> Tensor:
        device = state.positions.device
        self.net.to(device)
        velocity = self.net(observe(state, self.net.observation))
        speed = velocity.norm(dim=-1).clamp_min(1e-12)
        return velocity * torch.clamp(state.preferred_speeds / speed, max=1.0).unsqueeze(-1)
