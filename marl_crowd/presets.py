"""Named world presets: the paper's out-of-distribution cases (§V-D), a faster crowd, and the
uniform world that was the default before the world of the paper's code.

A preset is a set of flat world options; ``make_world(..., preset="ood_dense")``,
``parallel_env(preset=...)`` and ``reset(options={"preset": ...})`` apply it, and explicit
options win over it.
"""

from __future__ import annotations

from typing import Any

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "ood_orca": {"pedestrian_policy": "orca"},  # I: ORCA pedestrians instead of Social Force
    "ood_dense": {"num_pedestrians": 30},  # II: 30 pedestrians instead of 20
    "ood_large": {"pedestrian_radius": 0.5},  # III: pedestrian radius 0.5 m instead of 0.4 m
    "ood_fast": {"pedestrian_speed_range": (1.0, 2.0)},  # a faster crowd: U[1, 2] m/s instead of U[0.5, 1.5]
    # The former default world: uniform starts and goals in the arena (no walls, ungated and
    # unclipped motion noise, pedestrians arrive within 0.3 m), omega_max 1.5 rad/s, 5 m sensing.
    "uniform": {"scenario": "random", "omega_max": 1.5, "sensing_radius": 5.0},
}


def preset_options(name: str) -> dict[str, Any]:
    """The flat world options of the preset ``name`` (a copy)."""
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
    return dict(PRESETS[name])
