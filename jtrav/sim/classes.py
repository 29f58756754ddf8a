"""Terrain classes of the synthetic world: one record per class, the only place a class is defined.

Each record holds everything the simulator knows about a class: albedo, slip curve, the name of
its micro-geometry recipe (terrain.py), rock affinity, planner cost, vibration hardness. Adding a
class means adding a record here (and a micro-geometry recipe if it needs a new one); asking for a
class that has no record is an error (`get`), never a silent default. Sources: docs/sim.md.
NumPy only.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class TerrainClass:
    name: str
    albedo: tuple            # (mean, sd) of the visible albedo
    slip: tuple              # (theta50_deg, width_deg, ceiling, flat-ground slip) of the uphill logistic
    micro: str               # micro-geometry recipe (the recipes of terrain.make_terrain), or "rock" (stamped rocks, not blended)
    rock_affinity: float     # rock cover relative to the region's k
    planner_cost: float      # cost per metre of a wheel on it, before the sol's route policy
    hardness: float          # vibration transmitted by wheel impacts (1 = bedrock)
    sandy: bool = False      # gathers in lows; the route policies' "sand" (slips early on slopes)
    outcrop: bool = False    # crops out on highs

    @property
    def blended(self) -> bool:
        """Part of the smooth class mixture (rocks are stamped on top instead)."""
        return self.micro != "rock"


# Slip: Heverly et al. 2013 logistic fits (our fit): sand 13.5/1.5, bedrock 24/2, cohesive soil
# 27/2, ceiling 0.77 (Arvidson et al. 2017). Gravel, flat-ground slips, albedos, affinities,
# costs and hardness are approximations (docs/sim.md).
RECORDS = (
    TerrainClass("bedrock", (0.21, 0.03), (24.0, 2.0, 0.77, 0.01), "cracked", 1.2, 0.0, 1.0, outcrop=True),
    TerrainClass("layered_bedrock", (0.22, 0.035), (24.0, 2.0, 0.77, 0.015), "terraced", 1.0, 0.0, 1.0, outcrop=True),
    TerrainClass("regolith", (0.19, 0.025), (27.0, 2.0, 0.77, 0.025), "rough", 0.9, 0.0, 0.7),
    TerrainClass("gravel", (0.18, 0.03), (19.0, 2.5, 0.77, 0.035), "pebbly", 1.4, 0.0, 0.9),
    TerrainClass("sand", (0.17, 0.025), (13.5, 1.5, 0.77, 0.05), "smooth", 0.25, 0.6, 0.4, sandy=True),
    TerrainClass("ripples", (0.175, 0.025), (13.5, 1.5, 0.77, 0.06), "rippled", 0.1, 2.5, 0.4, sandy=True),
    TerrainClass("dune", (0.165, 0.025), (13.5, 1.5, 0.77, 0.05), "dune", 0.05, 3.0, 0.35, sandy=True),
    TerrainClass("rock", (0.19, 0.04), (24.0, 2.0, 0.77, 0.01), "rock", 0.0, 0.0, 1.0),
)

CLASSES = tuple(r.name for r in RECORDS)                 # index -> name; truth class maps store these indices
CLASS_INDEX = {name: i for i, name in enumerate(CLASSES)}
BLENDED = tuple(r.name for r in RECORDS if r.blended)     # the classes of the smooth mixture, in index order
_BY_NAME = {r.name: r for r in RECORDS}
assert BLENDED == CLASSES[: len(BLENDED)], "blended classes come first, so their mixture index is their class index"


def get(name: str) -> TerrainClass:
    """The record of class `name`; KeyError naming the known classes otherwise."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown terrain class {name!r}; classes are {CLASSES}") from None


def table(field: str) -> np.ndarray:
    """A per-class column in CLASSES order (C, or C x K for tuple fields)."""
    return np.array([getattr(r, field) for r in RECORDS], dtype=np.float64)


def index_of(names) -> np.ndarray:
    return np.array([CLASS_INDEX[get(n).name] for n in names], dtype=np.int64)


def check_names(names, *, where: str) -> None:
    """ValueError unless `names` (e.g. a truth config's class list) is this module's CLASSES."""
    if tuple(names) != CLASSES:
        raise ValueError(f"{where}: classes {tuple(names)} differ from the simulator's {CLASSES}")
