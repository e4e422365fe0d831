"""Cross-session alignment: each later SLAM session's keyframes, as one rigid body, registered onto
the earlier sessions' keyframes before the model is assembled.

Why: a session after the first starts at the pose its first scan found against the origin map
(aerotraj.slam.recalibration). One scan at the pad fixes the position but not always the tilt,
and the session keeps the tilt it started with to its end: a roof tour started a few tenths of a
degree tilted sees a roof 40 m away decimetres too low, while the sides tour sees it where it is.
Both tours see the walls' upper parts and the roof's edges, so the whole session's map registered
onto the earlier ones' fixes its tilt from many keyframes at once (the cross-session step of
multi-session LiDAR SLAM).

* **Clouds**: each side's keyframe registration clouds placed at their refined poses, merged;
  keyframes after a session's drift onset (the frames the model drops) stay out of both.
* **Registration**: small_gicp GICP of the later session onto the earlier ones, from identity.
* **Applied** only when it is well constrained and plausible: the weakest eigenvalue of the
  matched points' point-to-plane information at least `min_constraint` of its strongest
  (`constraint_ratio`: a registration that slides along a flat ground or between two parallel
  walls has none in that direction), enough of the session matched, and a correction within
  `max_rotation_deg` / `max_translation`; otherwise the session stays as it was and the summary
  says why.

Written here because the pieces are small: small_gicp preprocesses and registers; what is left is
choosing the keyframes and the acceptance test.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation


class SessionAlignConfig(BaseModel):
    """Settings of the cross-session alignment; metres, degrees."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(True, description="align each later session onto the earlier ones before the model is assembled (slam positioning)")
    downsampling: float = Field(0.3, gt=0, description="voxel the target's (the earlier sessions') merged cloud is thinned to")
    source_downsampling: float = Field(0.5, gt=0, description="and the source's (the session's): coarser, fewer points to register for the same fit "
                                                              "(docs/measurements.md, \"The model kept to its building\")")
    max_correspondence_distance: float = Field(1.0, gt=0)
    max_iterations: int = Field(30, ge=1)
    min_constraint: float = Field(0.012, gt=0, le=1, description="applied only when the weakest eigenvalue of the point-to-plane information is at least this fraction of its strongest (constraint_ratio)")
    min_inlier_fraction: float = Field(0.2, gt=0, le=1, description="and at least this much of the session's cloud matched")
    max_rotation_deg: float = Field(2.0, gt=0, description="and the correction turns less than this")
    max_translation: float = Field(1.0, gt=0, description="and moves less than this (m)")


@dataclass(frozen=True)
class SessionAlignment:
    """One session's alignment: `transform` (world <- the session's world) when applied, identity otherwise."""

    session: int
    transform: np.ndarray
    applied: bool
    reason: str | None  # why not applied
    rotation_deg: float  # the registration's correction, applied or not
    translation_m: float
    constraint: float  # constraint_ratio: the point-to-plane information's weakest eigenvalue over its strongest
    inlier_fraction: float
    found: np.ndarray | None = None  # the registration's transform, applied or not

    def summary(self) -> dict:
        turn = Rotation.from_matrix(self.found[:3, :3]).as_rotvec(degrees=True) if self.found is not None else None
        figure = lambda v, digits: round(float(v), digits) if math.isfinite(v) else None  # noqa: E731
        return {"session": self.session, "applied": self.applied, "reason": self.reason, "rotation_deg": figure(self.rotation_deg, 4),
                "rotvec_deg": None if turn is None else [figure(v, 4) for v in turn], "translation_m": figure(self.translation_m, 4),
                "constraint": figure(self.constraint, 4),
                "inlier_fraction": figure(self.inlier_fraction, 3)}


def world_cloud(clouds: list[np.ndarray], poses: np.ndarray) -> np.ndarray:
    """Sensor-frame clouds placed at their poses (world <- sensor), merged."""
    if not len(clouds):
        return np.zeros((0, 3))
    return np.concatenate([np.asarray(c, float) @ P[:3, :3].T + P[:3, 3] for c, P in zip(clouds, poses)])


@dataclass(frozen=True)
class PreparedCloud:
    """A registration target: small_gicp's downsampled cloud with its covariances and tree, and
    how many points it was made from."""

    cloud: object
    tree: object
    size: int

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """Each downsampled point's surface normal (`surface_normals`), computed once."""
        return surface_normals(np.asarray(self.cloud.covs()))


def prepare(points: np.ndarray, voxel: float) -> PreparedCloud:
    """`points` thinned to `voxel` (m), with covariances and a tree."""
    import small_gicp as sg

    cloud, tree = sg.preprocess_points(np.asarray(points, float), downsampling_resolution=voxel, num_threads=1)
    return PreparedCloud(cloud, tree, len(points))


_PLANE_EPS = 1e-3  # the smallest eigenvalue small_gicp gives a regularised covariance (the others 1)


def surface_normals(covs: np.ndarray) -> np.ndarray:
    """Unit normals (n, 3), sign free, of small_gicp's regularised covariances (n, 4, 4 or 3, 3).
    preprocess_points sets each to U diag(1e-3, 1, 1) U^T, so I - C = (1 - 1e-3) n n^T: its
    largest column, normalised, is the normal, with no eigensolver (a batched eigh was most of the
    acceptance tests' time). A covariance not of that form (small_gicp's identity for a point with
    too few neighbours) gets eigh's axis of the smallest spread."""
    C = np.asarray(covs, float)[:, :3, :3]
    M = np.eye(3) - C
    k = np.argmax(np.einsum("nii->ni", M), axis=1)
    col = M[np.arange(len(M)), :, k]
    length = np.linalg.norm(col, axis=1)
    n = col / np.maximum(length, 1e-300)[:, None]
    odd = (length < 0.5) | (np.abs(np.einsum("nij,nj->ni", C, n) - _PLANE_EPS * n).max(axis=1, initial=0.0) > 1e-9)  # |col| >= (1 - 1e-3) / sqrt(3) when of the form
    if odd.any():
        n[odd] = np.linalg.eigh(C[odd])[1][:, :, 0]
    return n


def matched(target: PreparedCloud, points: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Of `points` (world), those with a target point within `max_distance`, and that point's surface normal."""
    points = np.asarray(points, float)
    idx, d2 = target.tree.batch_nearest_neighbor_search(points, num_threads=1)
    idx, d2 = np.asarray(idx).ravel(), np.asarray(d2).ravel()
    ok = (idx >= 0) & (d2 < max_distance**2)
    return points[ok], target.normals[idx[ok]]


def align_session(session: int, target: np.ndarray | PreparedCloud, source: np.ndarray, config: SessionAlignConfig) -> SessionAlignment:
    """`source` (the session's world points) registered onto `target` (the earlier sessions')."""
    import small_gicp as sg

    def refused(reason: str, **figures) -> SessionAlignment:
        base = {"rotation_deg": math.nan, "translation_m": math.nan, "constraint": math.nan, "inlier_fraction": 0.0}
        return SessionAlignment(session, np.eye(4), False, reason, **{**base, **figures})

    target_size = target.size if isinstance(target, PreparedCloud) else len(target)
    if target_size < 100 or len(source) < 100:
        return refused("too few points")
    c = config
    target = target if isinstance(target, PreparedCloud) else prepare(target, c.downsampling)
    source_cloud = prepare(source, c.source_downsampling).cloud
    r = sg.align(target.cloud, source_cloud, target.tree, init_T_target_source=np.eye(4), registration_type="GICP",
                 max_correspondence_distance=c.max_correspondence_distance, num_threads=1, max_iterations=c.max_iterations,
                 rotation_epsilon=1e-5, translation_epsilon=1e-4)
    T, H = np.asarray(r.T_target_source), np.asarray(r.H)
    if not (np.isfinite(T).all() and np.isfinite(H).all()):
        return refused("registration failed")
    inliers = r.num_inliers / max(source_cloud.size(), 1)
    rotation = float(np.degrees(np.linalg.norm(Rotation.from_matrix(T[:3, :3]).as_rotvec())))
    translation = float(np.linalg.norm(T[:3, 3]))
    aligned = source_cloud.points()[:, :3] @ T[:3, :3].T + T[:3, 3]
    constraint = constraint_ratio(*matched(target, aligned, c.max_correspondence_distance))
    figures = {"rotation_deg": rotation, "translation_m": translation, "constraint": constraint, "inlier_fraction": float(inliers), "found": T}
    reason = (f"matched {inliers:.2f} of the session < {c.min_inlier_fraction}" if inliers < c.min_inlier_fraction
              else f"constraint {constraint:.4f} < {c.min_constraint}" if not constraint >= c.min_constraint
              else f"rotation {rotation:.2f} deg > {c.max_rotation_deg}" if rotation > c.max_rotation_deg
              else f"translation {translation:.2f} m > {c.max_translation}" if translation > c.max_translation else None)
    if reason is not None:
        return refused(reason, **figures)
    return SessionAlignment(session, T, True, None, **figures)


def constraint_ratio(points: np.ndarray, normals: np.ndarray) -> float:
    """How well the matched `points` (the registered source, world; `matched`) pin a rigid motion
    against their target surfaces (`normals`): the weakest eigenvalue of their point-to-plane
    information over its strongest (rotation about the points' centroid, in metres at their RMS
    radius, so the ratio has no units). Each matched point constrains only along its surface's
    normal, so a direction the surfaces slide along (a flat ground alone, two parallel walls) has
    none; GICP's own Hessian gives such a direction the in-plane share of its regularised
    covariances instead, which many ground points make look like a constraint."""
    if len(points) < 6:
        return 0.0
    p = points - points.mean(axis=0)
    radius = float(np.sqrt((p**2).sum(axis=1).mean())) or 1.0
    J = np.hstack([np.cross(p, normals) / radius, normals])  # d(n . (R p + t)) / d(rotation * radius, translation)
    eig = np.linalg.eigvalsh(J.T @ J)
    return float(eig[0] / eig[-1]) if eig[-1] > 0 else 0.0


class SessionAligner:
    """`align_sessions` one session at a time: `add` each session in order, as its refinement ends.
    The online refinement's worker adds each session when it ends and prepares the target while the
    next one flies (`target`), so that the flight's end aligns only its last session."""

    def __init__(self, config: SessionAlignConfig):
        self.config = config
        self._world: list[np.ndarray] = []  # each session's cloud at its aligned poses
        self._target: PreparedCloud | None = None

    def add(self, session: int, clouds: list[np.ndarray], poses: np.ndarray) -> SessionAlignment | None:
        """The session (keyframe clouds, sensor frame, and their poses) aligned onto all before it; None
        for the first with any cloud (nothing to align onto) and for one with none."""
        if not len(clouds):
            return None
        placed = np.asarray(poses, float).reshape(-1, 4, 4)
        alignment = None
        if self._world:
            alignment = align_session(session, self.target(), world_cloud(clouds, placed), self.config)
            placed = np.einsum("ij,njk->nik", alignment.transform, placed)
        self._world.append(world_cloud(clouds, placed))
        self._target = None
        return alignment

    def target(self) -> PreparedCloud:
        """The sessions added so far, merged and prepared as the next one's target."""
        if self._target is None:
            self._target = prepare(np.concatenate(self._world), self.config.downsampling)
        return self._target

    def prepare(self) -> None:
        """Prepare the next session's target now (between sessions), its normals too, if any session was added."""
        if self._world:
            self.target().normals


def undrifted(keyframes: list, poses: np.ndarray, onset: float | None) -> tuple[list[np.ndarray], np.ndarray]:
    """A session's keyframe clouds and refined poses, those after its drift onset (frames the model
    drops) left out."""
    keep = [k for k, f in enumerate(keyframes) if onset is None or f.t <= onset]
    return [keyframes[k].points for k in keep], np.asarray(poses).reshape(-1, 4, 4)[keep]


def align_sessions(clouds: dict[int, list[np.ndarray]], poses: dict[int, np.ndarray], config: SessionAlignConfig) -> list[SessionAlignment]:
    """Each session after the first (in order) aligned onto all before it, as they are once aligned.

    `clouds[s]`: session s's keyframe clouds (sensor frame); `poses[s]`: their poses (k, 4, 4)."""
    aligner = SessionAligner(config)
    return [a for a in (aligner.add(s, clouds[s], poses[s]) for s in sorted(clouds)) if a is not None]
