"""Which model drives which pedestrian: a single policy, a mixture, or one name per pedestrian.

``pedestrians.policy`` may be

* a name: ``"external"`` (actions come through the env's ``step``), any entry of
  :data:`~marl_crowd.pedestrians.PEDESTRIAN_POLICIES` -- optionally with parameters of its config
  dataclass in brackets, ``"sfm[ki=2.0]"``, over the world's block (``sfm_ki``...) or the
  model's defaults -- or the path of a learned-pedestrian checkpoint (``*.pt``);
* a mixture ``{"sfm": 0.5, "orca": 0.5}``: fractions of the crowd (summing to 1), assigned to
  consecutive pedestrians in the order given, rounded so that the counts add up;
* a sequence of names, one per pedestrian.

The config validates ``pedestrians.policy`` with :func:`assignment`, so this module does not
import the config: :func:`build_drivers` reads the few fields it needs (:class:`ModelParameters`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import Tensor

from marl_crowd.pedestrians import PEDESTRIAN_POLICIES
from marl_crowd.policies.pedestrians import LearnedPedestrian, ORCAConfig, PedestrianPolicy, SocialForceConfig
from marl_crowd.policies.registry import split_options

EXTERNAL = "external"


def is_checkpoint(name: str) -> bool:
    """Whether the driver name ``name`` is the path of a learned-pedestrian checkpoint."""
    return name.endswith(".pt") or os.sep in name


def check_driver_name(name: Any) -> None:
    """Raise ValueError unless ``name`` is a driver: external, registered (its parameters in brackets,
    if any, fields of its config) or an existing checkpoint."""
    if not isinstance(name, str):
        raise ValueError(f"policy names must be strings, got {name!r}")
    if is_checkpoint(name):
        if not os.path.isfile(name):
            raise ValueError(f"no learned-pedestrian checkpoint at {name!r}")
        return
    base, given = split_options(name, "pedestrian policy")
    if given and base in PEDESTRIAN_POLICIES:
        model = PEDESTRIAN_POLICIES.resolve(base)
        allowed = [f.name for f in dataclasses.fields(model.config)]
        unknown = sorted(set(given) - set(allowed))
        if unknown:
            raise ValueError(f"pedestrian policy {base!r} has no parameter(s) {unknown}; its parameters: {allowed}")
        try:
            model.config(**given)
        except (ValueError, TypeError) as error:
            raise ValueError(f"pedestrian policy {name!r}: {error}") from None
    elif name != EXTERNAL and name not in PEDESTRIAN_POLICIES:
        raise ValueError(
            f"unknown policy {name!r}; use one of {sorted([EXTERNAL, *PEDESTRIAN_POLICIES])} or a "
            "checkpoint path (*.pt) (plug-ins add models through the entry-point group marl_crowd.pedestrians)"
        )


def assignment(policy: str | Mapping[str, float] | Sequence[str], num_pedestrians: int) -> tuple[str, ...]:
    """The driver name of each of ``num_pedestrians`` pedestrians; validates ``policy``.

    Raises:
        ValueError, whose message the config prefixes with the name of the field.
    """
    if isinstance(policy, str):
        check_driver_name(policy)
        return (policy,) * num_pedestrians
    if isinstance(policy, Mapping):
        if not policy:
            raise ValueError("a mixture must name at least one policy")
        for name, fraction in policy.items():
            check_driver_name(name)
            if isinstance(fraction, bool) or not (isinstance(fraction, (int, float)) and 0 <= fraction <= 1):
                raise ValueError(f"the fraction of {name!r} must be in [0, 1], got {fraction!r}")
        if abs(sum(policy.values()) - 1.0) > 1e-6:
            raise ValueError(f"mixture fractions must sum to 1, got {dict(policy)}")
        names, bounds, cumulative = tuple(policy), [], 0.0
        for name in names:
            cumulative += policy[name]
            bounds.append(round(cumulative * num_pedestrians))
        counts = [b - a for a, b in zip([0] + bounds[:-1], bounds, strict=True)]
        return tuple(name for name, count in zip(names, counts, strict=True) for _ in range(count))
    if not isinstance(policy, Sequence):
        raise ValueError(f"must be a name, a mixture {{name: fraction}} or a sequence of names, got {policy!r}")
    names = tuple(policy)
    if len(names) != num_pedestrians:
        raise ValueError(f"{len(names)} names for {num_pedestrians} pedestrians; give one name per pedestrian")
    for name in names:
        check_driver_name(name)
    return names


class ModelParameters(Protocol):
    """What building the pedestrian models reads of a ``PedestrianConfig``."""

    sfm: SocialForceConfig
    orca: ORCAConfig
    react_to_robots: bool


@dataclass
class DriverGroup:
    """Pedestrians ``index`` (P_g,) long driven by ``policy`` (None for external ones)."""

    name: str
    policy: PedestrianPolicy | None
    index: Tensor


def build_drivers(names: tuple[str, ...], parameters: ModelParameters, device: torch.device) -> list[DriverGroup]:
    """One group per distinct driver name of ``names`` (one per pedestrian), in order of first appearance."""
    groups = []
    for name in dict.fromkeys(names):
        index = torch.tensor([p for p, n in enumerate(names) if n == name], dtype=torch.long, device=device)
        policy: PedestrianPolicy | None
        if name == EXTERNAL:
            policy = None
        elif is_checkpoint(name):
            policy = LearnedPedestrian.from_checkpoint(name)
        else:
            base, given = split_options(name, "pedestrian policy")
            model = PEDESTRIAN_POLICIES.resolve(base)
            settings = model.parameters(parameters)
            if given:  # the name's own parameters, over the world's block or the defaults
                settings = dataclasses.replace(settings, **given)
            policy = model.build(settings, parameters.react_to_robots)
        groups.append(DriverGroup(name, policy, index))
    return groups
