"""A building among its neighbours (the other buildings of a block): what a flight around it must
keep clear of and what it must cover.

`Among(building, neighbours)` answers what the planner asks of a building (as `Building` and
`PartedBuilding` do) with two differences: its faces are the pieces no neighbour covers (a wall
it shares with the next house is no surface to scan; `aerotraj.world.parts.exposed` cuts them, as
it cuts the faces parts share), and it carries `neighbours`, whose surfaces
`aerotraj.plan.clearance.Clearance` keeps the stand-off from as from the building's own.
`among(building, others, distance)` picks the neighbours a flight could come near.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

from aerotraj.world.parts import surface

REACH = 4.0  # x the stand-off: how far from a building its neighbours are looked for
_BASE_TOL = 1e-3  # m: a bottom higher than the building's ground by more than this is an underside


@dataclass(frozen=True, eq=False)
class Among:
    """`building` (a `Building` or `PartedBuilding`) with the faces its `neighbours` leave exposed."""

    building: object
    neighbours: tuple

    def __getattr__(self, name):  # footprint, base, top, ridge, parts, name, osm_id, contains ... as the building's
        if name.startswith("__") or name == "building":  # copies and pickles look these up before the fields are set
            raise AttributeError(name)
        return getattr(self.building, name)

    @cached_property
    def _surface(self):
        own = tuple(self.building.parts)
        return surface(own + tuple(p for n in self.neighbours for p in n.parts), len(own))

    def wall_faces(self) -> list:
        return [f for _, f in self._surface if f.kind == "wall"]

    def roof_faces(self) -> list:
        return [f for _, f in self._surface if f.kind == "roof"]

    def faces(self) -> list:
        return self.wall_faces() + self.roof_faces()

    def undersides(self) -> list:
        return [f for _, f in self._surface if f.kind == "bottom" and f.polygon[0, 2] > self.building.base + _BASE_TOL]

    def part_faces(self) -> list[list]:
        return [[f for j, f in self._surface if j == i and f.kind != "bottom"] for i in range(len(self.building.parts))]


def among(building, others, distance: float):
    """`building` among those of `others` (not itself) whose footprints come within REACH x the
    stand-off `distance` of its footprint's convex hull (a flight stays near the hull: its legs join
    waypoints at the stand-off, its default origin is looked for within 3 x of it); the building
    itself when none does."""
    hull = building.polygon.convex_hull.buffer(REACH * distance)
    near = tuple(o for o in others if o is not building and (o.osm_id, o.name) != (building.osm_id, building.name)
                 and o.polygon.intersects(hull))
    return Among(building, near) if near else building
