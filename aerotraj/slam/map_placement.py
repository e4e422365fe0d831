"""A collection session's placement from the recon's map (issue 19), the step of a multi-session
survey that ties each session to one georeferenced map of the area.

Why: a collection flight (1 m/s, a few minutes) knows its heading from the GNSS Doppler velocity
to about 0.2 deg and its tilt hardly better than the take-off's 0.4 deg (aerotraj.slam.placement),
decimetres at 20-40 m from its pad. The recon flight before it (4 m/s, long) is placed much better
(heading a few hundredths of a degree), and its map is in the same mission frame: the session's
map registered onto it carries the recon's placement over to the session.

* **The recon map** (`ReconMap`): the recon odometry's keyframe clouds at their poses, moved by
  the recon's own placement correction, thinned to a voxel; with the pad it was turned about and
  that correction's covariance. The recon pipeline writes it into its session folder
  (`RECON_MAP_FILE`); a collection session's settings name the recon session (`recon_map`).
* **The registration** (`measure`): the session's keyframe clouds at their poses, already moved
  by the session's Doppler placement, registered onto the map (small_gicp GICP from identity) and
  accepted only when well constrained in every direction (session_align's `constraint_ratio`),
  enough of the session matched and the correction is plausibly small.
* **The measurement**: the session's whole placement correction (rotation about its pad,
  translation) with the covariance of the registration (the matched points' point-to-plane
  information, points closer than `independent_spacing` counted once, plus a floor for the map's
  own distortion) and of the recon's placement carried to the session's pad (a recon rotation
  error e moves the session's pad by e x (pad - recon pad)). aerotraj.slam.placement fuses it
  with the session's GNSS track and take-off priors.

Written here because the pieces are small: small_gicp registers; what is left is the map's
bookkeeping, the acceptance test and the covariance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field
from scipy.spatial.transform import Rotation

from aerotraj.slam.session_align import SessionAlignConfig, constraint_ratio, matched, prepare, world_cloud

RECON_MAP_FILE = "recon_map.npz"


class MapPlacementConfig(SessionAlignConfig):
    """Settings of the registration onto the recon map; metres, degrees. The registration and its
    acceptance test are the cross-session alignment's (`downsampling` also thins the recon map,
    `source_downsampling` the session's cloud)."""

    enabled: bool = Field(True, description="register each collection session onto the recon's map, when its settings name one (recon_map)")
    margin: float = Field(10.0, ge=0, description="m of the map kept around the session's cloud")
    min_inlier_fraction: float = Field(0.3, gt=0, le=1, description="used only when at least this much of the session's cloud matched")
    max_rotation_deg: float = Field(2.0, gt=0, description="and the registration turns the session less than this (both flights' tilts, 0.3-0.6 deg each, add)")
    max_translation: float = Field(2.0, gt=0, description="and moves its pad less than this (m; the recon's rotation error moves a pad 100 m away by decimetres)")
    point_sigma: float = Field(0.05, gt=0, description="m, a matched point's distance to its surface, 1-sigma")
    independent_spacing: float = Field(1.0, gt=0, description="m: matched points closer together than this count as one in the covariance")
    map_rotation_sigma_deg: float = Field(0.02, ge=0, description="the map's own distortion (the recon odometry's drift) as a rotation, 1-sigma floor")
    map_translation_sigma: float = Field(0.03, ge=0, description="m, likewise as a shift")


@dataclass(frozen=True)
class ReconMap:
    """The recon's placed map: points (world ENU), the pad its placement turned about and that
    placement's covariance (rotation about east, north, up in rad; translation in m)."""

    points: np.ndarray  # (N, 3) float32
    pivot: np.ndarray  # (3,)
    covariance: np.ndarray  # (6, 6)

    def save(self, path) -> Path:
        path = Path(path)
        with open(path, "wb") as f:  # np.savez adds no suffix to an open file
            np.savez(f, points=self.points, pivot=self.pivot, covariance=self.covariance)
        return path

    @classmethod
    def load(cls, path) -> "ReconMap":
        with np.load(Path(path)) as z:
            return cls(z["points"], z["pivot"], z["covariance"])


def build_map(clouds: list[np.ndarray], poses: np.ndarray, placement, voxel: float) -> ReconMap | None:
    """The recon map from keyframe clouds (sensor frame) at their poses, moved by `placement`
    (an aerotraj.slam.placement.Placement with its covariance); None without points."""
    import small_gicp as sg

    xyz = world_cloud(clouds, np.asarray(poses, float).reshape(-1, 4, 4))
    if not len(xyz) or placement is None or placement.covariance is None:
        return None
    thinned = np.asarray(sg.voxelgrid_sampling(placement.points(xyz), voxel, num_threads=1).points())[:, :3]
    return ReconMap(thinned.astype(np.float32), np.asarray(placement.pivot, float), np.asarray(placement.covariance, float))


@dataclass(frozen=True)
class MapMeasurement:
    """The registration onto the recon map: when `applied`, the session's whole placement correction
    x -> rotation (x - pivot) + pivot + translation it measures, and that measurement's covariance."""

    applied: bool
    reason: str | None  # why not used
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    covariance: np.ndarray  # (6, 6): rotation (rad) about east, north, up; translation (m)
    turn_deg: float  # the registration's own correction, used or not
    shift_m: float
    constraint: float
    inlier_fraction: float

    def summary(self) -> dict:
        figure = lambda v, digits: round(float(v), digits) if math.isfinite(v) else None  # noqa: E731
        sig = np.sqrt(np.diag(self.covariance)) if self.applied else np.full(6, math.nan)
        return {"applied": self.applied, "reason": self.reason, "turn_deg": figure(self.turn_deg, 4), "shift_m": figure(self.shift_m, 4),
                "constraint": figure(self.constraint, 4), "inlier_fraction": figure(self.inlier_fraction, 3),
                "sigma_deg": [figure(math.degrees(v), 4) for v in sig[:3]], "translation_sigma_m": [figure(v, 4) for v in sig[3:]]}


def _refused(reason: str, turn: float = math.nan, shift: float = math.nan, constraint: float = math.nan, inliers: float = 0.0) -> MapMeasurement:
    return MapMeasurement(False, reason, np.eye(3), np.zeros(3), np.full((6, 6), math.nan), turn, shift, constraint, inliers)


def _skew(d: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])


def measure(source: np.ndarray, placement, recon: ReconMap, config: MapPlacementConfig) -> MapMeasurement:
    """`source`: the session's cloud (world, at its poses before any placement correction);
    `placement`: the session's placement from its GNSS track (aerotraj.slam.placement.Placement),
    which the registration starts from and whose pivot (the pad) the measurement is about."""
    import small_gicp as sg

    c = config
    moved = placement.points(np.asarray(source, float).reshape(-1, 3))
    if len(moved) < 100:
        return _refused("too few session points")
    lo, hi = moved.min(axis=0) - c.margin, moved.max(axis=0) + c.margin
    near = recon.points[((recon.points >= lo) & (recon.points <= hi)).all(axis=1)]
    if len(near) < 100:
        return _refused("the recon map does not reach the session")
    target = prepare(near, c.downsampling)
    src = prepare(moved, c.source_downsampling).cloud
    r = sg.align(target.cloud, src, target.tree, init_T_target_source=np.eye(4), registration_type="GICP",
                 max_correspondence_distance=c.max_correspondence_distance, num_threads=1, max_iterations=c.max_iterations,
                 rotation_epsilon=1e-6, translation_epsilon=1e-5)
    T = np.asarray(r.T_target_source)
    if not np.isfinite(T).all():
        return _refused("registration failed")
    inliers = r.num_inliers / max(src.size(), 1)
    turn = float(np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())))
    pivot = np.asarray(placement.pivot, float)
    shift = float(np.linalg.norm(T[:3, :3] @ pivot + T[:3, 3] - pivot))  # how far it moves the pad
    points, normals = matched(target, np.asarray(src.points())[:, :3] @ T[:3, :3].T + T[:3, 3], c.max_correspondence_distance)
    constraint = constraint_ratio(points, normals)
    reason = (f"matched {inliers:.2f} of the session < {c.min_inlier_fraction}" if inliers < c.min_inlier_fraction
              else f"constraint {constraint:.4f} < {c.min_constraint}" if not constraint >= c.min_constraint
              else f"rotation {turn:.2f} deg > {c.max_rotation_deg}" if turn > c.max_rotation_deg
              else f"translation {shift:.2f} m > {c.max_translation}" if shift > c.max_translation else None)
    if reason is not None:
        return _refused(reason, turn, shift, constraint, inliers)
    info = _information(points, normals, pivot, c)
    if info is None:
        return _refused("no matched points", turn, shift, constraint, inliers)
    floor = np.diag([math.radians(c.map_rotation_sigma_deg) ** 2] * 3 + [c.map_translation_sigma**2] * 3)
    carry = np.block([[np.eye(3), np.zeros((3, 3))], [-_skew(pivot - recon.pivot), np.eye(3)]])  # the recon's error, about this pad
    cov = np.linalg.inv(info) + floor + carry @ recon.covariance @ carry.T
    # The whole correction: the registration after the GNSS placement, about the pad.
    R = T[:3, :3] @ placement.rotation
    t = T[:3, :3] @ (pivot + placement.translation) + T[:3, 3] - pivot
    return MapMeasurement(True, None, R, t, cov, turn, shift, constraint, float(inliers))


def _information(points: np.ndarray, normals: np.ndarray, pivot: np.ndarray, c: MapPlacementConfig) -> np.ndarray | None:
    """The point-to-plane information of the matched `points` (their target surfaces' `normals`;
    session_align.matched) for a correction about `pivot` (rotation rad, translation m), each
    point's distance sigma `point_sigma`, the points counted as many as the
    `independent_spacing` voxels they fill."""
    import small_gicp as sg

    if len(points) < 6:
        return None
    J = np.hstack([np.cross(points - pivot, normals), normals])
    distinct = sg.voxelgrid_sampling(points, c.independent_spacing, num_threads=1).size()
    return (J.T @ J) * (distinct / len(points)) / c.point_sigma**2
