"""Viewpoint filtering (paper, "Point-Cloud Compression"): drop the returns not worth sending.

A return is dropped, for the first reason that applies, when it is
* ``zero``: a zero return or one closer than the sensor's minimum range (range < min_range;
  Ouster reports "no return" as range 0);
* ``beyond``: farther than `max_range` (default the sensor's), where returns are unreliable;
* ``body``: inside the drone's own body, a box given in the body frame (the frame's `mount` is
  body <- sensor), by default 1.2 m x 1.2 m x 0.6 m around the body origin;
* ``sky``: on a beam pointing at the sky: a beam whose ray direction *in the world* has an
  elevation above `sky_elevation` (default 30 deg). The world attitude is the caller's
  world <- sensor rotation when given, else the frame's mount with the body taken as level
  (yaw does not change elevation; a multirotor's roll and pitch stay within a few degrees).
  Such beams see sky except under an overhang, and the flight plans put every surface in view of
  beams below the threshold, so what they return is dropped too.

Everything else is kept; `FilterReport` counts each reason and the fraction kept (of the
frame's returns and of the sensor's full beams x columns image, which is what the unfiltered
sensor stream carries). Only NumPy; nothing here needs a library.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from aerotraj.errors import InputError, require
from aerotraj.frame import Frame
from aerotraj.lidar import preset


@dataclass
class ViewpointFilter:
    sky_elevation: float = math.radians(30.0)
    max_range: float | None = None  # metres; None = the sensor's max_range
    min_range: float | None = None  # metres; None = the sensor's min_range
    body_min: tuple[float, float, float] = (-0.6, -0.6, -0.4)  # body frame, metres
    body_max: tuple[float, float, float] = (0.6, 0.6, 0.2)

    def __post_init__(self):
        require(-math.pi / 2 <= self.sky_elevation <= math.pi / 2, "sky_elevation", self.sky_elevation, "must be in [-pi/2, pi/2] rad")
        require(all(a <= b for a, b in zip(self.body_min, self.body_max)), "body_min", self.body_min, "must be <= body_max per axis")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class FilterReport:
    total: int
    kept: int
    dropped: dict[str, int] = field(default_factory=dict)
    sensor_pixels: int = 0

    @property
    def fraction_kept(self) -> float:
        return self.kept / self.total if self.total else 1.0

    @property
    def fraction_of_sensor(self) -> float:
        return self.kept / self.sensor_pixels if self.sensor_pixels else float("nan")

    def to_dict(self) -> dict:
        return {**asdict(self), "fraction_kept": self.fraction_kept, "fraction_of_sensor": self.fraction_of_sensor}


_RAYS: dict[str, np.ndarray] = {}


def _rays(frame: Frame, spec) -> np.ndarray:
    """Unit ray of every return: its nominal ray when organised (so zero returns have one too)."""
    if frame.ring is not None and frame.column is not None:
        if spec.name not in _RAYS:  # the sensor's ray table, flat, computed once per sensor
            _RAYS[spec.name] = spec.ray_directions().reshape(-1, 3)
        pixel = np.asarray(frame.ring, np.int64) * spec.horizontal_samples + np.asarray(frame.column, np.int64)
        return np.take(_RAYS[spec.name], pixel, axis=0)
    norm = np.linalg.norm(frame.points.astype(np.float64), axis=1, keepdims=True)
    return np.divide(frame.points, norm, out=np.zeros((len(frame.points), 3)), where=norm > 0)


def viewpoint_mask(frame: Frame, config: ViewpointFilter | None = None,
                   world_from_sensor: np.ndarray | None = None) -> tuple[np.ndarray, FilterReport]:
    """Boolean keep-mask over the frame's points and the report of what was dropped and why."""
    config = config or ViewpointFilter()
    if not frame.sensor:
        raise InputError("sensor", frame.sensor, "the viewpoint filter needs the frame's LiDAR preset")
    spec = preset(frame.sensor)
    pts = frame.points.astype(np.float64)
    rng = np.linalg.norm(pts, axis=1)
    lo = spec.min_range if config.min_range is None else config.min_range
    hi = spec.max_range if config.max_range is None else config.max_range
    if world_from_sensor is None:
        rot = np.asarray(frame.mount, float)[:3, :3]
    else:
        rot = np.asarray(world_from_sensor, float)
        require(rot.shape in ((3, 3), (4, 4)), "world_from_sensor", rot.shape, "a 3x3 rotation or 4x4 pose")
        rot = rot[:3, :3]
    up = _rays(frame, spec) @ rot[2]  # z of each ray in the world = sin(elevation)
    body = np.asarray(frame.mount, float)
    in_body = pts @ body[:3, :3].T
    in_body += body[:3, 3]
    inside = np.ones(len(pts), bool)
    for k in range(3):  # per axis, on columns: np.all(..., axis=1) on (N, 3) is the slow part otherwise
        inside &= (in_body[:, k] >= config.body_min[k]) & (in_body[:, k] <= config.body_max[k])
    reasons = {
        "zero": rng < lo,
        "beyond": rng > hi,
        "body": inside,
        "sky": up > math.sin(config.sky_elevation),
    }
    keep = np.ones(len(pts), bool)
    dropped = {}
    for name, hit in reasons.items():
        hit &= keep
        dropped[name] = int(np.count_nonzero(hit))
        keep &= ~hit
    return keep, FilterReport(len(pts), int(keep.sum()), dropped, spec.points_per_frame)


def viewpoint_filter(frame: Frame, config: ViewpointFilter | None = None,
                     world_from_sensor: np.ndarray | None = None) -> tuple[Frame, FilterReport]:
    """A copy of the frame with only the kept returns (every per-point array follows: ring, column,
    intensity, point_time) and the report."""
    keep, report = viewpoint_mask(frame, config, world_from_sensor)
    out = replace(frame)
    out.subset(keep)
    return out, report
