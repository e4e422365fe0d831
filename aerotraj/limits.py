"""The limits of what one mission takes in one go, checked by every input reader before planning.

An input past a limit is refused with an `InputError` naming the field, the value and the limit,
which the CLI prints as one line (exit code 2). The limits sit well above real buildings and survey
areas and well below the mistakes that would otherwise plan for minutes: a footprint in the wrong
unit or CRS, a height in centimetres, a city as one building, swapped coordinates
(`aerotraj.geo` names those).

- `MAX_FOOTPRINT_EXTENT` 500 m: no two points of one building's footprint farther apart. The
  largest single buildings a drone survey plans around in one flight plan (a stadium, about
  300 m; an airport terminal or a shopping centre, 200-400 m) fit; larger ones (an aircraft factory
  is over 1 km long) are planned in parts (their `building:part`s, `plan --id`), which also keeps
  each part's flight within a few batteries.
- `MAX_BUILDING_HEIGHT` 850 m: a building's top above its ground. The tallest building (Burj
  Khalifa) is 828 m, so every real building passes. Legal ceilings are not enforced: they depend on
  the country and the permit (EU open category 120 m above the ground; US Part 107 400 ft, but up to
  400 ft above a structure within 400 ft of it, so a tall building may be flown legally all the way
  up). `aerotraj plan` warns when a flight goes above `LEGAL_CEILING`.
- `MAX_VERTICES` 2000: the vertices of one building, all its rings together: the OSM API's limit on
  the nodes of one way, so no outline that OSM holds is refused. Every side of a footprint is a wall
  face with cells of its own, so what many short sides cost to plan is bounded by the cell count
  below, not by this.
- `MAX_TOUR_CELLS` 1000: the cells of one tour (the sides, or the roof) that `aerotraj plan`
  routes. Up to this size the route's work budget (`plan.tsp_budget`, by the tour's size) keeps
  its solve short; above it the heuristic's first local search alone takes minutes and then hours
  (docs/measurements.md, "Planning effort"). `plan --force` lifts it.
- `MAX_FACE_CELLS` 50,000: both tours' cells times the building's faces. Connecting the cells
  safely measures points along every candidate leg against every face, so a footprint of many short
  sides (a finely drawn round building) costs minutes at few cells; at this limit the connections
  take about as long as a large tour's route (docs/measurements.md). `plan --force` lifts it;
  an outline simplified to fewer, longer sides plans faster.
- `MAX_AREA_EXTENT` 2000 m: no two points of a recon area of interest farther apart. One recon
  battery at the defaults (4 m/s, 25 min) flies 6 km of lines, a few tenths of a km²; an area 2 km
  across is already several flights, and a larger one is almost always a mistake (a whole town, the
  bounding box of a country, a coordinate in the wrong slot).
- WGS84 ranges (longitude within +-180 degrees, latitude within +-90) and one mission area per
  file (`aerotraj.geo.MAX_AREA_RADIUS`) are `aerotraj.geo`'s.
"""

from __future__ import annotations

import numpy as np

from aerotraj.errors import require

MAX_FOOTPRINT_EXTENT = 500.0  # m
MAX_BUILDING_HEIGHT = 850.0  # m, top above the building's ground
MAX_VERTICES = 2000  # per building, all rings
MAX_TOUR_CELLS = 1000  # per tour (sides, roof)
MAX_FACE_CELLS = 50_000  # both tours' cells x the building's faces
MAX_AREA_EXTENT = 2000.0  # m
LEGAL_CEILING = 120.0  # m above the ground: the EU open category's ceiling (US: 400 ft); a warning


def extent(points) -> float:
    """Metres between the two points of (N, 2) farthest apart (the diameter of their hull)."""
    import shapely

    pts = np.asarray(points, float)[:, :2]
    hull = shapely.convex_hull(shapely.multipoints(pts))
    ring = np.asarray(shapely.get_coordinates(hull))
    return float(np.max(np.linalg.norm(ring[:, None] - ring[None], axis=-1))) if len(ring) > 1 else 0.0


def check_footprint(rings, field: str = "footprint") -> None:
    """One building's ENU rings (outer first, then courtyards): vertex count and extent."""
    count = sum(len(r) for r in rings)
    require(count <= MAX_VERTICES, field, f"{count} vertices",
            f"a building may have at most {MAX_VERTICES} vertices (the OSM API's limit for one way); simplify the outline")
    size = extent(rings[0])
    require(size <= MAX_FOOTPRINT_EXTENT, field, f"{size:.0f} m across",
            f"one building's footprint may be at most {MAX_FOOTPRINT_EXTENT:g} m across (a stadium is about 300 m); "
            "plan a larger one in parts, and check the coordinates are WGS84 [lon, lat] degrees")


def check_height(value: float, field: str = "height") -> None:
    """A building's top above its ground (m)."""
    require(value <= MAX_BUILDING_HEIGHT, field, value,
            f"a building's top must be at most {MAX_BUILDING_HEIGHT:g} m above its ground (the tallest building is 828 m); "
            "check the unit (metres)")


def check_building(building) -> None:
    """A Building (footprint, holes, top, base; duck-typed) within the footprint and height limits."""
    check_footprint([building.footprint, *building.holes])
    check_height(building.top - building.base)


def check_area(points, field: str = "area") -> None:
    """A recon area of interest (ENU (N, 2), its outline or its buildings' points)."""
    size = extent(points)
    require(size <= MAX_AREA_EXTENT, field, f"{size:.0f} m across",
            f"a recon area of interest may be at most {MAX_AREA_EXTENT:g} m across (one recon battery covers a few "
            "tenths of a km²); split it into parts, and check the coordinates are WGS84 [lon, lat] degrees")
