"""Model points an opaque building model cannot contain: returns from inside a building's volume.

On glass (aerotraj.sim.glass) a beam goes through the pane to the floor slabs and the core behind
it, or is mirrored and reported along the beam beyond the pane (a ghost of what the reflection
hit). Both lie behind the facade as seen from the sensor, inside the building's solid, where the
envelope the model is of has no surface. The cloud knows each building as planning did (footprint,
base and eave height, from recon or as the user gave them; never the truth) and drops the model's
points deeper inside that solid than `margin_m` plus the footprint's error: inside the footprint
by that much and below the eaves by that much. The model and the footprints need not sit in the
same place: the take-off heading's error turns the whole model about the pad (decimetres at tens
of metres), and a recon'd footprint carries the recon flight's. So the footprints are first fitted
to the model's walls (2D ICP of the points in the walls' height band onto the footprint outlines:
a rotation about the vertical and a shift, trimmed to the points nearest the outlines, so the
interior's returns do not pull), and the model is cut in the fitted frame. A take-off tilt of a
few tenths of a degree puts a long building's roof decimetres below its eave at the far end, so
the vertical cut follows a plane fitted to the model's own roof where that lies below the eave. The eave is the lowest point of every roof shape,
so a pitched roof's surface is never cut. A part raised on another (a tower on a podium) bounds
its solid below by its base too; a building's lowest parts do not (below the ground under an
opaque building nothing is seen either, only ghosts).

Only the model is filtered (at the end, in the final poses): the odometry registers each scan
before its pose is known, and leaves inconsistent returns such as ghosts to its robust
registration (the adaptive correspondence threshold rejects them as outliers).

The passes over the model's points (a height band, then a box in the fitted frame) are one small
numba kernel (`_band_in_box`): NumPy's masks, index lists and gathers over millions of points, for
the few that lie deep inside, were most of the cut's time.
"""

from __future__ import annotations

import numba
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from aerotraj.errors import InputError

Ring = list[tuple[float, float]]


class Solid(BaseModel):
    """One building (or building part) as planning knows it, in the mission's ENU metres."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    footprint: Ring = Field(min_length=3)
    holes: list[Ring] = Field(default_factory=list)
    base: float
    eave: float
    raised: bool = Field(False, description="a part standing on another part: its base bounds the solid below")

    @field_validator("eave")
    @classmethod
    def _above_base(cls, eave: float, info) -> float:
        base = info.data.get("base")
        if base is not None and not eave > base:
            raise ValueError(f"eave {eave} must be above base {base}")
        return eave


class InteriorConfig(BaseModel):
    """PipelineConfig.interior: which solids' interiors leave the model, and how deep is inside."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(True, description="drop model points deeper than the margin inside a known building's solid")
    margin_m: float = Field(0.5, ge=0, description="how much deeper than the footprint's error a point must lie to be dropped (m)")
    footprint_error_m: float = Field(0.3, ge=0, description="how far the known footprint and eave may be off after the fit (m): recon's rooftop boundary budget")
    fit: bool = Field(True, description="fit the footprints to the model's walls before cutting (the model's georeferencing error)")
    fit_gate_m: float = Field(2.0, gt=0, description="wall points at most this far from an outline take part in the fit's first round (m)")
    fit_points: int = Field(5000, ge=100, description="wall points the fit uses at most (every k-th)")
    solids: list[Solid] = Field(default_factory=list, description="the session's buildings (the mission sets these; none: nothing is dropped)")


def solids_of(building) -> list[dict]:
    """The Solid fields of a planning building (aerotraj.world Building, or PartedBuilding: one per part)."""
    parts = building.parts
    ground = min(p.base for p in parts)
    return [{"footprint": np.asarray(p.footprint, float).tolist(), "holes": [np.asarray(h, float).tolist() for h in p.holes],
             "base": float(p.base), "eave": float(p.eave), "raised": bool(p.base > ground)} for p in parts]


def with_solids(settings: dict, building) -> dict:
    """Cloud session settings (PipelineConfig fields) with `building`'s solids in their interior section."""
    return {**settings, "interior": {**settings.get("interior", {}), "solids": solids_of(building)}}


def fit_footprints(xyz: np.ndarray, config: InteriorConfig) -> tuple[np.ndarray, np.ndarray]:
    """(R (2, 2), t (2,)) that take the model's horizontal coordinates onto the solids' outlines:
    trimmed point-to-outline ICP of the wall band's points (above each base, below each eave by
    half a metre: no ground, no roof), the gate halving each round down to `margin_m`. Identity
    when there are too few wall points or they fix no rotation (a single straight wall)."""
    import shapely
    from shapely.geometry import Polygon

    from aerotraj.slam.umeyama import umeyama_alignment

    R, t = np.eye(2), np.zeros(2)
    rings = [np.asarray(r, float) for s in config.solids for r in (s.footprint, *s.holes)]
    a = np.concatenate(rings)
    ab = np.concatenate([np.roll(r, -1, axis=0) for r in rings]) - a  # the outlines' edges: a -> a + ab
    band = []
    for s in config.solids:
        idx = _band_in_box(xyz, s.base + 0.5, s.eave - 0.5, np.eye(2), np.zeros(2), _ANYWHERE, None)[0]
        idx = idx[:: max(1, len(idx) // (4 * config.fit_points))]  # evenly thinned before the polygon test
        band.append(idx[shapely.contains_xy(Polygon(s.footprint, s.holes).buffer(config.fit_gate_m), xyz[idx, 0], xyz[idx, 1])])
    band = np.unique(np.concatenate(band))
    p = xyz[band[:: max(1, len(band) // config.fit_points)], :2]
    gate = config.fit_gate_m
    for _ in range(12):
        q = p @ R.T + t
        on = _nearest_on_edges(q, a, ab)
        use = np.linalg.norm(q - on, axis=1) < gate
        if use.sum() < 100:
            break
        try:
            R_new, t_new, _ = umeyama_alignment(p[use].T, on[use].T)
        except InputError:
            break
        done = np.abs(R_new - R).max() < 1e-5 and np.abs(t_new - t).max() < 1e-4
        R, t, gate = R_new, t_new, max(config.margin_m, gate / 2)
        if done:
            break
    return R, t


_ANYWHERE = np.array([-np.inf, -np.inf, np.inf, np.inf])


@numba.njit(cache=True, nogil=True)
def _band_in_box(xyz, z0, z1, R, t, box, skip):
    """The points (N, 3) with z0 < z < z1, not `skip` (a mask, or None), whose (x, y) moved by
    R (2, 2), t lies strictly inside `box` (x0, y0, x1, y1): (their indices, moved x, moved y)."""
    n = len(xyz)
    idx, xs, ys = np.empty(n, np.int64), np.empty(n), np.empty(n)
    k = 0
    for i in range(n):
        z = xyz[i, 2]
        if not (z0 < z < z1) or (skip is not None and skip[i]):
            continue
        x = R[0, 0] * xyz[i, 0] + R[0, 1] * xyz[i, 1] + t[0]
        y = R[1, 0] * xyz[i, 0] + R[1, 1] * xyz[i, 1] + t[1]
        if box[0] < x < box[2] and box[1] < y < box[3]:
            idx[k], xs[k], ys[k] = i, x, y
            k += 1
    return idx[:k], xs[:k], ys[:k]


def _nearest_on_edges(q: np.ndarray, a: np.ndarray, ab: np.ndarray) -> np.ndarray:
    """The nearest point to each of q (n, 2) on the edges a -> a + ab (s, 2)."""
    u = np.clip(((q[:, None, :] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    on = a + u[..., None] * ab  # (n, s, 2)
    return on[np.arange(len(q)), ((on - q[:, None, :]) ** 2).sum(-1).argmin(axis=1)]


def interior_mask(xyz: np.ndarray, config: InteriorConfig) -> np.ndarray:
    """True for the points (N, 3) deeper than margin + error inside any of the config's solids
    (in the footprints' frame, after `fit_footprints` when `config.fit`)."""
    import shapely
    from shapely.geometry import Polygon

    xyz = np.asarray(xyz, float).reshape(-1, 3)
    inside = np.zeros(len(xyz), bool)
    if not config.enabled or not len(xyz) or not config.solids:
        return inside
    R, t = fit_footprints(xyz, config) if config.fit else (np.eye(2), np.zeros(2))
    depth = config.margin_m + config.footprint_error_m
    for k, s in enumerate(config.solids):
        solid = Polygon(s.footprint, s.holes)
        if not solid.is_valid:
            raise InputError(f"interior.solids[{k}].footprint", s.footprint[:4], "must be a simple polygon")
        core = solid.buffer(-depth)
        if core.is_empty:
            continue  # thinner than twice the depth: no point of it is surely inside
        z = xyz[:, 2]
        reach = _MAX_ROOF_DROP_M if config.fit else 0.0  # how far below the eave a tilted model's roof may lie
        # In the core's box, in the footprints' frame:
        idx, x, y = _band_in_box(xyz, s.base + depth if s.raised else -np.inf, s.eave - depth + reach, R, t, np.array(core.bounds), inside)
        within = shapely.contains_xy(core, x, y)
        idx, x, y = idx[within], x[within], y[within]
        eave = s.eave + (_roof_tilt(x, y, z[idx], s.eave) if config.fit else 0.0)
        inside[idx[z[idx] < eave - depth]] = True
    return inside


_MAX_ROOF_DROP_M = 2.0  # a model's roof below its eave by more than this is not taken for the roof
_MAX_TILT = np.radians(2.0)


def _roof_tilt(x: np.ndarray, y: np.ndarray, z: np.ndarray, eave: float) -> np.ndarray | float:
    """Where the model's roof lies against the eave above each deep-inside point (x, y): a plane
    fitted to the points within `_MAX_ROOF_DROP_M` below the eave and a metre above it (a flat
    roof, or none: the eave is the lowest point of every roof), trimmed twice, its tilt at most 2
    deg. A take-off tilt of a few tenths of a degree puts a 100 m roof's far end decimetres low,
    below the cut. Never raised above the eave (a pitched roof is above it anyway); 0 when there
    is no such layer."""
    near = (z > eave - _MAX_ROOF_DROP_M) & (z < eave + 1.0)
    if near.sum() < 200:
        return 0.0
    A = np.column_stack([x[near], y[near], np.ones(near.sum())])
    dz = z[near] - eave
    use = np.ones(len(dz), bool)
    for gate in (1.0, 0.3):
        coef = np.linalg.lstsq(A[use], dz[use], rcond=None)[0]
        use = np.abs(A @ coef - dz) < gate
        if use.sum() < 100:
            return 0.0
    coef = np.linalg.lstsq(A[use], dz[use], rcond=None)[0]
    tilt = np.hypot(coef[0], coef[1])
    if tilt > np.tan(_MAX_TILT):
        return 0.0
    return np.minimum(coef[0] * x + coef[1] * y + coef[2], 0.0)


def drop_interior(model, config: InteriorConfig):
    """The model (aerotraj.model.assemble.PointModel) without its interior points, and how many left."""
    from dataclasses import replace

    drop = interior_mask(model.xyz, config)
    n = int(drop.sum())
    if not n:
        return model, 0
    keep = ~drop
    return replace(model, xyz=model.xyz[keep], gps_time=model.gps_time[keep], session=model.session[keep],
                   intensity=None if model.intensity is None else model.intensity[keep]), n
