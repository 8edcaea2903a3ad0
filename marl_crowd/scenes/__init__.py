"""Scenarios with static geometry: one module each, on the base of :mod:`marl_crowd.scenes.static`.

They are registered in :data:`marl_crowd.scenarios.SCENARIOS` under the names of :data:`STATIC_SCENARIOS`.
"""

from __future__ import annotations

from marl_crowd.scenes.corridor import Corridor, ParallelTraffic
from marl_crowd.scenes.doorway import Doorway
from marl_crowd.scenes.intersection import Intersection
from marl_crowd.scenes.map_file import MapScenario
from marl_crowd.scenes.room import Room

STATIC_SCENARIOS = {
    "corridor": Corridor,
    "doorway": Doorway,
    "intersection": Intersection,
    "parallel_traffic": ParallelTraffic,
    "room": Room,
    "map": MapScenario,
}

__all__ = ["STATIC_SCENARIOS", "Corridor", "Doorway", "Intersection", "MapScenario", "ParallelTraffic", "Room"]
