"""Autopilot and GIS exports of a `FlightPlan`, in WGS84 around a `LocalFrame` (and local ENU in CSV).

Formats: QGroundControl `.plan` JSON (QGC's plan file format: file version 1, mission version 2
with globalPlanAltitudeMode, SimpleItems MAV_CMD_NAV_WAYPOINT with a fixed yaw in the
relative-altitude frame, at each sub-tour's first waypoint the mount command, a hover while the
mount turns and MAV_CMD_DO_CHANGE_SPEED (aerotraj.plan.mount), plannedHomePosition,
the required geoFence (version 2) and rallyPoints (version 2, which QGC still loads; both empty);
tests/test_export.py checks it against a JSON schema written from QGC's documentation and loader), QGC WPL 110 `.waypoints` text (what ArduPilot Mission Planner and
pymavlink's `mavwp` read), KML and GeoJSON (the tours as lines, the mount changes as points with
their command) and CSV. Home is the plan's origin; altitudes
of mission items are metres above home. Geodesy goes through `aerotraj.geo.LocalFrame` (pyproj);
the frame is always the caller's (the one the plan was made in), never a default.

The formats are small fixed text/JSON layouts, so they are written here with the standard library
rather than through a GIS or MAVLink dependency; the tests read them back with pymavlink, json and
MAVSDK (its importers, and an upload over the MAVLink mission protocol to its mission server).
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from aerotraj.geo import LocalFrame
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.plan.mount import (
    COMMAND_NAMES,
    MAV_FRAME_GLOBAL_RELATIVE_ALT,
    MAV_FRAME_MISSION,
    MountConfig,
    hover_item,
    mount_angles,
    mount_command,
)

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_CHANGE_SPEED = 178
MAV_FRAME_GLOBAL = 0
MAV_AUTOPILOT_GENERIC = 0
MAV_TYPE_QUADROTOR = 2
QGC_ALTITUDE_MODE_RELATIVE = 1  # QGroundControlQmlGlobal::AltMode: 0 mixed, 1 relative (frame 3), 2 absolute (frame 0), ...
ACCEPTANCE_RADIUS = 1.0  # m


def heading_deg(yaw: float) -> float:
    """ENU yaw (rad from east, counter-clockwise) -> compass heading (deg clockwise from north)."""
    return (90.0 - math.degrees(yaw)) % 360.0


def _geo(plan: FlightPlan, frame: LocalFrame):
    lat, lon, _ = frame.to_wgs84(plan.waypoints)
    hlat, hlon, halt = frame.to_wgs84(np.asarray(plan.origin, float)[None])
    rel = plan.waypoints[:, 2] - float(plan.origin[2])
    return lat, lon, rel, (float(hlat[0]), float(hlon[0]), float(halt[0]))


def mission_items(plan: FlightPlan, frame: LocalFrame, mount: MountConfig | None = None) -> list[dict]:
    """(command, frame, params[7]) per mission item: the waypoints, and after each tour's first one
    (the boundary, where the previous tour ended) the tour's mount command, the hover while the
    mount turns and the tour's speed. DO items run when the NAV item before them is reached."""
    mount = MountConfig() if mount is None else mount
    lat, lon, rel, _ = _geo(plan, frame)
    yaw = heading_deg(plan.yaw)
    starts = {t.first: t for t in plan.tours}
    items = []
    for k in range(len(plan.waypoints)):
        items.append({"command": MAV_CMD_NAV_WAYPOINT, "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT,
                      "params": [0, ACCEPTANCE_RADIUS, 0, yaw, float(lat[k]), float(lon[k]), float(rel[k])]})
        if k in starts:
            t = starts[k]
            items += [mount_command(t, plan.yaw, mount), hover_item(mount, lat[k], lon[k], rel[k], yaw),
                      {"command": MAV_CMD_DO_CHANGE_SPEED, "frame": MAV_FRAME_MISSION, "params": [1, float(t.speed), -1, 0, 0, 0, 0]}]
    return items


def mount_changes(plan: FlightPlan, frame: LocalFrame, mount: MountConfig | None = None) -> list[dict]:
    """Per tour: where its mount is set (lon, lat, metres above home), the angles and the command."""
    mount = MountConfig() if mount is None else mount
    lat, lon, rel, _ = _geo(plan, frame)
    out = []
    for t in plan.tours:
        cmd, a = mount_command(t, plan.yaw, mount), mount_angles(t, plan.yaw)
        out.append({"tour": t.name, "coordinates": [float(lon[t.first]), float(lat[t.first]), round(float(rel[t.first]), 3)],
                    "pitch_deg": a.pitch, "roll_deg": a.roll, "yaw_deg": a.yaw, "mount": mount.kind, "hover_s": mount.hover_s,
                    "command": COMMAND_NAMES[cmd["command"]], "command_id": cmd["command"], "params": _json_params(cmd["params"])})
    return out


def _json_params(params) -> list:
    """NaN (MAVLink's "unset") as null, as QGC writes it: JSON has no NaN."""
    return [None if isinstance(p, float) and math.isnan(p) else p for p in params]


def to_qgc_plan(plan: FlightPlan, frame: LocalFrame, mount: MountConfig | None = None) -> dict:
    _, _, _, home = _geo(plan, frame)
    items = []
    for i, it in enumerate(mission_items(plan, frame, mount), start=1):
        item = {"type": "SimpleItem", "autoContinue": True, "command": it["command"], "doJumpId": i, "frame": it["frame"],
                "params": _json_params(it["params"])}
        if it["frame"] == MAV_FRAME_GLOBAL_RELATIVE_ALT:  # an item with a position: QGC's altitude trio
            item.update({"AMSLAltAboveTerrain": None, "Altitude": it["params"][6], "AltitudeMode": QGC_ALTITUDE_MODE_RELATIVE})
        items.append(item)
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "aerotraj",
        "mission": {"version": 2, "firmwareType": MAV_AUTOPILOT_GENERIC, "vehicleType": MAV_TYPE_QUADROTOR,
                    "globalPlanAltitudeMode": QGC_ALTITUDE_MODE_RELATIVE, "cruiseSpeed": plan.speed, "hoverSpeed": plan.speed,
                    "plannedHomePosition": list(home), "items": items},
        "geoFence": {"version": 2, "circles": [], "polygons": []},
        "rallyPoints": {"version": 2, "points": []},
    }


def to_wpl(plan: FlightPlan, frame: LocalFrame, mount: MountConfig | None = None) -> str:
    """QGC WPL 110 text: line 0 is home (absolute altitude), then the mission items (NaN as nan)."""
    _, _, _, home = _geo(plan, frame)
    rows = [[0, 1, MAV_FRAME_GLOBAL, MAV_CMD_NAV_WAYPOINT, 0, 0, 0, 0, home[0], home[1], home[2], 1]]
    for i, it in enumerate(mission_items(plan, frame, mount), start=1):
        rows.append([i, 0, it["frame"], it["command"], *it["params"], 1])
    fmt = lambda v: repr(float(v)) if isinstance(v, float) else str(v)  # noqa: E731  (full precision)
    return "QGC WPL 110\n" + "".join("\t".join(fmt(v) for v in r) + "\n" for r in rows)


def to_geojson(plan: FlightPlan, frame: LocalFrame, mount: MountConfig | None = None) -> dict:
    lat, lon, rel, home = _geo(plan, frame)
    coords = lambda a, b: [[float(lon[k]), float(lat[k]), round(float(rel[k]), 3)] for k in range(a, b + 1)]  # noqa: E731
    common = {"building": plan.meta.get("building"), "lidar": plan.meta.get("lidar"), "altitude": "metres above home"}
    feats = [{"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords(0, len(lat) - 1)},
              "properties": {"name": "plan", "length_m": plan.length, "duration_s": plan.duration, **common}}]
    for t in plan.tours:
        seg = plan.leg_lengths[t.first : t.last]
        feats.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords(t.first, t.last)},
                      "properties": {"name": t.name, "surface": t.surface, "speed_mps": t.speed, "length_m": float(seg.sum()),
                                     "spin_axis": list(t.spin_axis), **common}})
    for m in mount_changes(plan, frame, mount):
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": m.pop("coordinates")},
                      "properties": {"name": f"mount: {m['tour']}", **m}})
    feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [home[1], home[0], 0.0]}, "properties": {"name": "home"}})
    return {"type": "FeatureCollection", "features": feats}


def to_kml(plan: FlightPlan, frame: LocalFrame, mount: MountConfig | None = None) -> str:
    lat, lon, rel, _ = _geo(plan, frame)
    marks = []
    for t in plan.tours:
        c = " ".join(f"{lon[k]:.8f},{lat[k]:.8f},{rel[k]:.3f}" for k in range(t.first, t.last + 1))
        marks.append(f"<Placemark><name>{escape(t.name)}</name><LineString><altitudeMode>relativeToGround</altitudeMode>"
                     f"<coordinates>{c}</coordinates></LineString></Placemark>")
    for m in mount_changes(plan, frame, mount):
        lo, la, alt = m["coordinates"]
        what = (f"{m['command']} ({m['command_id']}) params {m['params']}: pitch {m['pitch_deg']:g}°, roll {m['roll_deg']:g}°, "
                f"yaw {m['yaw_deg']:g}° from the body; hover {m['hover_s']:g} s")
        marks.append(f"<Placemark><name>mount: {escape(m['tour'])}</name><description>{escape(what)}</description>"
                     f"<Point><altitudeMode>relativeToGround</altitudeMode><coordinates>{lo:.8f},{la:.8f},{alt:.3f}</coordinates></Point></Placemark>")
    name = escape(str(plan.meta.get("building", "aerotraj plan")))
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<kml xmlns="http://www.opengis.net/kml/2.2"><Document>'
            f"<name>{name}</name>{''.join(marks)}</Document></kml>\n")


def write_csv(plan: FlightPlan, path, frame: LocalFrame) -> Path:
    """One row per waypoint: ENU and WGS84, and the label of the leg that arrives there."""
    lat, lon, rel, _ = _geo(plan, frame)
    path = Path(path)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["index", "x", "y", "z", "lat", "lon", "alt_rel", "tour", "surface", "orientation"])
        for k, p in enumerate(plan.waypoints):
            seg = plan.segments[k - 1] if k else None
            tour = plan.tour_of_leg(max(k - 1, 0)).name
            w.writerow([k, *(f"{v:.4f}" for v in p), f"{lat[k]:.9f}", f"{lon[k]:.9f}", f"{rel[k]:.3f}", tour,
                        seg.surface if seg else "", seg.orientation if seg else ""])
    return path


def export_all(plan: FlightPlan, out_dir, frame: LocalFrame, stem: str = "plan", mount: MountConfig | None = None) -> dict[str, Path]:
    """Write every format into `out_dir`, the mount changes by `mount` (default: the gimbal manager); returns format -> path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"qgc": out / f"{stem}.plan", "wpl": out / f"{stem}.waypoints", "kml": out / f"{stem}.kml",
             "geojson": out / f"{stem}.geojson", "csv": out / f"{stem}.csv"}
    paths["qgc"].write_text(json.dumps(to_qgc_plan(plan, frame, mount), indent=1, allow_nan=False))
    paths["wpl"].write_text(to_wpl(plan, frame, mount))
    paths["kml"].write_text(to_kml(plan, frame, mount))
    paths["geojson"].write_text(json.dumps(to_geojson(plan, frame, mount), allow_nan=False))
    write_csv(plan, paths["csv"], frame)
    return paths
