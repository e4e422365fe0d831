"""How big a collection plan's problem is before it is solved: the cells of each tour.

The route's cost grows with the cells of a tour (the TSP over them), and the cost of connecting
them safely with the cells times the faces (every leg is checked against every face), so
`run_collection` refuses a building past `PlannerConfig.max_cells` or `max_face_cells`
(`aerotraj.limits`) before it builds the graph, rather than work on it for minutes. The estimate takes
each face's cell grid as `mesh_chart` lays it (the face's extent over the cell size, the cells a
face's own outline leaves empty subtracted by its area), with the cell size computed once per
angle between face and spin axis: a spinning LiDAR's density is the same all around its axis, so
every wall of a sides tour gets the same cells.
"""

from __future__ import annotations

import math

import numpy as np

from aerotraj.errors import InputError
from aerotraj.lidar import LidarSpec
from aerotraj.plan.unfold import footprint_on_face, roof_spin_axis, unfold_roof, unfold_sides

_VERTICAL = np.array([0.0, 0.0, 1.0])


def _chart_cells(chart, cell_u: float, cell_v: float) -> int:
    lo, hi = chart.polygon.min(axis=0), chart.polygon.max(axis=0)
    nu = max(1, math.ceil((hi[0] - lo[0]) / cell_u - 1e-9))
    nv = max(1, math.ceil((hi[1] - lo[1]) / cell_v - 1e-9))
    by_area = math.ceil(chart.shapely().area / (cell_u * cell_v)) + nu + nv - 1
    return min(nu * nv, by_area)


def tour_cells(charts, spin_axis, lidar: LidarSpec, cfg) -> int:
    """The cells `mesh_stage` would make on these charts, estimated without meshing them."""
    sizes: dict[float, tuple[float, float]] = {}
    total = 0
    for c in charts:
        key = round(float(c.n @ spin_axis), 9)
        if key not in sizes:
            f = footprint_on_face(lidar, c, spin_axis, cfg.distance, cfg.density)
            sizes[key] = (cfg.cell_fraction * f.length, cfg.cell_fraction * f.width)
        total += _chart_cells(c, *sizes[key])
    return total


def estimate_cells(building, lidar: LidarSpec, cfg) -> dict[str, int]:
    """{"sides": cells, "roof": cells} of the building's two tours at `cfg`'s density and distance."""
    axis = roof_spin_axis(building)
    return {"sides": tour_cells(unfold_sides(building), _VERTICAL, lidar, cfg),
            "roof": tour_cells(unfold_roof(building, axis), axis, lidar, cfg)}


def check_effort(building, lidar: LidarSpec, cfg) -> None:
    """InputError when a tour would have more than `cfg.max_cells` cells, or both tours' cells times
    the building's faces exceed `cfg.max_face_cells` (None: no limit)."""
    if cfg.max_cells is None and cfg.max_face_cells is None:
        return
    cells = estimate_cells(building, lidar, cfg)
    tour, n = max(cells.items(), key=lambda kv: kv[1])
    at = f"at {cfg.density:g} points/m² from {cfg.distance:g} m"
    if cfg.max_cells is not None and n > cfg.max_cells:
        raise InputError("building", f"{building.name}: about {n} cells in the {tour} tour {at}",
                         f"a tour may have at most max_cells = {cfg.max_cells} cells (beyond, its route takes many minutes "
                         "to solve); lower --density, fly farther (--distance), plan the building in parts, or give --force "
                         "to plan it anyway")
    faces, total = len(building.faces()), sum(cells.values())
    if cfg.max_face_cells is not None and faces * total > cfg.max_face_cells:
        raise InputError("building", f"{building.name}: {faces} faces x about {total} cells {at} = {faces * total}",
                         f"at most max_face_cells = {cfg.max_face_cells} (each cell's connections are checked against every "
                         "face: beyond, minutes); simplify the outline to fewer, longer sides, lower --density, fly farther "
                         "(--distance), or give --force to plan it anyway")
