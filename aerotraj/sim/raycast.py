"""Spinning-LiDAR sweeps by ray casting a `SceneMesh` with Open3D's RaycastingScene (Embree).

`Raycaster` builds the BVH once; `scan` casts one sweep and applies the sensor's error model.
A sweep is rolling by default, as the real sensor fires it: each column is cast from the sensor's
pose at that column's firing time (`column_poses`), and each point is reported in the sensor frame
as it was then, with its time (`Scan.time`, from LidarSpec.column_times). Without column poses all
columns are cast from one pose (an instantaneous sweep, kept for comparison only). Error model:

* range noise: Gaussian, sigma = spec.range_noise, then quantised to spec.range_resolution;
* dropouts: each return is lost with probability spec.dropout (plus every ray that hits nothing);
* returns outside [spec.min_range, spec.max_range] are discarded;
* intensity: a Lambertian return, reflectivity(label) * |cos(incidence)|, scaled to 0..255 like
  Ouster's reflectivity channel (no range fall-off: Ouster reports calibrated reflectivity);
* glass (label GLASS, a curtain wall's panes): a beam returns from the pane, from behind it, as a
  mirror ghost or not at all (aerotraj.sim.glass), before the error model above.

Only the post-processing is written here (a few NumPy lines); the ray casting is Embree's.
The hit triangle's label is kept in `Scan.label` for tests; it is not part of `Frame`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aerotraj.lidar import LidarSpec
from aerotraj.sim.glass import GlassConfig, GlassOptics
from aerotraj.world.mesh import FACADE_DETAIL, GLASS, INTERIOR, ROOF, ROOF_CLUTTER, TERRAIN, TREE, WALL, SceneMesh

# Diffuse reflectivity per surface class (grass/soil, plaster, roofing, foliage, metal, trim; glass:
# its returns are the specular flare near normal incidence; the interior: concrete and ceilings).
REFLECTIVITY = {TERRAIN: 0.25, WALL: 0.6, ROOF: 0.35, TREE: 0.45, ROOF_CLUTTER: 0.7, FACADE_DETAIL: 0.5, GLASS: 0.8, INTERIOR: 0.4}


@dataclass
class Hits:
    """Raw first hits of one sweep, flattened ring-major (index = ring * columns + column)."""

    t_hit: np.ndarray  # (R,) float32 metres, inf where nothing was hit
    triangle: np.ndarray  # (R,) uint32 triangle index (invalid where t_hit is inf)
    normal: np.ndarray  # (R, 3) float32 unit normal of the hit triangle
    direction: np.ndarray  # (R, 3) float32 world direction of the ray (of its last leg, after glass)
    origin: np.ndarray | None = None  # (R, 3) float32 world ray origin
    gain: np.ndarray | None = None  # (R,) float32 intensity factor (glass's two-way losses); None: 1


@dataclass
class Scan:
    """One processed sweep in the sensor frame: the `Frame` fields plus the hit label."""

    points: np.ndarray  # (N, 3) float32
    ring: np.ndarray  # (N,) uint16
    column: np.ndarray  # (N,) uint16
    intensity: np.ndarray  # (N,) float32
    label: np.ndarray  # (N,) uint8, SceneMesh label of the triangle each point came from
    time: np.ndarray | None = None  # (N,) float64 s relative to the sweep's stamp (rolling sweeps)


class Raycaster:
    """Casts LiDAR sweeps against one scene; `nthreads=1` keeps it on one core. `glass`: the
    glass model's parameters where the scene has panes (default GlassConfig())."""

    def __init__(self, mesh: SceneMesh, nthreads: int = 1, glass: GlassConfig | None = None):
        import open3d as o3d

        self.mesh = mesh
        self.nthreads = int(nthreads)
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
        )
        self._reflectivity = np.array([REFLECTIVITY.get(i, 0.5) for i in range(256)], dtype=np.float32)
        self._dirs: dict[LidarSpec, np.ndarray] = {}
        self._glass = GlassOptics(mesh, glass or GlassConfig(), self.nthreads) if np.any(mesh.labels == GLASS) else None

    def directions(self, spec: LidarSpec) -> np.ndarray:
        """Sensor-frame unit rays, (beams * columns, 3) float32, cached per spec."""
        d = self._dirs.get(spec)
        if d is None:
            d = self._dirs[spec] = spec.ray_directions().reshape(-1, 3).astype(np.float32)
        return d

    def cast(self, pose_world_from_sensor: np.ndarray, spec: LidarSpec, column_poses=None) -> Hits:
        """Cast one sweep from `pose_world_from_sensor`, or each column c from `column_poses`
        (rotations (columns, 3, 3), positions (columns, 3), world <- sensor at its firing time)."""
        import open3d as o3d

        rays = np.empty((spec.points_per_frame, 6), np.float32)
        if column_poses is None:
            R = np.asarray(pose_world_from_sensor[:3, :3], np.float32)
            rays[:, :3] = np.asarray(pose_world_from_sensor[:3, 3], np.float32)
            np.matmul(self.directions(spec), R.T, out=rays[:, 3:])
        else:
            R, p = (np.asarray(a, np.float32) for a in column_poses)
            d = self.directions(spec).reshape(spec.beams, spec.horizontal_samples, 3)
            rays[:, 3:] = np.einsum("cij,bcj->bci", R, d).reshape(-1, 3)
            rays[:, :3] = np.broadcast_to(p[None], (spec.beams, *p.shape)).reshape(-1, 3)
        out = self._scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)
        return Hits(out["t_hit"].numpy(), out["primitive_ids"].numpy(), out["primitive_normals"].numpy(), rays[:, 3:], rays[:, :3])

    def process(self, hits: Hits, spec: LidarSpec, rng: np.random.Generator, rolling: bool = False) -> Scan:
        """Apply the error model of the module docstring to raw hits (random draws for hits only;
        the glass model's only where a scene has glass)."""
        if self._glass is not None:
            hits = self._glass.resolve(hits, rng)
        idx = np.flatnonzero(np.isfinite(hits.t_hit))
        r = hits.t_hit[idx] + rng.standard_normal(len(idx), dtype=np.float32) * np.float32(spec.range_noise)
        res = np.float32(spec.range_resolution)
        r = np.round(r / res) * res
        keep = (r >= spec.min_range) & (r <= spec.max_range)
        if spec.dropout > 0:
            keep &= rng.random(len(idx), dtype=np.float32) >= spec.dropout
        idx, r = idx[keep], r[keep]
        label = self.mesh.labels[hits.triangle[idx]]
        cos_inc = np.abs(np.einsum("ij,ij->i", hits.normal[idx], hits.direction[idx]))
        if hits.gain is not None:
            cos_inc *= hits.gain[idx]
        ring, column = np.divmod(idx, spec.horizontal_samples)
        return Scan(
            points=self.directions(spec)[idx] * r[:, None],
            ring=ring.astype(np.uint16),
            column=column.astype(np.uint16),
            intensity=(255.0 * self._reflectivity[label] * cos_inc).astype(np.float32),
            label=label,
            time=spec.column_times()[column] if rolling else None,
        )

    def scan(self, pose_world_from_sensor: np.ndarray, spec: LidarSpec, rng: np.random.Generator, column_poses=None) -> Scan:
        hits = self.cast(pose_world_from_sensor, spec, column_poses)
        return self.process(hits, spec, rng, rolling=column_poses is not None)
