"""Pitched roofs on footprints the plane model (`roofs.py`) does not take: not convex, or with courtyards.

Such a roof is not the lower envelope of its planes (an L's valley lies above the far wing's
planes), so it is built as its faces: each a planar polygon (K,3) with the plane z = a*x + b*y + c
it lies in.

* hipped: the straight skeleton of the footprint and its courtyards (every side rising at one
  slope; where the offset fronts meet are the hips, ridges and valleys), scaled so the highest
  node is at the roof height.
* gabled: per wing: the weighted straight skeleton with each wing end standing vertical (a gable
  wall) and the other sides at one slope. A wing end is an outer side whose hipped face is a
  triangle between two convex corners; with a ridge direction (`roof:direction`, or
  `roof:orientation=across`), only the wing ends that face along the ridge (within 45 degrees).
* mansard: the skeleton cut at the inset of the plane model (0.4 x roof height, at most half the
  skeleton's depth) with the flat top there.
* pyramidal: a triangle from each side to one apex (above the centroid, or, when the centroid
  does not see every side, the centre of the footprint's kernel): needs a footprint that one
  point sees all of (star-shaped) and no courtyards.
* skillion is one plane on any footprint (`Building` keeps it in the plane model); gambrel stays
  convex-only (its two-slope wings would need the skeleton twice).

Library: SFCGAL through its binding pysfcgal (OSGeo; the engine behind PostGIS's 3D functions; CGAL's
weighted straight skeleton underneath, exact predicates; manylinux wheels with its libraries
inside, no build). It takes courtyards and a per-side roof angle (90 degrees: a side that stays,
which is a gable). The official CGAL bindings (`cgal`) do not wrap the straight skeleton;
compas_cgal does, but pulls in COMPAS; the pure-Python ports (polyskel, py-straight-skeleton,
shapely-polyskel) are small single-author floating-point codes without weights.
The faces it returns are matched back to their sides by their base edges and checked: every
vertex on its side's plane, and the faces' plan areas adding up to the footprint's; a footprint
that fails that is an InputError on `roof_shape` (an OSM file reads it as the flat box).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from aerotraj.errors import InputError, require

SKELETON_SHAPES = ("hipped", "gabled", "mansard", "pyramidal")  # the shapes built here off convex footprints
_SLOPE, _GABLE = 45.0, 90.0  # degrees: a sloped side (unit slope: height = inward distance), a gable end
_TOL = 1e-6


class RoofFace(NamedTuple):
    """One planar roof face: its plane z = a*x + b*y + c and its outline (K,3), CCW seen from above."""

    plane: np.ndarray
    ring: np.ndarray
    holes: tuple = ()

    @property
    def normal(self) -> np.ndarray:
        """Unit upward normal."""
        n = np.array([-self.plane[0], -self.plane[1], 1.0])
        return n / np.linalg.norm(n)


def free_roof(shape: str, footprint: np.ndarray, holes: tuple, eave: float, roof_height: float,
              ridge: float | None) -> list[RoofFace]:
    """The faces of a `shape` roof (SKELETON_SHAPES) rising `roof_height` above `eave` over the CCW
    `footprint` with CW `holes`; `ridge`: the given ridge direction (rad from east) or None."""
    require(shape in SKELETON_SHAPES, "roof_shape", shape,
            f"needs a convex footprint without holes so far (on other footprints: {list(SKELETON_SHAPES)}, skillion or flat)")
    rings = [np.asarray(footprint, float), *(np.asarray(h, float) for h in holes)]
    if shape == "pyramidal":
        return _pyramid(rings, eave, roof_height)
    try:
        return _skeleton_roof(shape, rings, eave, roof_height, ridge)
    except _SkeletonError as e:
        raise InputError("roof_shape", shape, f"the straight skeleton of this footprint came out wrong ({e}); use flat") from None


class _SkeletonError(Exception):
    """SFCGAL's faces do not make the roof (none, off their planes, or not covering the footprint)."""


def _skeleton_roof(shape: str, rings: list[np.ndarray], eave: float, roof_height: float, ridge: float | None) -> list[RoofFace]:
    hipped = _unit_skeleton(rings, [np.zeros(len(r), bool) for r in rings])
    depth = max(float(f.ring[:, 2].max()) for f in hipped)  # the skeleton's highest node (m inside)
    if shape == "hipped":
        return _scaled(hipped, eave, roof_height / depth)
    if shape == "mansard":
        inset = min(0.4 * roof_height, 0.5 * depth)
        return _scaled(_unit_skeleton(rings, [np.zeros(len(r), bool) for r in rings], cap=inset), eave, roof_height / inset)
    gables = wing_ends(rings, hipped, ridge)
    require(gables[0].any(), "roof_shape", shape,
            "this footprint has no wing end for a gable (no side whose hipped face is a triangle between convex corners"
            + (" facing along roof:direction" if ridge is not None else "") + "); use hipped")
    faces = _unit_skeleton(rings, gables)
    return _scaled(faces, eave, roof_height / max(float(f.ring[:, 2].max()) for f in faces))


def wing_ends(rings: list[np.ndarray], hipped: list[RoofFace], ridge: float | None) -> list[np.ndarray]:
    """Per ring, which sides are wing ends (the module docstring): outer sides only."""
    outer = rings[0]
    m = len(outer)
    d = np.roll(outer, -1, axis=0) - outer
    e = np.roll(d, 1, axis=0)  # the side ending at each corner
    convex = e[:, 0] * d[:, 1] - e[:, 1] * d[:, 0] > 0  # a left turn: a convex corner of a CCW ring
    ends = np.zeros(m, bool)
    for f in hipped:
        k = _side_of(f.ring, outer)
        if k is not None and len(f.ring) == 3 and convex[k] and convex[(k + 1) % m]:
            ends[k] = True
    if ridge is not None:
        along = np.abs(d @ np.array([math.cos(ridge), math.sin(ridge)])) / np.linalg.norm(d, axis=1)
        ends &= along < math.cos(math.radians(45.0))
    return [ends] + [np.zeros(len(r), bool) for r in rings[1:]]


def _side_of(ring3: np.ndarray, ring: np.ndarray) -> int | None:
    """Index k of the side ring[k] -> ring[k+1] that face `ring3` stands on (its first ground edge)."""
    low = np.abs(ring3[:, 2]) < _TOL
    for i in range(len(ring3)):
        j = (i + 1) % len(ring3)
        if low[i] and low[j]:
            p, q = ring3[i, :2], ring3[j, :2]
            for k in range(len(ring)):
                a, b = ring[k], ring[(k + 1) % len(ring)]
                if (np.allclose(p, a, atol=1e-6) and np.allclose(q, b, atol=1e-6)) or (np.allclose(p, b, atol=1e-6) and np.allclose(q, a, atol=1e-6)):
                    return k
    return None


def _unit_skeleton(rings: list[np.ndarray], gables: list[np.ndarray], cap: float | None = None) -> list[RoofFace]:
    """The roof faces of the (weighted) straight skeleton at unit slope (height = distance from the
    side), gable sides vertical and left out, cut flat at `cap` when given."""
    from pysfcgal.geometry import Polygon

    closed = [np.vstack([r, r[:1]]).tolist() for r in rings]
    # SFCGAL reads angle k as that of the side ending at vertex k (checked below: a face off its plane fails).
    angles = [np.roll(np.where(g, _GABLE, _SLOPE), 1).tolist() for g in gables]
    size = max(float(np.ptp(rings[0], axis=0).max()), 1.0)
    top = cap if cap is not None else 2.0 * size  # above every node: the whole skeleton
    surface = Polygon.from_coordinates(closed).extrude_straight_skeleton_with_angles(top, angles)
    if surface is None:
        raise _SkeletonError("SFCGAL returned none")
    faces = []
    for coords in surface.to_coordinates():
        pts = [np.asarray(r, float)[:-1] for r in coords]
        z = pts[0][:, 2]
        if np.all(np.abs(z) < _TOL * size):
            continue  # the bottom
        if cap is not None and np.all(np.abs(z - cap) < _TOL * size):
            faces.append(_face(np.array([0.0, 0.0, cap]), pts))
            continue
        hit = [(r, k) for r, ring in enumerate(rings) if (k := _side_of(pts[0], ring)) is not None]
        if not hit:
            raise _SkeletonError(f"a face without a footprint side: {pts[0].round(3).tolist()}")
        r, k = hit[0]
        if gables[r][k]:
            continue  # a gable: the wall's top follows the faces beside it
        p, q = rings[r][k], rings[r][(k + 1) % len(rings[r])]
        n = np.array([-(q - p)[1], (q - p)[0]]) / np.linalg.norm(q - p)  # inward for CCW outers and CW holes
        faces.append(_face(np.array([n[0], n[1], -float(n @ p)]), pts))
    _check(faces, rings, size)
    return faces


def _face(plane: np.ndarray, rings3: list[np.ndarray]) -> RoofFace:
    """A face from SFCGAL's rings: outer CCW from above, holes CW."""
    def area(r):
        return 0.5 * float(np.dot(r[:, 0], np.roll(r[:, 1], -1)) - np.dot(np.roll(r[:, 0], -1), r[:, 1]))

    outer = rings3[0] if area(rings3[0]) > 0 else rings3[0][::-1]
    holes = tuple(h if area(h) < 0 else h[::-1] for h in rings3[1:])
    return RoofFace(plane, outer.copy(), holes)


def _check(faces: list[RoofFace], rings: list[np.ndarray], size: float) -> None:
    """Every vertex on its face's plane; the faces' plan areas add up to the footprint's."""
    import shapely

    for f in faces:
        for r in (f.ring, *f.holes):
            off = np.abs(r[:, :2] @ f.plane[:2] + f.plane[2] - r[:, 2]).max()
            if off > 1e-6 * size:
                raise _SkeletonError(f"a face {off:.3g} m off its side's plane")
    plan = sum(shapely.Polygon(f.ring[:, :2], [h[:, :2] for h in f.holes]).area for f in faces)
    want = shapely.Polygon(rings[0], rings[1:]).area
    if abs(plan - want) > 1e-6 * want:
        raise _SkeletonError(f"its faces cover {plan:.6g} m² of a {want:.6g} m² footprint")


def _scaled(faces: list[RoofFace], eave: float, slope: float) -> list[RoofFace]:
    """Unit-slope faces at `slope` (height / inward distance) above `eave`."""
    lift = lambda r: np.column_stack([r[:, :2], eave + slope * r[:, 2]])  # noqa: E731
    return [RoofFace(np.array([slope * f.plane[0], slope * f.plane[1], eave + slope * f.plane[2]]), lift(f.ring),
                     tuple(lift(h) for h in f.holes)) for f in faces]


def kernel(ring: np.ndarray):
    """The shapely polygon of points that see the whole of CCW `ring` (empty when none does)."""
    import shapely

    from aerotraj.world.roofs import clip_halfplane

    lo, hi = ring.min(axis=0), ring.max(axis=0)
    poly = np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]])
    for p, q in zip(ring, np.roll(ring, -1, axis=0)):
        d = q - p  # inside is the left: cross(d, x - p) >= 0
        poly = clip_halfplane(poly, d[1], -d[0], d[0] * p[1] - d[1] * p[0])
        if not len(poly):
            return shapely.Polygon()
    return shapely.Polygon(poly)


def _pyramid(rings: list[np.ndarray], eave: float, height: float) -> list[RoofFace]:
    """A triangle from each side to the apex (the module docstring)."""
    import shapely

    ring = rings[0]
    require(len(rings) == 1, "roof_shape", "pyramidal", "a pyramidal roof cannot have courtyards; use hipped")
    core = kernel(ring)
    size = float(np.ptp(ring, axis=0).max())
    require(core.area > 1e-6 * size**2, "roof_shape", "pyramidal",
            "needs a footprint that one apex sees all of (star-shaped); use hipped for this footprint")
    centroid = shapely.Polygon(ring).centroid
    apex_xy = np.array((centroid if core.buffer(-1e-3 * size).contains(centroid) else core.centroid).coords[0])
    apex = np.array([*apex_xy, eave + height])
    faces = []
    for p, q in zip(ring, np.roll(ring, -1, axis=0)):
        tri = np.array([[*p, eave], [*q, eave], apex])
        n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        plane = np.array([-n[0] / n[2], -n[1] / n[2], 0.0])
        plane[2] = eave - plane[:2] @ p
        faces.append(RoofFace(plane, tri))
    return faces


def roof_height_at(faces: list[RoofFace], x, y) -> np.ndarray:
    """Roof height above (x, y): the plane of the face holding the point, outside the footprint the
    nearest face's plane."""
    import shapely

    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    tree = shapely.STRtree([shapely.Polygon(f.ring[:, :2], [h[:, :2] for h in f.holes]) for f in faces])
    idx = np.empty(x.size, int)
    src, hit = tree.query_nearest(shapely.points(x.ravel(), y.ravel()), all_matches=False)
    idx[src] = hit
    planes = np.array([f.plane for f in faces])[idx]
    return (planes[:, 0] * x.ravel() + planes[:, 1] * y.ravel() + planes[:, 2]).reshape(x.shape)


def vertex_heights(faces: list[RoofFace]):
    """xy (K,2) -> z of the highest roof vertex there: the walls' tops run through the roof's own
    vertices on their sides (a gable's ridge end among them)."""
    from scipy.spatial import cKDTree

    vertices = np.vstack([r for f in faces for r in (f.ring, *f.holes)])
    tree = cKDTree(vertices[:, :2])

    def z_at(xy: np.ndarray) -> np.ndarray:
        hits = tree.query_ball_point(np.asarray(xy, float), 10 * _TOL)
        if any(not h for h in hits):
            raise ValueError("a wall corner without a roof vertex above it")
        return np.array([vertices[h, 2].max() for h in hits])

    return z_at
