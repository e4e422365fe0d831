"""Model points an opaque building model cannot contain: returns from inside a building's volume.

On glass (aerotraj.sim.glass) a beam goes through the pane to the floor slabs and the core behind
it, or is mirrored and reported along the beam beyond the pane (a ghost of what the reflection
hit). Both lie behind the facade as seen from the sensor, inside the building's solid, where the
envelope the model is of has no surface. The cloud knows each building as planning did (footprint,
base and eave height, from recon or as the user gave them; never the truth) and drops the model's
points deeper inside that solid than `margin_m` plus the footprint's error: inside the footprint
by that much and below the eaves by that much. The eave is the lowest point of every roof shape,
so a pitched roof's surface is never cut. A part raised on another (a tower on a podium) bounds
its solid below by its base too; a building's lowest parts do not (below the ground under an
opaque building nothing is seen either, only ghosts).

Only the model is filtered (at the end, in the final poses): the odometry registers each scan
before its pose is known, and leaves inconsistent returns such as ghosts to its robust
registration (the adaptive correspondence threshold rejects them as outliers).
"""

from __future__ import annotations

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
    footprint_error_m: float = Field(0.3, ge=0, description="how far the known footprint and eave may be off (m): recon's rooftop boundary budget")
    solids: list[Solid] = Field(default_factory=list, description="the session's buildings (the mission sets these; none: nothing is dropped)")


def solids_of(building) -> list[dict]:
    """The Solid fields of a planning building (aerotraj.world Building, or PartedBuilding: one per part)."""
    parts = tuple(getattr(building, "parts", None) or (building,))
    ground = min(p.base for p in parts)
    return [{"footprint": np.asarray(p.footprint, float).tolist(), "holes": [np.asarray(h, float).tolist() for h in p.holes],
             "base": float(p.base), "eave": float(p.eave), "raised": bool(p.base > ground)} for p in parts]


def with_solids(settings: dict, building) -> dict:
    """Cloud session settings (PipelineConfig fields) with `building`'s solids in their interior section."""
    return {**settings, "interior": {**settings.get("interior", {}), "solids": solids_of(building)}}


def interior_mask(xyz: np.ndarray, config: InteriorConfig) -> np.ndarray:
    """True for the points (N, 3) deeper than margin + error inside any of the config's solids."""
    import shapely
    from shapely.geometry import Polygon

    xyz = np.asarray(xyz, float).reshape(-1, 3)
    inside = np.zeros(len(xyz), bool)
    if not config.enabled or not len(xyz):
        return inside
    depth = config.margin_m + config.footprint_error_m
    for k, s in enumerate(config.solids):
        core = Polygon(s.footprint, s.holes).buffer(-depth)
        if not core.is_valid:
            raise InputError(f"interior.solids[{k}].footprint", s.footprint[:4], "must be a simple polygon")
        if core.is_empty:
            continue  # thinner than twice the depth: no point of it is surely inside
        low = s.base + depth if s.raised else -np.inf
        cand = ~inside & (xyz[:, 2] < s.eave - depth) & (xyz[:, 2] > low)
        idx = np.flatnonzero(cand)
        inside[idx[shapely.contains_xy(core, xyz[idx, 0], xyz[idx, 1])]] = True
    return inside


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
