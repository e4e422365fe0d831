"""Where the drone scans each cell from: the cell's centre refolded to its stand-off and pushed out
of concave corners (`refold_points`), kept where the clearance allows it; a cell it does not allow
(a neighbour across a street narrower than twice the stand-off, the back of a notch) is tried as
its quarters and from points near its corners (`reach_cells`), each such waypoint linked to its
nearest (`nearest_links`)."""

from __future__ import annotations

import numpy as np

from aerotraj.plan.clearance import Clearance
from aerotraj.plan.unfold import standoff

GAP_LINKS = 4  # waypoints a viewpoint for hidden surface, or a cell's quarter, is joined to (its nearest)
RESCUE_LEVELS = 2  # times a cell whose waypoint the clearance forbids is split in four to find room for some of it
SHIFTS = [(a, b) for b in (-0.45, 0.0, 0.45) for a in (-0.45, 0.0, 0.45) if (a, b) != (0.0, 0.0)]  # x its size: other points of a cell tried


def refold_points(charts, cells, spin_axis, distance: float, clearance: Clearance, limit: float, uv=None):
    """Cell centres on the faces (or the points `uv` of the cells' charts), their waypoints at
    `distance` (pushed out of concave corners), and which waypoints a flight may scan from
    (`Clearance.viewpoints_ok`)."""
    uv = [c.uv for c in cells] if uv is None else uv
    surf = np.array([charts[c.chart].to_3d(q)[0] for c, q in zip(cells, uv)])
    offs = np.array([standoff(charts[c.chart], spin_axis, distance) for c in cells])
    wp = clearance.pushed_out(surf + offs, distance)
    return surf, wp, clearance.viewpoints_ok(wp, limit)


def reach_cells(charts, cells, spin_axis, distance: float, clearance: Clearance, limit: float):
    """(cells, their centres on the faces, their waypoints, unreachable cells): a cell whose waypoint
    the clearance forbids (`refold_points`: a neighbour across the street, a notch in the footprint)
    is tried as its quarters (`Cell.quarters`), down to RESCUE_LEVELS splits, and a quarter still
    forbidden there from a point near its corners and edges (SHIFTS; the end of a wall, where the
    street opens); the rest are the unreachable ones."""
    import shapely

    kept, surf, wp, todo = [], [], [], cells
    for level in range(RESCUE_LEVELS + 1):
        if not todo:
            break
        s, w, ok = refold_points(charts, todo, spin_axis, distance, clearance, limit)
        kept += [c for c, k in zip(todo, ok) if k]
        surf += list(s[ok])
        wp += list(w[ok])
        bad = [c for c, k in zip(todo, ok) if not k]
        todo = [q for c in bad for q in c.quarters(charts[c.chart])] if level < RESCUE_LEVELS else bad
    # The finest cells still without a waypoint: one from a point near their corners or edges' middles, on the face, if any has one.
    tries = [(c, c.uv + np.multiply(f, c.size)) for c in todo for f in SHIFTS]
    tries = [(c, q) for c, q in tries if charts[c.chart].shapely().contains(shapely.Point(q))]
    if tries:
        s, w, ok = refold_points(charts, [c for c, _ in tries], spin_axis, distance, clearance, limit, [q for _, q in tries])
        first = {}
        for k in np.flatnonzero(ok):
            first.setdefault(id(tries[k][0]), k)
        kept += [tries[k][0] for k in first.values()]
        surf += [s[k] for k in first.values()]
        wp += [w[k] for k in first.values()]
        todo = [c for c in todo if id(c) not in first]
    return kept, np.array(surf).reshape(-1, 3), np.array(wp).reshape(-1, 3), todo


def nearest_links(wp: np.ndarray, nodes) -> list[tuple[int, int]]:
    """Graph pairs joining each of the cells `nodes` (indices into `wp`) to the GAP_LINKS cells whose
    waypoints are nearest to its own (graph nodes are cell index + 1)."""
    pairs = []
    for k in nodes:
        others = np.delete(np.arange(len(wp)), k)
        near = others[np.argsort(np.linalg.norm(wp[others] - wp[k], axis=1), kind="stable")[:GAP_LINKS]]
        pairs += [(min(k, int(m)) + 1, max(k, int(m)) + 1) for m in near]
    return pairs
