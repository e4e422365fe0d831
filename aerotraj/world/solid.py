"""The planar faces of a building's solid: walls standing on a footprint (with courtyards) up to a
roof given as planes (their lower envelope, `aerotraj.world.roofs`) or as the straight skeleton's
faces (`aerotraj.world.skeleton`), and the bottom closing it; `Face`, one planar polygon of it.

What `aerotraj.world.building.Building` and `aerotraj.model.lod2.Lod2` are made of, and the default
ridge direction of a footprint (the long side of its minimum rotated rectangle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aerotraj.world.roofs import envelope_regions
from aerotraj.world.skeleton import RoofFace, vertex_heights

VERTEX_TOL = 1e-6  # metres: vertices closer than this are one vertex


def newell_normal(polygon: np.ndarray) -> np.ndarray:
    """Unit normal of a planar polygon (K,3), right-handed with its vertex order."""
    p, q = polygon, np.roll(polygon, -1, axis=0)
    n = np.array(
        [
            np.sum((p[:, 1] - q[:, 1]) * (p[:, 2] + q[:, 2])),
            np.sum((p[:, 2] - q[:, 2]) * (p[:, 0] + q[:, 0])),
            np.sum((p[:, 0] - q[:, 0]) * (p[:, 1] + q[:, 1])),
        ]
    )
    return n / np.linalg.norm(n)


@dataclass(frozen=True, eq=False)
class Face:
    """One planar polygon of a building's outer surface."""

    polygon: np.ndarray  # (K,3) ENU metres, counter-clockwise seen from outside
    normal: np.ndarray  # (3,) unit, pointing outwards
    kind: str  # "wall" or "roof" ("bottom" for the closing face that only mesh() uses)
    holes: tuple = ()  # (H,3) rings (flat roofs and bottoms of courtyard buildings)


def solid_faces(footprint: np.ndarray, holes: tuple, base: float, planes: np.ndarray,
                free: list[RoofFace] | None = None) -> tuple[list[Face], list[Face]]:
    """(walls, roof faces) of the solid on `footprint` (CCW; holes CW) whose walls stand on `base`
    and whose roof is the lower envelope of `planes` (P,3: z = a*x + b*y + c; one plane for a flat
    or skillion roof, which may have holes; several need a convex footprint without holes); `free`: its faces instead."""
    planes = np.asarray(planes, float).reshape(-1, 3)
    roof_z = lambda xy: (planes[:, :2] @ xy.T + planes[:, 2:]).min(axis=0)  # noqa: E731
    roofs = []
    if free is not None:
        roofs = [Face(f.ring, f.normal, "roof", f.holes) for f in free]
        roof_z = vertex_heights(free)
    elif len(planes) == 1:
        lift = lambda r: np.column_stack([r, roof_z(r)])  # noqa: E731
        top = lift(footprint)
        normal = np.array([0.0, 0.0, 1.0]) if not planes[0, :2].any() else newell_normal(top)
        roofs.append(Face(top, normal, "roof", tuple(lift(h) for h in holes)))
    else:
        for i, reg in envelope_regions(footprint, planes):
            a, b, c = planes[i]
            poly3 = np.column_stack([reg, reg @ [a, b] + c])
            roofs.append(Face(poly3, newell_normal(poly3), "roof"))
    roof_vertices = np.vstack([f.polygon for f in roofs])
    walls = []
    for ring in (footprint, *holes):
        for k in range(len(ring)):
            p, q = ring[k], ring[(k + 1) % len(ring)]
            d = q - p
            L = float(np.linalg.norm(d))
            # Roof vertices on this side become the wall's top breakpoints (watertight seam).
            rel = roof_vertices[:, :2] - p
            t = rel @ d / L**2
            off = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]) / L
            on = (off < VERTEX_TOL) & (t > VERTEX_TOL / L) & (t < 1 - VERTEX_TOL / L)
            ts = np.unique(np.round(t[on], 12))
            top_xy = np.vstack([q, p + ts[::-1, None] * d, p])
            top = np.column_stack([top_xy, roof_z(top_xy)])
            poly3 = np.vstack([[p[0], p[1], base], [q[0], q[1], base], top])
            walls.append(Face(poly3, np.array([d[1], -d[0], 0.0]) / L, "wall"))
    return walls, roofs


def bottom_face(footprint: np.ndarray, holes: tuple, base: float) -> Face:
    """The face closing the solid at `base` (facing down)."""
    lift = lambda r: np.column_stack([r[::-1], np.full(len(r), base)])  # noqa: E731
    return Face(lift(footprint), np.array([0.0, 0.0, -1.0]), "bottom", tuple(lift(h) for h in holes))


def default_ridge(footprint: np.ndarray) -> float:
    """Direction (rad, [0, pi)) of the longest side of the minimum rotated rectangle."""
    import shapely

    rect = np.asarray(shapely.minimum_rotated_rectangle(shapely.Polygon(footprint)).exterior.coords)[:4]
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    e = e1 if np.linalg.norm(e1) >= np.linalg.norm(e2) else e2
    return math.atan2(e[1], e[0]) % math.pi

