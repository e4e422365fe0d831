"""Surface a building hides from its own tour (the strip of a podium's roof behind its tower), and
viewpoints that see it.

A tour's cells are sized by the density footprint, and a waypoint that would come closer than the
stand-off to another face is pushed away from it (`viewpoints.refold_points`): over a tower on a
podium the podium roof's waypoint goes up above the tower, from where the tower stands between the
drone and the roof strip at its foot. The density model (`unfold.surface_density`) does not see
that; `Sight` does: a line of sight is free when it crosses none of the building's faces before
the point (the planner's building, as the clearance knows it: no facade detail or roof clutter;
in a block, the neighbours' too).

`gap_viewpoints` samples a tour's charts on a grid and finds the gaps: samples that the tour's
waypoints reach at the target density by the density model, but not with the building in the way
(samples short of the density with nothing in the way are the cells' business, not this one's). For
them it adds viewpoints greedily (a set cover): candidates look at a gap sample from the stand-off
direction turned in the scan plane and tilted out of it within the beams, each as near as the
stand-off clearance allows along its ray; the candidate that brings most gaps to the density with a
free sight is taken, until none brings any. Gaps no candidate sees stay (counted in the plan's meta).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from aerotraj.lidar import LidarSpec
from aerotraj.plan.clearance import surface_scene
from aerotraj.plan.unfold import Cell, Chart, mount_rotation, standoff, surface_density

SPACING = 0.5  # m between the samples a tour's charts are checked on (strips narrower than a cell)
TURNS_DEG = (0.0, -15.0, 15.0, -30.0, 30.0, -45.0, 45.0, -60.0, 60.0)  # candidate directions, about the spin axis
TILT_FRACTION = 0.7  # out of the scan plane: this fraction of the outermost beam's elevation, each way
REACH = 2.0  # candidates along a ray up to REACH x the stand-off distance from the sample
SEED_CELL = 2.0  # m: candidates start from one gap sample per cube of this size
MIN_COS = 0.2  # candidate rays more grazing than this on the sample's face are not tried
_SHY = 1e-3  # m: a hit this close before the target is the target


class Sight:
    """Free lines of sight past a building's faces (walls, roofs, undersides) and its neighbours'
    (`clearance.surface_scene`): a segment is blocked where a ray along it hits a face short of its
    end (Open3D's ray casting)."""

    def __init__(self, building):
        self._scene, self._o = surface_scene(building)

    def free(self, sensors, points) -> np.ndarray:
        """(N,) whether the segment from each sensor to its point (both (N,3)) meets no face before the point."""
        import open3d as o3d

        s, p = np.asarray(sensors, float).reshape(-1, 3), np.asarray(points, float).reshape(-1, 3)
        d = p - s
        r = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        rays = np.hstack([s - self._o, d / r[:, None]]).astype(np.float32)
        hit = self._scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return ~(hit < r - _SHY)  # the point's own face is hit at r: no block


def seen_density(spec: LidarSpec, sight: Sight, sensors, rotation, points, normals) -> np.ndarray:
    """(P, N) `surface_density` from each of P sensors at N points, zero where the building is in the way."""
    sensors, points = np.asarray(sensors, float).reshape(-1, 3), np.asarray(points, float).reshape(-1, 3)
    rho = surface_density(spec, sensors[:, None, :], rotation, points[None], np.asarray(normals, float).reshape(-1, 3)[None])
    return _in_sight(sight, sensors, points, rho)


def _in_sight(sight: Sight, sensors: np.ndarray, points: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """`rho` (P, N), the density from each of P sensors at N points, zeroed in place where the building is in the way."""
    i, j = np.nonzero(rho > 0)
    blocked = ~sight.free(sensors[i], points[j])
    rho[i[blocked], j[blocked]] = 0.0
    return rho


@dataclass
class Samples:
    """Grid samples of a tour's charts: 3D points, their chart, (u, v) and normal."""

    points: np.ndarray
    chart: np.ndarray
    uv: np.ndarray
    normals: np.ndarray


def chart_samples(charts: list[Chart], spacing: float = SPACING) -> Samples:
    import shapely

    pts, idx, uvs, nrm = [], [], [], []
    for k, c in enumerate(charts):
        lo, hi = c.polygon.min(axis=0), c.polygon.max(axis=0)
        gu, gv = np.meshgrid(np.arange(lo[0] + spacing / 2, hi[0], spacing), np.arange(lo[1] + spacing / 2, hi[1], spacing), indexing="ij")
        uv = np.column_stack([gu.ravel(), gv.ravel()])
        uv = uv[shapely.contains_xy(c.shapely(), uv[:, 0], uv[:, 1])]
        pts.append(c.to_3d(uv))
        idx.append(np.full(len(uv), k))
        uvs.append(uv)
        nrm.append(np.repeat(c.n[None], len(uv), axis=0))
    return Samples(np.vstack(pts), np.concatenate(idx), np.vstack(uvs), np.vstack(nrm))


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """`v` turned by `angle` radians about the unit `axis` (Rodrigues)."""
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * (axis @ v) * (1 - np.cos(angle))


def _seeds(points: np.ndarray, gaps: np.ndarray) -> np.ndarray:
    """The gaps candidates start from: one per SEED_CELL cube of space (the first in it)."""
    _, first = np.unique(np.floor(points[gaps] / SEED_CELL).astype(int), axis=0, return_index=True)
    return gaps[np.sort(first)]


def _candidates(samples: Samples, charts: list[Chart], gaps: np.ndarray, spin_axis, spec: LidarSpec, distance: float, clearance) -> np.ndarray:
    """(C,3) viewpoints on rays from the gap samples (`_seeds`), each the nearest point of its ray
    (from the stand-off distance to REACH times it) that keeps the stand-off from the building."""
    a = np.asarray(spin_axis, float) / np.linalg.norm(spin_axis)
    tilt = TILT_FRACTION * float(np.max(np.abs(spec.beam_elevations())))
    steps = np.linspace(1.0, REACH, 1 + int(round((REACH - 1.0) * distance / SPACING))) * distance
    starts, dirs = [], []
    for g in _seeds(samples.points, gaps):
        w = standoff(charts[samples.chart[g]], a, 1.0)
        w /= np.linalg.norm(w)
        side = np.cross(a, w)  # tilting about this takes the ray out of the scan plane
        for turn in np.radians(TURNS_DEG):
            for t in (0.0, -tilt, tilt):
                d = _rotate(_rotate(w, a, turn), side, t)
                if d @ samples.normals[g] >= MIN_COS:
                    starts.append(samples.points[g])
                    dirs.append(d)
    if not starts:
        return np.zeros((0, 3))
    rays = np.asarray(starts)[:, None, :] + steps[None, :, None] * np.asarray(dirs)[:, None, :]  # (C, S, 3)
    ok = (clearance.distance(rays.reshape(-1, 3)).reshape(rays.shape[:2]) >= distance * (1 - 1e-3)) & (rays[..., 2] >= clearance.building.base)
    has = ok.any(axis=1)
    return rays[np.flatnonzero(has), ok[has].argmax(axis=1)]


def gap_viewpoints(charts: list[Chart], waypoints: np.ndarray, spin_axis, spec: LidarSpec, distance: float, density: float,
                   clearance, sight: Sight) -> tuple[list[Cell], np.ndarray, int]:
    """Cells (on the gap samples they were chosen for, SPACING wide, grid index -1) and their
    viewpoints that bring the tour's hidden samples to `density`, and how many hidden samples stay."""
    samples = chart_samples(charts)
    R = mount_rotation(spin_axis)
    rho = surface_density(spec, waypoints[:, None, :], R, samples.points[None], samples.normals[None])
    free = rho.max(axis=0, initial=0.0)
    seen = _in_sight(sight, waypoints, samples.points, rho).max(axis=0, initial=0.0)
    gaps = np.flatnonzero((free >= density) & (seen < density))
    if not len(gaps):
        return [], np.zeros((0, 3)), 0
    cand = _candidates(samples, charts, gaps, spin_axis, spec, distance, clearance)
    covers = seen_density(spec, sight, cand, R, samples.points[gaps], samples.normals[gaps]) >= density if len(cand) else np.zeros((0, len(gaps)), bool)
    cells, chosen, left = [], [], np.ones(len(gaps), bool)
    while left.any() and len(cand):
        gain = (covers & left).sum(axis=1)
        best = int(np.argmax(gain))
        if gain[best] == 0:
            break
        # The cell sits on the nearest gap it covers: where the viewpoint is for.
        mine = np.flatnonzero(covers[best] & left)
        g = gaps[mine[np.argmin(np.linalg.norm(samples.points[gaps[mine]] - cand[best], axis=1))]]
        cells.append(Cell(int(samples.chart[g]), -1, -1, samples.uv[g].copy(), (SPACING, SPACING)))
        chosen.append(cand[best])
        left &= ~covers[best]
    return cells, np.array(chosen).reshape(-1, 3), int(left.sum())
