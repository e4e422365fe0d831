"""Clearance from a building, for planning and for checking plans: point-to-face distances
(Open3D's RaycastingScene), the safe connection between two waypoints (around the footprint offset by
the stand-off, or over the roof), and `min_clearance(plan, building)`, which samples every leg.

Edges that would cut a corner follow the footprint offset by `distance` (shapely mitre buffer);
edges that would cross the roof climb to `top + distance` first.
"""

from __future__ import annotations

import numpy as np

from aerotraj.plan.flightplan import FlightPlan


def face_plane(face):
    """(o, B (2,3) in-plane axes, n, shapely polygon in those axes) of a planar face."""
    import shapely

    n = np.asarray(face.normal, float)
    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    B = np.stack([u, np.cross(n, u)])
    o = np.asarray(face.polygon, float)[0]
    return o, B, n, shapely.Polygon((face.polygon - o) @ B.T, [(h - o) @ B.T for h in getattr(face, "holes", ())])


def triangles(face) -> np.ndarray:
    """(T, 3, 3) a planar face (holes too) as triangles (shapely's constrained Delaunay in its plane)."""
    import shapely

    o, B, _, poly = face_plane(face)
    tri = shapely.constrained_delaunay_triangles(poly)
    return np.array([np.asarray(t.exterior.coords)[:3] @ B + o for t in shapely.get_parts(tri)]).reshape(-1, 3, 3)


def solid_faces(building) -> list:
    """Every face of every part of a building, its bottom included (a bridge at 16 m seen from a
    neighbour's flight): faces inside the solid are never nearer to a point outside it than its
    surface, so the distance to these is the distance to the building."""
    return [f for p in building.parts for f in p.faces() + [p.bottom_face()]]


def surface_scene(building):
    """(Open3D RaycastingScene, its origin): the building's faces and undersides and its neighbours'
    (`solid_faces`) as triangles, in float32 coordinates relative to the origin."""
    import open3d as o3d

    faces = building.faces() + building.undersides() + [f for o in getattr(building, "neighbours", ()) for f in solid_faces(o)]
    tris = np.concatenate([triangles(f) for f in faces])  # (T, 3, 3)
    o = tris.reshape(-1, 3).mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((tris.reshape(-1, 3) - o).astype(np.float32)),
                        o3d.core.Tensor(np.arange(3 * len(tris), dtype=np.uint32).reshape(-1, 3)))
    return scene, o


class Clearance:
    """Distance from points to a building's faces (walls, roofs and undersides; not the ground) and
    to those of its `neighbours` (`aerotraj.world.neighbours.Among`: the other buildings of a block),
    by Open3D's RaycastingScene (a BVH over the faces' triangles; float32 in coordinates local to
    the surface, so within about 1e-5 m)."""

    def __init__(self, building):
        self.building = building
        self._scene, self._o = surface_scene(building)

    def _query(self, points) -> "o3d.core.Tensor":  # noqa: F821
        import open3d as o3d

        return o3d.core.Tensor((np.atleast_2d(np.asarray(points, float)) - self._o).astype(np.float32))

    def distance(self, points) -> np.ndarray:
        return self._scene.compute_distance(self._query(points)).numpy().astype(float)

    def nearest(self, points) -> np.ndarray:
        """(N,3) nearest point of the surfaces to each point."""
        return self._scene.compute_closest_points(self._query(points))["points"].numpy().astype(float) + self._o

    def pushed_out(self, points, distance: float, rounds: int = 8) -> np.ndarray:
        """The points, each moved along the line from its nearest surface point to `distance` from it
        where it is nearer (a concave corner's other face), a few rounds."""
        p = np.array(points, float).reshape(-1, 3)
        for _ in range(rounds):
            bad = np.flatnonzero(self.distance(p) < distance * (1 - 1e-3))
            if not len(bad):
                break
            q = self.nearest(p[bad])
            away = p[bad] - q
            p[bad] = q + away / np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9) * distance
        return p

    def viewpoints_ok(self, points, limit: float) -> np.ndarray:
        """Which points a flight may scan from: `limit` from every surface, not below the building's
        ground (pushed out of a courtyard narrower than twice the distance, a point goes under it)."""
        p = np.asarray(points, float).reshape(-1, 3)
        return (self.distance(p) >= limit) & (p[:, 2] >= self.building.base)


def sample_legs(points: np.ndarray, step: float) -> np.ndarray:
    """Points every `step` metres (at most) along the polyline, ends included."""
    points = np.asarray(points, float)
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        t = np.arange(1, k + 1)[:, None] / k
        out.append(a + t * (b - a))
    return np.vstack(out)


def min_clearance(plan: FlightPlan, building, step: float = 0.25) -> float:
    """Smallest distance from any point of the plan's legs (sampled every `step` m) to the building."""
    return float(Clearance(building).distance(sample_legs(plan.waypoints, step)).min())


def crossing_top(building, distance: float) -> float:
    """The highest surface a flight over the building may meet: its own and those of its neighbours
    within twice `distance` of its footprint's convex hull (the legs' reach)."""
    hull = building.polygon.convex_hull.buffer(2 * distance)
    near = [building] + [o for o in getattr(building, "neighbours", ()) if o.polygon.intersects(hull)]
    return max(float(np.max(f.polygon[:, 2])) for b in near for f in b.faces())


_VOUCH_SLACK = 1e-3  # m: well above the clearance's float32 error


class SafeConnector:
    """Via points between two waypoints so that the path keeps `limit` from the building."""

    def __init__(self, building, clearance: Clearance, distance: float, margin: float):
        import shapely

        self.building, self.clearance = building, clearance
        self.limit = distance - margin
        self.distance = distance
        self.top = crossing_top(building, distance)
        self.ring = shapely.Polygon(building.footprint).buffer(distance, join_style="mitre", mitre_limit=4.0).exterior
        self._corners = np.asarray(self.ring.coords)[:-1]
        self._corner_s = shapely.line_locate_point(self.ring, shapely.points(self._corners))  # each corner's position along the ring

    def segments_ok(self, A: np.ndarray, B: np.ndarray, step: float = 0.5) -> np.ndarray:
        """For each segment A[k] -> B[k]: whether its points every `step` m (at most; ends included)
        all keep the limit (two batched queries).

        The distance to the surfaces changes by at most the way gone, so a sample within d - limit
        of a sample at distance d keeps the limit too: every `stride`-th sample (and each end) is
        measured first, then only the samples that neither measured neighbour vouches for.
        """
        L = np.linalg.norm(B - A, axis=1)
        k = np.maximum(1, np.ceil(L / step).astype(int))
        seg = np.repeat(np.arange(len(A)), k + 1)
        t = np.concatenate([np.arange(m + 1) / m for m in k])
        pts = A[seg] + t[:, None] * (B[seg] - A[seg])
        i = np.arange(len(seg)) - np.repeat(np.cumsum(k + 1) - (k + 1), k + 1)  # each sample's index along its segment
        # Waypoints are `distance` out, so the samples at that distance vouch for their stride - 1 neighbours.
        stride = 2 * max(0, int((self.distance - self.limit - _VOUCH_SLACK) // step)) + 1
        below = i % stride
        measured = (below == 0) | (i == k[seg])
        d = np.full(len(pts), np.inf)
        d[measured] = self.clearance.distance(pts[measured])
        ok = np.ones(len(A), bool)
        np.logical_and.at(ok, seg[measured], d[measured] >= self.limit)
        h = (L / k)[seg]
        lo = np.flatnonzero(~measured)
        above = np.minimum(i[lo] - below[lo] + stride, k[seg[lo]]) - i[lo]  # samples to the next measured one
        vouched = ((d[lo - below[lo]] - below[lo] * h[lo] >= self.limit + _VOUCH_SLACK)
                   | (d[lo + above] - above * h[lo] >= self.limit + _VOUCH_SLACK))
        rest = lo[~vouched & ok[seg[lo]]]
        if len(rest):
            np.logical_and.at(ok, seg[rest], self.clearance.distance(pts[rest]) >= self.limit)
        return ok

    def _around(self, a, b) -> np.ndarray:
        """Along the footprint offset by `distance`, the shorter way, height interpolated."""
        import shapely

        r = self.ring
        L = r.length
        sa, sb = r.project(shapely.Point(a[:2])), r.project(shapely.Point(b[:2]))
        coords, sv = self._corners, self._corner_s
        fwd = (sb - sa) % L
        if fwd <= L / 2:
            rel = (sv - sa) % L
            pick = np.argsort(rel[rel < fwd])
            xy = coords[rel < fwd][pick]
            s = rel[rel < fwd][pick]
            total = fwd
        else:
            rel = (sa - sv) % L
            pick = np.argsort(rel[rel < L - fwd])
            xy = coords[rel < L - fwd][pick]
            s = rel[rel < L - fwd][pick]
            total = L - fwd
        pa, pb = np.asarray(r.interpolate(sa).coords)[0], np.asarray(r.interpolate(sb).coords)[0]
        xy = np.vstack([pa, xy, pb])
        s = np.concatenate([[0.0], s, [total]])
        z = a[2] + (b[2] - a[2]) * s / max(total, 1e-9)
        via = np.column_stack([xy, z])
        keep = np.r_[np.linalg.norm(via[0] - a) > 1e-6, np.linalg.norm(np.diff(via, axis=0), axis=1) > 1e-6]
        via = via[keep]
        if len(via) and np.linalg.norm(via[-1] - b) < 1e-6:
            via = via[:-1]
        return via

    def _over(self, a, b) -> np.ndarray:
        """Climb to top + distance, cross, descend."""
        z = self.top + self.distance
        return np.array([[a[0], a[1], max(z, a[2])], [b[0], b[1], max(z, b[2])]])

    def find(self, a, b) -> np.ndarray | None:
        """Via points for a -> b, the shorter safe one of around and over; None when neither is safe
        (a column under a neighbour's bridge, a ring through the next house)."""
        return self.find_many(np.asarray(a, float)[None], np.asarray(b, float)[None])[0]

    def find_many(self, A: np.ndarray, B: np.ndarray) -> list[np.ndarray | None]:
        """`find` for each pair A[k] -> B[k]: every pair's shortest candidate tested in one batched
        `segments_ok`, then the other candidate of the pairs whose shortest was not safe."""
        A, B = np.asarray(A, float).reshape(-1, 3), np.asarray(B, float).reshape(-1, 3)
        tries = []  # per pair: (via, path) shortest first
        for a, b in zip(A, B):
            candidates = [self._around(a, b)] if max(a[2], b[2]) < self.top + self.limit else []
            candidates.append(self._over(a, b))
            paths = [np.vstack([a, via, b]) for via in candidates]
            order = np.argsort([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in paths])
            tries.append([(candidates[k], paths[k]) for k in order])
        found: list[np.ndarray | None] = [None] * len(A)
        pending = list(range(len(A)))
        for r in range(2):
            pending = [k for k in pending if len(tries[k]) > r]
            if not pending:
                break
            paths = [tries[k][r][1] for k in pending]
            legs_ok = self.segments_ok(np.vstack([p[:-1] for p in paths]), np.vstack([p[1:] for p in paths]))
            ok = np.ones(len(paths), bool)
            np.logical_and.at(ok, np.repeat(np.arange(len(paths)), [len(p) - 1 for p in paths]), legs_ok)
            for k, safe in zip(pending, ok):
                if safe:
                    found[k] = tries[k][r][0]
            pending = [k for k, safe in zip(pending, ok) if not safe]
        return found

    def via(self, a, b) -> np.ndarray:
        """Via points for a -> b (empty when the straight segment is safe); an error when there is no safe one."""
        found = self.find(a, b)
        if found is None:
            raise RuntimeError(f"no safe path from {np.round(a, 2)} to {np.round(b, 2)}")
        return found


# ----------------------------------------------------------------------------------- the stages
