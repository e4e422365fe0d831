"""LiDAR specifications and the paper's analytic point-density model.

`LidarSpec` holds a spinning LiDAR's datasheet figures. The sensor frame: z is the spin axis,
azimuth a is measured in the x-y plane from x, elevation e from that plane towards +z; a ray is
(cos e cos a, cos e sin a, sin e). The plane e = 0 is the *scan plane*.

Timing: a sweep is fired column by column over one revolution (`sweep_duration`, 1 / rate_hz), all
beams of a column at once (Ouster; a Velodyne's 16 firings of a column lie within 55 us, taken as
one time here). `column_times` gives each column's time relative to the sweep's stamp; each point
is measured in the sensor frame as it was at its own column's time (what a driver publishes).

Density (paper, "Point Density-imposed Constraints")
-----------------------------------------------------
**Density is the number of points per square metre that a single frame puts on a planar surface.**
The paper defines the *scan* as "the portion of the surface for which the LiDAR's points have a
density no less than the target point density", and scan length as the length along the flight
"containing points from a single frame satisfying the minimum density constraint": a per-frame
figure. It is also what bounds the flight: with an OS1-64 (1024 x 10 Hz) the densest spot of a frame
at 20 m holds 33 points/m², so a 7.5 points/m² target caps the distance at 42 m, in line with the
paper's finding that SLAM loses track beyond 40 m. Accumulated over a pass the count is far higher
(each spot stays in view for many frames) and speed-dependent; `ScanFootprint.pass_density` reports
it, but the planner's guarantee is the per-frame one, so that every part of the surface is seen
at least once at the target density regardless of speed. The simulator's measured single-frame
density on a flat wall matches `frame_density` (tests/test_lidar.py).

The surface is a plane at perpendicular distance h. Surface coordinates: `along` (the direction of
motion) and `across` (perpendicular to it, in the surface), both from the foot of the perpendicular.
In the *parallel* orientation the scan plane contains the motion and the surface normal (spin axis
along `across`): scan lines run along the motion. A ray at azimuth a (from the normal) and elevation
e meets the plane at along = h tan a, across = h tan e / cos a. The Jacobian of that map gives

    density(a, e) = (1 - dropout) * cos(a)^3 * cos(e)^2 / (h^2 * da * de)

with da = 2 pi / horizontal_samples and de = vertical_fov / (beams - 1). In the *perpendicular*
orientation the spin axis lies along the motion and the roles of along and across swap.

Scan width is the extent across the motion covered at the target density as the drone passes
(a spot at offset `across` is densest when it passes the scan plane, so width is measured on the
line along = 0); scan length is the extent along the motion of the same single frame (on the
line across = 0). Beams, range limits and dropout are all taken into account.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from aerotraj.defaults import DEFAULT_SPEED
from aerotraj.errors import InputError, require, require_finite


class Orientation(str, Enum):
    PARALLEL = "parallel"
    PERPENDICULAR = "perpendicular"


@dataclass(frozen=True)
class LidarSpec:
    """A spinning multi-beam LiDAR. Angles in radians, lengths in metres."""

    name: str
    beams: int
    vertical_fov: float
    horizontal_samples: int
    rate_hz: float
    max_range: float
    min_range: float = 0.3
    range_noise: float = 0.015
    range_resolution: float = 0.001
    dropout: float = 0.0
    vertical_center: float = 0.0
    column_order: str = "ccw"  # firing order: "ccw" column 0 first, azimuth rising; "cw" azimuth falling
    stamp: str = "start"  # a sweep's time stamp: its first column's firing time ("start") or its last's ("end")

    def __post_init__(self):
        require(self.beams >= 2, "beams", self.beams, "at least 2 beams")
        require(0 < self.vertical_fov < math.pi, "vertical_fov", self.vertical_fov, "must be in (0, pi) rad")
        require(self.horizontal_samples >= 16, "horizontal_samples", self.horizontal_samples, "at least 16")
        require(self.rate_hz > 0, "rate_hz", self.rate_hz, "must be > 0")
        require(self.max_range > self.min_range >= 0, "max_range", self.max_range, f"must exceed min_range {self.min_range}")
        require(self.range_noise >= 0, "range_noise", self.range_noise, "must be >= 0")
        require(self.range_resolution > 0, "range_resolution", self.range_resolution, "must be > 0")
        require(0 <= self.dropout < 1, "dropout", self.dropout, "must be in [0, 1)")
        require(self.column_order in ("ccw", "cw"), "column_order", self.column_order, "'ccw' or 'cw'")
        require(self.stamp in ("start", "end"), "stamp", self.stamp, "'start' or 'end'")

    @property
    def beam_spacing(self) -> float:
        return self.vertical_fov / (self.beams - 1)

    @property
    def azimuth_spacing(self) -> float:
        return 2 * math.pi / self.horizontal_samples

    @property
    def points_per_frame(self) -> int:
        return self.beams * self.horizontal_samples

    @property
    def sweep_duration(self) -> float:
        """Seconds from a sweep's first column to the next sweep's first: one revolution."""
        return 1.0 / self.rate_hz

    def column_times(self) -> np.ndarray:
        """Each column's firing time (s) relative to the sweep's stamp, on whole nanoseconds as a
        driver publishes them (Ouster's column timestamps): columns fire one every
        sweep_duration / columns in `column_order`; with `stamp` "end" every time is <= 0."""
        n = self.horizontal_samples
        order = np.arange(n) if self.column_order == "ccw" else (n - np.arange(n)) % n
        ns = np.round(order * (1e9 * self.sweep_duration / n))
        if self.stamp == "end":
            ns -= ns.max()
        return ns / 1e9

    def beam_elevations(self) -> np.ndarray:
        """Elevation of each beam, lowest first (beam index = ring)."""
        half = self.vertical_fov / 2
        return np.linspace(self.vertical_center - half, self.vertical_center + half, self.beams)

    def azimuths(self) -> np.ndarray:
        return np.arange(self.horizontal_samples) * self.azimuth_spacing

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions in the sensor frame, shape (beams, horizontal_samples, 3)."""
        e = self.beam_elevations()[:, None]
        a = self.azimuths()[None, :]
        ce = np.cos(e)
        return np.stack(np.broadcast_arrays(ce * np.cos(a), ce * np.sin(a), np.sin(e)), axis=-1)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


_DEG = math.pi / 180

# Datasheet figures. Ouster OS1 rev6/7: 45 deg vertical FOV, 120 m at 80% reflectivity, 0.1 cm
# range resolution, about 1.5 cm precision at 20 m. Velodyne VLP-16: 30 deg, 100 m, 0.2 deg at 10 Hz.
_PRESETS: dict[str, LidarSpec] = {
    "ouster-os1-64": LidarSpec("ouster-os1-64", 64, 45 * _DEG, 1024, 10.0, 120.0, 0.3, 0.015, 0.001, 0.01),
    "ouster-os1-128": LidarSpec("ouster-os1-128", 128, 45 * _DEG, 1024, 10.0, 120.0, 0.3, 0.015, 0.001, 0.01),
    "ouster-os1-32": LidarSpec("ouster-os1-32", 32, 45 * _DEG, 1024, 10.0, 120.0, 0.3, 0.015, 0.001, 0.01),
    "velodyne-vlp16": LidarSpec("velodyne-vlp16", 16, 30 * _DEG, 1800, 10.0, 100.0, 0.5, 0.015, 0.002, 0.01, column_order="cw"),
}
# Ouster lidar modes (columns x Hz); the name "ouster-os1-64@2048x10" selects one.
_OUSTER_MODES = {"512x10", "512x20", "1024x10", "1024x20", "2048x10"}


# Pre-computed flight parameters per preset (paper, "SLAM-imposed Constraints": "a practical
# implementation will include pre-computed parameters for different LiDAR models"), regenerated by
# `aerotraj sweep --write-preset`; a preset without an entry gets the paper's OS1-64 choice.
RECOMMENDED_FILE = Path(__file__).with_name("lidar_recommended.json")


@dataclass(frozen=True)
class FlightParameters:
    speed: float  # m/s
    distance: float  # m from the surface
    orientation_deg: float = 0.0  # LiDAR turned about the surface normal from parallel
    source: str = "paper: 1 m/s, 20 m, parallel (OS1-64, Cartographer, AirSim)"

    def to_dict(self) -> dict:
        return asdict(self)


def recommended(name: str, path: Path | None = None) -> FlightParameters:
    """The preset's recommended flight parameters (a mode suffix falls back to the base preset)."""
    preset(name)
    path = Path(path or RECOMMENDED_FILE)
    table = json.loads(path.read_text()) if path.is_file() else {}
    entry = table.get(name) or table.get(name.partition("@")[0])
    return FlightParameters(**entry) if entry else FlightParameters(1.0, 20.0, 0.0)


def write_recommended(name: str, params: FlightParameters, path: Path | None = None) -> Path:
    """Store `params` for preset `name` in the table (atomic rewrite; other presets kept)."""
    preset(name)
    path = Path(path or RECOMMENDED_FILE)
    table = json.loads(path.read_text()) if path.is_file() else {}
    table[name] = params.to_dict()
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(dict(sorted(table.items())), indent=1) + "\n")
    tmp.replace(path)
    return path


def preset_names() -> list[str]:
    return sorted(_PRESETS)


def preset(name: str) -> LidarSpec:
    """A named LiDAR; Ouster presets take a mode suffix, e.g. ``ouster-os1-64@1024x20``."""
    base, _, mode = name.partition("@")
    if base not in _PRESETS:
        raise InputError("lidar", name, f"unknown LiDAR preset; known: {', '.join(preset_names())}")
    spec = _PRESETS[base]
    if not mode:
        return spec
    if not base.startswith("ouster-") or mode not in _OUSTER_MODES:
        raise InputError("lidar", name, f"unknown mode {mode!r}; Ouster modes: {', '.join(sorted(_OUSTER_MODES))}")
    cols, hz = mode.split("x")
    from dataclasses import replace

    return replace(spec, name=name, horizontal_samples=int(cols), rate_hz=float(hz))


def _density_constant(spec: LidarSpec, distance: float) -> float:
    """Density at the foot of the perpendicular (a = e = 0); every other spot has less."""
    return (1 - spec.dropout) / (distance**2 * spec.azimuth_spacing * spec.beam_spacing)


def frame_density(spec: LidarSpec, distance: float, along, across, orientation: Orientation | str = Orientation.PARALLEL):
    """Points per m² that one frame puts at surface coordinates (along, across); 0 outside the beams or range."""
    orientation = Orientation(orientation)
    along, across = np.broadcast_arrays(np.asarray(along, float), np.asarray(across, float))
    if orientation is Orientation.PERPENDICULAR:
        along, across = across, along
    h = float(distance)
    a = np.arctan2(along, h)
    e = np.arctan2(across * np.cos(a), h)
    rho = _density_constant(spec, h) * np.cos(a) ** 3 * np.cos(e) ** 2
    r = h / (np.cos(a) * np.cos(e))
    elev = spec.beam_elevations()
    inside = (e >= elev[0] - 1e-12) & (e <= elev[-1] + 1e-12) & (r <= spec.max_range) & (r >= spec.min_range)
    return np.where(inside, rho, 0.0)


@dataclass(frozen=True)
class ScanFootprint:
    """What one pass at a given distance, orientation and speed covers at the target density."""

    lidar: str
    distance: float
    orientation: str
    target_density: float
    scan_width: float
    scan_length: float
    peak_density: float
    max_distance: float
    speed: float
    frame_spacing: float
    overlap: float
    pass_density: float = field(default=0.0)

    def to_dict(self) -> dict:
        return asdict(self)


def max_distance_for_density(spec: LidarSpec, density: float) -> float:
    """The farthest distance at which any part of a frame still reaches `density`."""
    return min(spec.max_range, math.sqrt((1 - spec.dropout) / (density * spec.azimuth_spacing * spec.beam_spacing)))


def _check_pass(spec: LidarSpec, distance: float, density: float, speed: float) -> None:
    """InputError unless distance, density and speed are finite and a pass with them can be flown."""
    require_finite("distance", distance)
    require_finite("density", density)
    require_finite("speed", speed)
    require(density > 0, "density", density, "target density must be > 0 points/m²")
    require(speed > 0, "speed", speed, "must be > 0 m/s")
    require(distance > spec.min_range, "distance", distance, f"must exceed the LiDAR's minimum range {spec.min_range} m")
    require(distance < spec.max_range, "distance", distance, f"must be below the LiDAR's maximum range {spec.max_range} m")


def _beam_extent(spec: LidarSpec, h: float, k: float) -> float:
    """Beam-direction extent on the line a = 0 where cos^2 e >= k, inside the beams, within range."""
    elev = spec.beam_elevations()
    e_lim = min(math.acos(math.sqrt(k)), math.acos(min(1.0, h / spec.max_range)))
    e_lo, e_hi = max(elev[0], -e_lim), min(elev[-1], e_lim)
    return h * (math.tan(e_hi) - math.tan(e_lo)) if e_hi > e_lo else 0.0


def _azimuth_extent(spec: LidarSpec, h: float, k: float) -> float:
    """Azimuth extent on the line e = 0 (or the beam nearest it) where cos^3 a * cos^2 e0 >= k, within range."""
    elev = spec.beam_elevations()
    e0 = float(np.clip(0.0, elev[0], elev[-1]))
    ka = k / math.cos(e0) ** 2
    a_lim = math.acos(min(1.0, ka ** (1 / 3))) if ka <= 1 else 0.0
    a_lim = min(a_lim, math.acos(min(1.0, h / (spec.max_range * math.cos(e0)))))
    return 2 * h * math.tan(a_lim)


def _centre_line_density(spec: LidarSpec, h: float, length: float, orientation: Orientation, speed: float) -> float:
    """Accumulated count on the track's centre line over one pass: integral of the per-frame density
    along the motion times frames per metre."""
    s = np.linspace(-length, length, 2001)
    rho = frame_density(spec, h, s, 0.0, orientation)
    return float(np.trapezoid(rho, s) * spec.rate_hz / speed)


def scan_footprint(
    spec: LidarSpec,
    distance: float,
    density: float,
    orientation: Orientation | str = Orientation.PARALLEL,
    speed: float = DEFAULT_SPEED,
) -> ScanFootprint:
    """Scan width and scan length (paper) for a pass at `distance` from a plane.

    Raises InputError when the distance or density cannot be met, saying what would.
    """
    orientation = Orientation(orientation)
    _check_pass(spec, distance, density, speed)
    h = float(distance)
    peak = _density_constant(spec, h)
    dmax = max_distance_for_density(spec, density)
    if peak < density:
        raise InputError(
            "distance",
            distance,
            f"at {h:g} m a {spec.name} frame reaches at most {peak:.2f} points/m² < target {density:g}; "
            f"fly at most {dmax:.1f} m from the surface or lower the density",
        )
    k = density / peak  # need cos^3(a) cos^2(e) >= k
    beam_extent, azimuth_extent = _beam_extent(spec, h, k), _azimuth_extent(spec, h, k)
    if orientation is Orientation.PARALLEL:
        width, length = beam_extent, azimuth_extent
    else:
        width, length = azimuth_extent, beam_extent
    if width <= 0 or length <= 0:
        raise InputError("distance", distance, f"no part of a frame at {h:g} m meets {density:g} points/m²; fly closer than {dmax:.1f} m")
    spacing = speed / spec.rate_hz
    pass_density = _centre_line_density(spec, h, length, orientation, speed)
    return ScanFootprint(
        lidar=spec.name,
        distance=h,
        orientation=orientation.value,
        target_density=float(density),
        scan_width=float(width),
        scan_length=float(length),
        peak_density=float(peak),
        max_distance=float(dmax),
        speed=float(speed),
        frame_spacing=float(spacing),
        overlap=float(max(0.0, 1 - spacing / length)),
        pass_density=pass_density,
    )
