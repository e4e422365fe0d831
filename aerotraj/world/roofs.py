"""Pitched roofs as the lower envelope of planes over a convex footprint.

Every OSM `roof:shape` other than `flat` is written as a handful of planes z = a*x + b*y + c
(each rising from a footprint side, or a horizontal cap); the roof surface is their pointwise
minimum over the footprint. For a convex footprint each plane's region (where it is the lowest)
is the footprint clipped by the half-planes p_i <= p_j, so it is a convex polygon and the roof's
faces are exact planar polygons with shared vertices. Half-plane clipping (Sutherland-Hodgman on
a convex polygon) is written by hand: a dozen lines of NumPy that keep every vertex exact,
where a general polygon library would re-node and round them.

Shapes (u = ridge direction, s = coordinate across the ridge, W = footprint width across it):
  gabled    two planes rising from the two extreme lines parallel to the ridge, meeting at mid-width
  skillion  one plane rising across the ridge direction from the low side (see Building docstring)
  gambrel   like gabled, each side a steep lower plane (60 % of the roof height over the outer
            quarter of the half-width) and a shallow upper plane
  hipped    one plane per footprint side, all at the same slope, scaled so the ridge is at H
  pyramidal one plane per side through that side and the apex above the centroid
  mansard   one steep plane per side, capped by a flat top at H (inset 0.4*H, at most half the
            inradius, horizontally from the walls)
"""

from __future__ import annotations

import numpy as np

PITCHED_SHAPES = ("gabled", "hipped", "pyramidal", "skillion", "gambrel", "mansard")

_EPS = 1e-9


def clip_halfplane(poly: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """Part of convex polygon `poly` (K,2) where a*x + b*y + c <= 0 (order kept)."""
    if len(poly) == 0:
        return poly
    f = poly @ np.array([a, b]) + c
    scale = max(1.0, abs(a) + abs(b))
    inside = f <= _EPS * scale
    out = []
    for k in range(len(poly)):
        j = (k + 1) % len(poly)
        if inside[k]:
            out.append(poly[k])
        if inside[k] != inside[j]:
            t = f[k] / (f[k] - f[j])
            out.append(poly[k] + t * (poly[j] - poly[k]))
    if len(out) < 3:
        return np.zeros((0, 2))
    out = np.array(out)
    # Drop repeated vertices (a vertex lying on the clipping line is emitted twice).
    keep = np.linalg.norm(out - np.roll(out, -1, axis=0), axis=1) > 1e-9
    out = out[keep]
    return out if len(out) >= 3 and polygon_area(out) > 1e-9 else np.zeros((0, 2))


def polygon_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def envelope_regions(footprint: np.ndarray, planes: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(plane index, convex region (K,2) CCW) for each plane that is lowest somewhere."""
    regions = []
    for i, (ai, bi, ci) in enumerate(planes):
        poly = footprint
        for j, (aj, bj, cj) in enumerate(planes):
            if j == i:
                continue
            da, db, dc = ai - aj, bi - bj, ci - cj
            if abs(da) < 1e-12 and abs(db) < 1e-12:
                # Parallel planes: the higher one (or the later of two equal ones) never shows.
                if dc > 1e-12 or (abs(dc) <= 1e-12 and j < i):
                    poly = np.zeros((0, 2))
                    break
                continue
            poly = clip_halfplane(poly, da, db, dc)
            if len(poly) == 0:
                break
        if len(poly):
            regions.append((i, poly))
    return regions


def _edge_planes(footprint: np.ndarray, eave: float, slopes: np.ndarray) -> np.ndarray:
    """Plane per side k: z = eave + slopes[k] * (inward distance from side k's line)."""
    p, q = footprint, np.roll(footprint, -1, axis=0)
    d = q - p
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1)[:, None]  # inward (CCW)
    return np.stack([slopes * n[:, 0], slopes * n[:, 1], eave - slopes * np.einsum("ij,ij->i", n, p)], axis=1)


def _across_planes(footprint: np.ndarray, eave: float, ridge: float, profile: list[tuple[float, float]]):
    """Planes rising from both extreme lines parallel to the ridge; profile = (slope, offset) pairs
    meaning z = eave + offset + slope * (distance from the side line)."""
    v = np.array([-np.sin(ridge), np.cos(ridge)])
    s = footprint @ v
    lo, hi = s.min(), s.max()
    planes = []
    for slope, offset in profile:
        planes.append([slope * v[0], slope * v[1], eave + offset - slope * lo])  # rises from s = lo
        planes.append([-slope * v[0], -slope * v[1], eave + offset + slope * hi])  # rises from s = hi
    return np.array(planes), hi - lo


def inradius(footprint: np.ndarray) -> float:
    """Largest distance from the sides reachable inside a convex footprint (the unit hipped roof's top)."""
    planes = _edge_planes(footprint, 0.0, np.ones(len(footprint)))
    return max(float(np.max(poly @ planes[i, :2] + planes[i, 2])) for i, poly in envelope_regions(footprint, planes))


def roof_planes(shape: str, footprint: np.ndarray, eave: float, roof_height: float, ridge: float) -> np.ndarray:
    """(P,3) planes (a, b, c) whose lower envelope over the convex CCW `footprint` is the roof."""
    if shape not in PITCHED_SHAPES:
        raise ValueError(f"not a pitched roof shape: {shape}")
    H = roof_height
    if shape == "gabled":
        v = np.array([-np.sin(ridge), np.cos(ridge)])
        half = np.ptp(footprint @ v) / 2
        return _across_planes(footprint, eave, ridge, [(H / half, 0.0)])[0]
    if shape == "skillion":
        v = np.array([-np.sin(ridge), np.cos(ridge)])
        s = footprint @ v
        k = H / np.ptp(s)
        return np.array([[k * v[0], k * v[1], eave - k * s.min()]])  # high along the +v side
    if shape == "gambrel":
        v = np.array([-np.sin(ridge), np.cos(ridge)])
        half = np.ptp(footprint @ v) / 2
        knee_x, knee_z = 0.25 * half, 0.6 * H
        steep, shallow = knee_z / knee_x, (H - knee_z) / (half - knee_x)
        return _across_planes(footprint, eave, ridge, [(steep, 0.0), (shallow, knee_z - shallow * knee_x)])[0]
    m = len(footprint)
    if shape == "hipped":
        return _edge_planes(footprint, eave, np.full(m, H / inradius(footprint)))
    if shape == "mansard":
        inset = min(0.4 * H, 0.5 * inradius(footprint))
        planes = _edge_planes(footprint, eave, np.full(m, H / inset))
        return np.vstack([planes, [[0.0, 0.0, eave + H]]])
    from shapely.geometry import Polygon  # pyramidal: each side's plane passes through the apex

    c = np.array(Polygon(footprint).centroid.coords[0])
    unit = _edge_planes(footprint, 0.0, np.ones(m))
    dist = unit[:, :2] @ c + unit[:, 2]
    return _edge_planes(footprint, eave, H / dist)
