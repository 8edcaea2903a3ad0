"""A predictor from a plain config dict: how an actor's config names the predictor it holds.

* ``{"kind": "constant_velocity", "horizon": 5, "dt": 0.1}``;
* ``{"kind": "learned", "checkpoint": <the content of a predictor checkpoint>}`` -- the weights
  themselves, not a path, so an actor config (and the policy file that stores it) rebuilds the
  actor on any machine.

Both predictors map a robot observation's parts to ``(N, K, H, 2)`` positions and carry
``horizon``, ``dt`` and ``needs_world_frame``.
"""

from __future__ import annotations

from typing import Any

from marl_crowd.policies.prediction.constant_velocity import ConstantVelocityPredictor
from marl_crowd.policies.prediction.learned import LearnedPredictor

PREDICTORS = ("constant_velocity", "learned")
#: What ``build_predictor`` returns.
Predictor = ConstantVelocityPredictor | LearnedPredictor


def build_predictor(config: dict[str, Any]) -> Predictor:
    """The predictor module a config dict describes (see the module docstring)."""
    if not isinstance(config, dict) or config.get("kind") not in PREDICTORS:
        kind = config.get("kind") if isinstance(config, dict) else config
        raise ValueError(f"predictor kind must be one of {PREDICTORS}, got {kind!r}")
    options = {key: value for key, value in config.items() if key != "kind"}
    if config["kind"] == "constant_velocity":
        return ConstantVelocityPredictor(**options)
    if set(options) != {"checkpoint"}:
        raise ValueError(f"a learned predictor config holds exactly 'checkpoint', got {sorted(options)}")
    return LearnedPredictor.from_checkpoint(options["checkpoint"])
