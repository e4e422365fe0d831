"""Facade detail and roof clutter as additive boxes (a scene's structure at the metre scale, so
a scan matcher has more than planes to hold on to; see aerotraj.world.scene): floor ledges,
pilasters and window frames on the walls, a parapet and HVAC boxes on flat roofs, chimneys on
pitched ones, each drawn from the building's own random stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aerotraj.world.building import Building
from aerotraj.world.mesh import FACADE_DETAIL, ROOF_CLUTTER, SceneMesh


@dataclass(frozen=True)
class Box:
    """An oriented box: centre, rows of `axes` are its unit axes, `half` its half extents."""

    center: np.ndarray
    axes: np.ndarray  # (3,3)
    half: np.ndarray  # (3,)
    label: int
    open_face: int | None = None  # index 0..5 (+x, -x, +y, -y, +z, -z) left out (it rests on a surface)

    def face_polygons(self) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """(index, 4x3 CCW-from-outside polygon, outward normal) for every face but the open one."""
        out = []
        for k in range(6):
            if k == self.open_face:
                continue
            a, s = k // 2, 1.0 if k % 2 == 0 else -1.0
            b, c = (a + 1) % 3, (a + 2) % 3
            n = s * self.axes[a]
            ctr = self.center + n * self.half[a]
            eb, ec = self.axes[b] * self.half[b], self.axes[c] * self.half[c]
            quad = np.array([ctr - eb - ec, ctr + eb - ec, ctr + eb + ec, ctr - eb + ec])
            if np.dot(np.cross(quad[1] - quad[0], quad[2] - quad[0]), n) < 0:  # axes may be left-handed
                quad = quad[::-1]
            out.append((k, quad, n))
        return out

    def contains(self, points: np.ndarray, tol: float = 1e-6) -> np.ndarray:
        local = (points - self.center) @ self.axes.T
        return np.all(np.abs(local) <= self.half + tol, axis=1)


def boxes_mesh(boxes: list[Box], max_edge: float = 4.0) -> SceneMesh:
    """Box faces as triangles; long faces are cut into <= max_edge strips, because float32 ray
    casters and closest-point queries lose centimetres on 50 m x 0.25 m slivers."""
    verts, tris, labels, nv = [], [], [], 0
    for b in boxes:
        for _, (a, q, c, d), _ in b.face_polygons():
            n = max(1, math.ceil(np.linalg.norm(q - a) / max_edge))
            m = max(1, math.ceil(np.linalg.norm(d - a) / max_edge))
            s, t = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, m + 1))
            s, t = s.ravel()[:, None], t.ravel()[:, None]
            verts.append(a + s * (q - a) + t * (d - a))  # a parallelogram: c = q + d - a
            i = (np.arange(m)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel() + nv
            tris += [np.stack([i, i + 1, i + n + 2], 1), np.stack([i, i + n + 2, i + n + 1], 1)]
            labels.append(np.full(2 * len(i), b.label))
            nv += (n + 1) * (m + 1)
    if not verts:
        return SceneMesh(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    return SceneMesh(np.vstack(verts), np.vstack(tris), np.concatenate(labels))


def wall_frames(b: Building):
    """(ring, k, unit direction u, outward normal n, length) of each wall: edge k of the footprint's
    ring and of each hole's, the frame the facade, parapet and curtain-wall boxes are laid out in."""
    for ring in (b.footprint, *b.holes):
        for k in range(len(ring)):
            d = ring[(k + 1) % len(ring)] - ring[k]
            L = float(np.linalg.norm(d))
            u = np.array([d[0] / L, d[1] / L, 0.0])
            yield ring, k, u, np.array([u[1], -u[0], 0.0]), L


def _box(origin, u, n, u0, u1, z0, z1, d0, d1, label, open_face=None) -> Box:
    """Box in a wall's frame: along u in [u0,u1], height [z0,z1], outwards along n in [d0,d1]."""
    axes = np.array([u, n, [0.0, 0.0, 1.0]])
    center = origin + u * (u0 + u1) / 2 + n * (d0 + d1) / 2 + np.array([0, 0, (z0 + z1) / 2])
    return Box(center, axes, np.array([(u1 - u0) / 2, (d1 - d0) / 2, (z1 - z0) / 2]), label, open_face)


def facade_boxes(b: Building, rng: np.random.Generator) -> list[Box]:
    """Ledges, pilasters and window frames on every wall, below the wall's lowest top."""
    boxes = []
    storey = rng.uniform(3.0, 4.0)
    for ring, k, u, n, L in wall_frames(b):
        m = len(ring)
        p, q = ring[k], ring[(k + 1) % m]
        d = q - p
        # Right turn (material on the left) = inner corner: keep boxes clear of the other wall.
        prev, nxt = ring[k - 1], ring[(k + 2) % m]
        cross = lambda a, c: a[0] * c[1] - a[1] * c[0]  # noqa: E731
        start = 0.45 if cross(p - prev, d) < 0 else 0.0
        end = L - (0.45 if cross(d, nxt - q) < 0 else 0.0)
        top = min(b.roof_z(p[0], p[1]), b.roof_z(q[0], q[1]), b.eave) - b.base
        o = np.array([p[0], p[1], b.base])
        depth = rng.uniform(0.25, 0.35)
        levels = [lv * storey + rng.uniform(-0.1, 0.1) for lv in range(1, int((top - 0.8) / storey) + 1)]
        for z in levels:
            boxes.append(_box(o, u, n, start, end, z, z + 0.25, 0.0, depth, FACADE_DETAIL, 3))
        if L < 3.0:
            continue
        bands = list(zip([0.0] + [z + 0.25 for z in levels], levels + [top - 0.3]))
        bay = rng.uniform(3.5, 6.0)
        nbay = max(1, int((end - start - 1.2) / bay))
        edges = np.linspace(start + 0.6, end - 0.6, nbay + 1) + np.r_[0, rng.uniform(-0.3, 0.3, nbay - 1), 0]
        pil_d = rng.uniform(0.15, 0.25)
        for z0, z1 in bands:
            if z1 - z0 < 1.0:
                continue
            for e in edges:
                w = rng.uniform(0.2, 0.3)
                boxes.append(_box(o, u, n, e - w, e + w, z0, z1, 0.0, pil_d, FACADE_DETAIL, 3))
            for a, c in zip(edges[:-1], edges[1:]):
                if z1 - z0 < 2.4 or rng.random() < 0.2:
                    continue
                w = (c - a) * rng.uniform(0.35, 0.55) / 2
                mid = (a + c) / 2 + rng.uniform(-0.2, 0.2)
                lo, hi = z0 + rng.uniform(0.7, 1.0), z1 - rng.uniform(0.4, 0.6)
                fd, bar = rng.uniform(0.06, 0.12), 0.1
                boxes += [
                    _box(o, u, n, mid - w, mid + w, lo - bar, lo, 0.0, fd + 0.05, FACADE_DETAIL, 3),  # sill
                    _box(o, u, n, mid - w, mid + w, hi, hi + bar, 0.0, fd, FACADE_DETAIL, 3),
                    _box(o, u, n, mid - w, mid - w + bar, lo, hi, 0.0, fd, FACADE_DETAIL, 3),
                    _box(o, u, n, mid + w - bar, mid + w, lo, hi, 0.0, fd, FACADE_DETAIL, 3),
                ]
    return boxes


def roof_boxes(b: Building, rng: np.random.Generator) -> list[Box]:
    """Parapet and HVAC boxes on a flat roof; chimneys through a pitched one."""
    import shapely

    boxes = []
    ez = np.array([0.0, 0.0, 1.0])
    if b.roof_shape == "flat":
        hp, t = rng.uniform(0.8, 1.2), 0.3
        for ring, k, u, n, L in wall_frames(b):
            boxes.append(_box(np.array([ring[k][0], ring[k][1], b.eave]), u, n, 0.0, L, 0.0, hp, -t, 0.0, ROOF_CLUTTER, 5))
        zone = b.polygon.buffer(-3.0)
        count = int(np.clip(b.polygon.area / 500, 1, 8))
        taken = []
        theta = b.ridge
        for _ in range(30 * count):
            if len(taken) >= count or zone.is_empty:
                break
            x0, y0, x1, y1 = zone.bounds
            c = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            hx, hy, hz = rng.uniform(0.75, 2.0), rng.uniform(0.75, 2.0), rng.uniform(0.5, 1.25)
            u = np.array([math.cos(theta), math.sin(theta), 0.0])
            v = np.array([-u[1], u[0], 0.0])
            corners = [c + sx * hx * u[:2] + sy * hy * v[:2] for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            fp = shapely.Polygon(corners)
            if not zone.contains(fp) or any(fp.distance(o) < 1.0 for o in taken):
                continue
            taken.append(fp)
            boxes.append(Box(np.array([c[0], c[1], b.eave + hz]), np.array([u, v, ez]), np.array([hx, hy, hz]), ROOF_CLUTTER, 5))
    else:
        zone = b.polygon.buffer(-2.0)
        for _ in range(int(rng.integers(1, 3))):
            if zone.is_empty:
                break
            x0, y0, x1, y1 = zone.bounds
            for _ in range(50):
                c = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
                if zone.contains(shapely.Point(c)):
                    break
            else:
                continue
            h = rng.uniform(0.4, 0.6)
            corner = c + np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
            zr = b.roof_z(corner[:, 0], corner[:, 1])
            z0, z1 = zr.min() - 0.1, zr.max() + rng.uniform(1.0, 1.5)
            boxes.append(Box(np.array([c[0], c[1], (z0 + z1) / 2]), np.eye(3), np.array([h, h, (z1 - z0) / 2]), ROOF_CLUTTER, 5))
    return boxes
