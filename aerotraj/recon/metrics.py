"""Rooftop boundary accuracy and completeness, as the paper's "Rooftop Geometry" evaluation defines them.

Accuracy: the mean 2D distance from each point of the predicted boundary (points quantised to
0.1 m) to the nearest point of the true boundary. Completeness: the same from the true boundary to
the predicted one. Boundaries are the polygons' outlines (holes included), sampled every
`step` metres and rounded to the 0.1 m grid; with several buildings, all outlines of a side are
pooled, so a missed building hurts completeness and a phantom one hurts accuracy.
Nearest neighbours: scipy.spatial.cKDTree.
"""

from __future__ import annotations

import numpy as np

QUANTUM = 0.1


def boundary_points(polygons, step: float = QUANTUM) -> np.ndarray:
    """Points every `step` m along all rings of shapely polygons (or (M, 2) arrays), on the 0.1 m grid."""
    import shapely

    out = []
    for p in polygons:
        geom = shapely.Polygon(p) if isinstance(p, np.ndarray) else p
        for ring in [geom.exterior, *geom.interiors]:
            n = max(4, int(np.ceil(ring.length / step)))
            pts = shapely.get_coordinates(shapely.line_interpolate_point(ring, np.linspace(0, ring.length, n, endpoint=False)))
            out.append(pts)
    if not out:
        return np.zeros((0, 2))
    return np.unique(np.round(np.concatenate(out) / QUANTUM) * QUANTUM, axis=0)


def boundary_scores(predicted, truth) -> dict:
    """{'accuracy': m, 'completeness': m}; inf where one side has no boundary at all."""
    from scipy.spatial import cKDTree

    p, t = boundary_points(predicted), boundary_points(truth)
    if len(p) == 0 or len(t) == 0:
        return {"accuracy": float("inf"), "completeness": float("inf")}
    acc = cKDTree(t).query(p)[0].mean()
    comp = cKDTree(p).query(t)[0].mean()
    return {"accuracy": float(acc), "completeness": float(comp)}
