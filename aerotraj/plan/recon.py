"""The recon flight (paper, "The Recon Trajectory"): a fast, high rectilinear lawnmower.

Flight lines run along the long side of the area's minimum rotated rectangle at
`nominal_roof_height + altitude_above_roof`, in the *perpendicular* orientation (spin axis along
the lines, scan plane across them), spaced by the scan width that the analytic density model
gives on the roof plane at `altitude_above_roof` for the recon density. The drone takes off at the
origin, climbs, flies the lines boustrophedon and returns. A flight longer than the battery allows
(`max_duration`) is refused. Geometry with shapely.
"""

from __future__ import annotations

import numpy as np

from aerotraj.errors import InputError, require, require_finite
from aerotraj.lidar import LidarSpec, Orientation, scan_footprint
from aerotraj.limits import check_area, check_height
from aerotraj.plan.flightplan import FlightPlan, Segment, SubTour


def area_polygon(area, pad: float = 10.0):
    """A shapely polygon from an (M,2) ENU ring, or the padded hull of a list of Buildings."""
    import shapely

    if isinstance(area, (list, tuple)) and area and hasattr(area[0], "footprint"):
        return shapely.union_all([shapely.Polygon(b.footprint) for b in area]).buffer(pad, join_style="mitre").convex_hull
    ring = np.asarray(area, float)
    require(ring.ndim == 2 and ring.shape[1] >= 2 and len(ring) >= 3, "area", ring.tolist(), "needs at least 3 [x, y] points")
    require_finite("area", ring)
    poly = shapely.Polygon(ring[:, :2])
    require(poly.is_valid and poly.area > 0, "area", ring.round(2).tolist(), "must be a simple polygon with an area")
    return poly


def _flight_lines(poly, spacing: float) -> tuple[list, np.ndarray]:
    """Boustrophedon lines across `poly` along its minimum rotated rectangle's long side, `spacing`
    apart, each clipped to the polygon: ([start, end] per line, the unit direction along them)."""
    import shapely

    rect = np.asarray(shapely.minimum_rotated_rectangle(poly).exterior.coords)[:4]
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    along = e1 if np.linalg.norm(e1) >= np.linalg.norm(e2) else e2
    along = along / np.linalg.norm(along)
    across = np.array([-along[1], along[0]])
    pts = np.asarray(poly.exterior.coords)
    a0, a1 = (pts @ along).min(), (pts @ along).max()
    c0, c1 = (pts @ across).min(), (pts @ across).max()
    n_lines = max(1, int(np.ceil((c1 - c0) / spacing)))
    offsets = (c0 + c1) / 2 + (np.arange(n_lines) - (n_lines - 1) / 2) * spacing
    lines = []
    for k, c in enumerate(offsets):
        cc = float(np.clip(c, c0 + 1e-6, c1 - 1e-6))
        seg = poly.intersection(shapely.LineString([cc * across + (a0 - 1) * along, cc * across + (a1 + 1) * along]))
        if seg.is_empty:
            continue
        s = np.asarray([q for g in getattr(seg, "geoms", [seg]) for q in g.coords]) @ along
        ends = [c * across + s.min() * along, c * across + s.max() * along]
        lines.append(ends if k % 2 == 0 else ends[::-1])
    return lines, along


def _lawnmower(lines: list, origin: np.ndarray, z: float) -> tuple[np.ndarray, list[Segment]]:
    """Waypoints and segments: take off at `origin`, climb to `z`, fly the lines, return and land;
    zero-length legs dropped."""
    wp = [origin, [origin[0], origin[1], z]]
    segs = [Segment("transit", "transit")]
    for p, q in lines:
        wp += [[p[0], p[1], z], [q[0], q[1], z]]
        segs += [Segment("transit", "transit"), Segment("recon", "perpendicular")]
    wp += [[origin[0], origin[1], z], origin]
    segs += [Segment("transit", "transit"), Segment("transit", "transit")]
    wp = np.array(wp, float)
    keep = np.r_[True, np.linalg.norm(np.diff(wp, axis=0), axis=1) > 1e-6]
    segs = [s for s, kk in zip(segs, keep[1:]) if kk]
    return wp[keep], segs


def plan_recon(
    area,
    lidar: LidarSpec,
    nominal_roof_height: float = 20.0,
    altitude_above_roof: float = 60.0,
    speed: float = 4.0,
    density: float = 1.0,
    max_duration: float = 25 * 60.0,
    origin=None,
    ground: float = 0.0,
) -> FlightPlan:
    """Lawnmower over `area` (ENU ring or Buildings); raises InputError past the battery limit or
    the limits on the area's extent and the roof height (`aerotraj.limits`)."""
    for name, v in (("nominal_roof_height", nominal_roof_height), ("altitude_above_roof", altitude_above_roof),
                    ("speed", speed), ("max_duration", max_duration)):
        require_finite(name, v)
    require(altitude_above_roof > 0, "altitude_above_roof", altitude_above_roof, "must be > 0 m")
    check_height(nominal_roof_height, "nominal_roof_height")
    require(max_duration > 0, "max_duration", max_duration, "must be > 0 s")
    poly = area_polygon(area)
    fp = scan_footprint(lidar, altitude_above_roof, density, Orientation.PERPENDICULAR, speed)
    spacing = fp.scan_width
    lines, along = _flight_lines(poly, spacing)
    z = ground + nominal_roof_height + altitude_above_roof
    start = lines[0][0]
    origin = np.array([start[0], start[1], ground]) if origin is None else np.asarray(origin, float).reshape(3)
    wp, segs = _lawnmower(lines, origin, z)
    axis = (float(along[0]), float(along[1]), 0.0)
    plan = FlightPlan(wp, segs, [SubTour("recon", "recon", 0, len(wp) - 1, axis, (0.0, 0.0, -1.0), speed)], speed=speed, origin=origin)
    if plan.duration > max_duration:
        area_m2 = poly.area
        raise InputError("area", f"{area_m2:.0f} m²",
                         f"the recon flight takes {plan.duration:.0f} s > the battery limit max_duration = {max_duration:.0f} s; "
                         f"split the area into parts of at most {area_m2 * max_duration / plan.duration:.0f} m² or raise max_duration")
    check_area(np.asarray(poly.exterior.coords), "area")  # after the battery: its message says how to split
    plan.meta = {"kind": "recon", "lidar": lidar.name, "area_m2": poly.area, "altitude_m": z, "line_spacing_m": spacing,
                 "lines": len(lines), "density": density, "speed": speed, "scan": fp.to_dict(),
                 "length_m": plan.length, "duration_s": plan.duration, "max_duration_s": max_duration}
    return plan
