"""`SceneMesh`: the triangles a simulated LiDAR sees, with a semantic label per triangle; and
`faces_to_mesh`, planar faces (a building's walls and roofs) triangulated into one watertight mesh.

The faces are triangulated with shapely's constrained Delaunay triangulation after their vertices
are merged and every vertex lying on another face's edge is inserted into that edge, which is what
makes the mesh watertight without a boolean mesh library.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_TOL = 1e-6  # metres: vertices closer than this are one vertex

# Triangle labels. Building surfaces (walls, roofs, their details) are what the model is judged on;
# GLASS is a curtain wall's panes (aerotraj.sim.glass), INTERIOR what stands behind them (floor
# slabs, the core: aerotraj.world.facades). A return from the interior is the building's, judged
# against its facade (the truth), so it counts as a building label.
TERRAIN, WALL, ROOF, TREE, ROOF_CLUTTER, FACADE_DETAIL, GLASS, INTERIOR = 0, 1, 2, 3, 4, 5, 6, 7
LABEL_NAMES = {TERRAIN: "terrain", WALL: "wall", ROOF: "roof", TREE: "tree", ROOF_CLUTTER: "roof clutter", FACADE_DETAIL: "facade detail",
               GLASS: "glass", INTERIOR: "interior"}
BUILDING_LABELS = (WALL, ROOF, ROOF_CLUTTER, FACADE_DETAIL, GLASS, INTERIOR)


@dataclass
class SceneMesh:
    vertices: np.ndarray  # (V, 3) float64, ENU metres
    triangles: np.ndarray  # (T, 3) int32 indices into vertices
    labels: np.ndarray  # (T,) uint8, one of the constants above

    def __post_init__(self):
        self.vertices = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        self.triangles = np.asarray(self.triangles, dtype=np.int32).reshape(-1, 3)
        self.labels = np.asarray(self.labels, dtype=np.uint8).reshape(-1)
        if len(self.labels) != len(self.triangles):
            raise ValueError(f"SceneMesh: {len(self.triangles)} triangles but {len(self.labels)} labels")

    @classmethod
    def concatenate(cls, parts: list["SceneMesh"]) -> "SceneMesh":
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return cls(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.triangles + o for p, o in zip(parts, offsets)]),
            np.concatenate([p.labels for p in parts]),
        )

    def select(self, labels) -> "SceneMesh":
        keep = np.isin(self.labels, labels)
        return SceneMesh(self.vertices, self.triangles[keep], self.labels[keep])

    def triangle_areas(self) -> np.ndarray:
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def _plane_basis(n: np.ndarray) -> np.ndarray:
    a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(n, u)])  # (2,3): 2D coords, CCW seen from the +n side


def indexed_rings(faces: list) -> tuple[np.ndarray, list[list[np.ndarray]]]:
    """Planar faces as shared vertices (V,3) and, per face, its rings (outer, then holes) as vertex
    indices: vertices within _TOL are one, and every vertex lying inside an edge of a ring is
    inserted into it, so each edge of the closed surface is used by exactly two faces."""
    from scipy.spatial import cKDTree

    rings_per_face = [[f.polygon, *f.holes] for f in faces]
    allv = np.vstack([r for rings in rings_per_face for r in rings])
    tree = cKDTree(allv)
    # Merge: each vertex maps to the lowest-index vertex within _TOL (clusters are tiny).
    rep = np.arange(len(allv))
    for i, j in sorted(tree.query_pairs(_TOL)):
        rep[j] = min(rep[j], rep[i])
    uniq, inv = np.unique(rep, return_inverse=True)
    verts = allv[uniq]
    out, pos = [], 0
    for rings in rings_per_face:
        idx_rings = []
        for r in rings:
            idx_rings.append(_insert_on_edges(inv[pos : pos + len(r)], verts))
            pos += len(r)
        out.append(idx_rings)
    return verts, out


def faces_to_mesh(faces: list, labels: list[int]) -> SceneMesh:
    """Triangulate planar faces into one mesh whose shared edges share vertices (T-junctions fixed)."""
    import shapely

    verts, rings_per_face = indexed_rings(faces)
    tris, labs = [], []
    for idx_rings, face, lab in zip(rings_per_face, faces, labels):
        B = _plane_basis(face.normal)
        shell = verts[idx_rings[0]] @ B.T
        holes = [verts[h] @ B.T for h in idx_rings[1:]]
        ids_all = np.concatenate(idx_rings)
        lookup = {tuple(p): i for p, i in zip(np.vstack([shell, *holes]), ids_all)}
        tri_geoms = shapely.constrained_delaunay_triangles(shapely.Polygon(shell, holes))
        for g in tri_geoms.geoms:
            c = np.asarray(g.exterior.coords)[:3]
            t = [lookup[tuple(p)] for p in c]
            if np.dot(np.cross(verts[t[1]] - verts[t[0]], verts[t[2]] - verts[t[0]]), face.normal) < 0:
                t = t[::-1]
            tris.append(t)
            labs.append(lab)
    return SceneMesh(verts, np.array(tris, dtype=np.int32), np.array(labs, dtype=np.uint8))


def _insert_on_edges(ids: np.ndarray, verts: np.ndarray) -> np.ndarray:
    """Ring of vertex ids with every mesh vertex that lies inside one of its edges inserted."""
    ids = [i for k, i in enumerate(ids) if i != ids[k - 1]]
    out = []
    for k, a in enumerate(ids):
        b = ids[(k + 1) % len(ids)]
        out.append(a)
        A, d = verts[a], verts[b] - verts[a]
        L2 = float(d @ d)
        rel = verts - A
        t = rel @ d / L2
        off = np.linalg.norm(rel - t[:, None] * d, axis=1)
        L = math.sqrt(L2)
        on = np.flatnonzero((off < _TOL) & (t > _TOL / L) & (t < 1 - _TOL / L))
        out.extend(on[np.argsort(t[on])].tolist())
    return np.array(out)
