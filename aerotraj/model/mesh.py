"""A surface mesh of a building from its collected model, written as PLY and glTF binary (.glb).

Open3D's screened Poisson reconstruction (Kazhdan and Hoppe 2013) of the model's points around
the building: normals from each point's neighbours, turned towards the sensor position that saw
the point (the cloud's pose at the point's frame time), so they point out of the walls and roofs
whatever the building's shape (a courtyard's walls face inwards). Poisson closes the surface
everywhere, also where no point holds it (under the building, across gaps); the vertices of
lowest Poisson density (the fewest points behind them) and those farther than `max_gap_m` from
every point go, then what lies outside the building's region (`metrics.building_region`, the
region the point model is cropped to) and the pieces left too small to be surface.

Poisson runs on one thread: the same points give the same mesh. Vertices are ENU metres in the
mission frame (as model.ply); the .glb turns them Y-up as glTF wants (x east, y up, z south).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aerotraj.errors import require
from aerotraj.atomic_file import write_atomically

REGION_MARGIN = 2.0  # m: metrics.building_region's default, the point model's crop
MIN_POINTS = 100  # fewer points around a building make no surface
_CHUNK = 1 << 20
OVERSAMPLE = 8  # random surface samples per voxel face before the thinning: nearly every voxel the surface cuts gets one
ENU_TO_GLTF = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])  # (e, n, u) -> (e, u, -n)


class MeshConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    cell_m: float = Field(0.2, gt=0, description="the largest finest Poisson cell (m): sets the octree depth from the points' extent; a 40 m building meshes at depth 8, a 100 m one at 9 (the time per depth: docs/measurements.md)")
    max_depth: int = Field(9, ge=5, le=12, description="deepest Poisson octree (memory grows 8x per level)")
    normal_neighbours: int = Field(16, ge=5, description="points in each normal's plane fit")
    density_quantile: float = Field(0.03, ge=0, lt=1, description="share of the lowest-density Poisson vertices trimmed")
    max_gap_m: float = Field(0.25, gt=0, description="vertices farther than this from every point are trimmed")
    apron_m: float = Field(1.0, ge=0, description="m beyond the region whose points also go into the reconstruction")
    min_piece: float = Field(0.01, ge=0, lt=1, description="pieces with fewer than this share of the triangles are dropped")


def sensor_at(times: np.ndarray, trajectory_t: np.ndarray, trajectory_xyz: np.ndarray) -> np.ndarray:
    """(N,3) the sensor position at each point's frame time: the trajectory pose nearest in time."""
    t = np.asarray(trajectory_t, float)
    require(len(t) > 0, "trajectory", "0 poses", "needs at least one pose")
    order = np.argsort(t, kind="stable")
    t, xyz = t[order], np.asarray(trajectory_xyz, float)[order]
    if len(t) == 1:
        return np.repeat(xyz, len(times), axis=0)
    k = np.clip(np.searchsorted(t, times), 1, len(t) - 1)
    k -= np.abs(times - t[k - 1]) <= np.abs(t[k] - times)  # the earlier pose when it is nearer
    return xyz[k]


def _oriented_cloud(points: np.ndarray, sensors: np.ndarray, cfg: MeshConfig):
    """Open3D cloud with normals facing the sensors."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.normal_neighbours))
    n = np.asarray(pcd.normals)
    flip = np.einsum("ij,ij->i", n, sensors - points) < 0
    n[flip] *= -1
    pcd.normals = o3d.utility.Vector3dVector(n)
    return pcd


def poisson_mesh(points, sensors, region, cfg: MeshConfig = MeshConfig()):
    """The trimmed Poisson surface (trimesh.Trimesh) of `points` (N,3) seen from `sensors` (N,3);
    `region(vertices) -> mask`: what stays (the building's region)."""
    import open3d as o3d
    import trimesh

    from aerotraj.model.metrics import nn_tree

    pts, views = np.asarray(points, float), np.asarray(sensors, float)
    require(pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= MIN_POINTS, "points", pts.shape, f"needs (N, 3) with N >= {MIN_POINTS}")
    require(views.shape == pts.shape, "sensors", views.shape, f"one sensor position per point ({pts.shape})")
    origin = pts.min(axis=0)  # local coordinates: Open3D's octree and float32 paths stay exact
    pcd = _oriented_cloud(pts - origin, views - origin, cfg)
    extent = float(np.ptp(pts, axis=0).max()) * 1.1
    depth = int(min(cfg.max_depth, max(5, math.ceil(math.log2(extent / cfg.cell_m)))))
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth, n_threads=1)
    density = np.asarray(density)
    v = np.asarray(mesh.vertices)
    gap = nn_tree(pts - origin).query(v, k=1, workers=1)[0]
    keep = (density >= np.quantile(density, cfg.density_quantile)) & (gap <= cfg.max_gap_m) & region(v + origin)
    mesh.remove_vertices_by_mask(~keep)  # and the triangles using them
    if len(mesh.triangles):
        ids, counts, _ = (np.asarray(a) for a in mesh.cluster_connected_triangles())
        mesh.remove_triangles_by_mask(counts[ids] < cfg.min_piece * len(ids))
        mesh.remove_unreferenced_vertices()
    return trimesh.Trimesh(np.asarray(mesh.vertices) + origin, np.asarray(mesh.triangles), process=False)


def building_mesh(xyz, times, trajectory_t, trajectory_xyz, building, cfg: MeshConfig = MeshConfig()):
    """The mesh of `building` (its region) from a collected model: points (N,3) ENU, their frame
    times (N,) and the poses' times and positions that made them; None with too few points there.
    The points a little beyond the region (and down to the ground) go in, so that the surface
    runs on to the region's edges before the trim."""
    from aerotraj.model.metrics import building_region

    xyz, times = np.asarray(xyz, float), np.asarray(times, float)
    near = building_region(xyz, [building], margin=REGION_MARGIN + cfg.apron_m, ground_clearance=0.0) if len(xyz) else np.zeros(0, bool)
    if near.sum() < MIN_POINTS:
        return None
    sensors = sensor_at(times[near], trajectory_t, trajectory_xyz)
    return poisson_mesh(xyz[near], sensors, lambda v: building_region(v, [building], margin=REGION_MARGIN), cfg)


def write_mesh(stem, mesh) -> tuple[Path, Path]:
    """`stem`.ply (binary, ENU) and `stem`.glb (Y up); returns both paths."""
    require(len(mesh.faces) > 0, "mesh", "0 triangles", "nothing to write")
    stem = Path(stem)
    gltf = mesh.copy()
    gltf.apply_transform(ENU_TO_GLTF)
    ply = write_atomically(stem.with_suffix(".ply"), lambda tmp: mesh.export(tmp, file_type="ply", encoding="binary"))
    glb = write_atomically(stem.with_suffix(".glb"), lambda tmp: gltf.export(tmp, file_type="glb"))
    return ply, glb


def surface_samples(mesh, voxel: float, seed: int = 0) -> np.ndarray:
    """Points over the mesh's surface as densely and evenly as a model thinned to one point per
    voxel of edge `voxel` (aerotraj.model.assemble.first_come, the model's own thinning): a uniform
    draw of OVERSAMPLE points per voxel face of area, then the first in each voxel."""
    from aerotraj.model.assemble import first_come

    require(voxel > 0, "voxel", voxel, "must be > 0 m")
    require(len(mesh.faces) > 0, "mesh", "0 triangles", "has no surface to sample")
    rng = np.random.default_rng(seed)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    cum = np.cumsum(mesh.area_faces)
    n = int(math.ceil(cum[-1] * OVERSAMPLE / voxel**2))
    parts = []
    for size in (min(_CHUNK, n - s) for s in range(0, n, _CHUNK)):  # a million at a time: the triangles' corners are 3 arrays of them
        at = rng.random(size) * cum[-1]
        order = np.argsort(at)  # searchsorted walks sorted keys in step with the faces' areas
        face = np.empty(size, np.int64)
        face[order] = np.minimum(np.searchsorted(cum, at[order]), len(F) - 1)
        u, v = rng.random((2, size, 1))
        fold = (u + v > 1)[:, 0]  # the square's far half folded back into the triangle
        u[fold], v[fold] = 1 - u[fold], 1 - v[fold]
        a, b, c = (V[F[face, i]] for i in range(3))
        parts.append(a + u * (b - a) + v * (c - a))
    pts = np.vstack(parts)
    return pts[first_come(pts, voxel)]
