"""Exports: read back with pymavlink, json, ElementTree and csv, and compared with the plan."""

from __future__ import annotations

import csv
import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from aerotraj.geo import LocalFrame
from aerotraj.lidar import preset
from aerotraj.plan.collection import plan_collection
from aerotraj.plan.export import MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_NAV_WAYPOINT, export_all, heading_deg
from aerotraj.plan.recon import plan_recon
from aerotraj.world.presets import building_preset

FRAME = LocalFrame(47.3769, 8.5417, 410.0)  # not the default origin, so the frame is really used


@pytest.fixture(scope="module")
def plan():
    return plan_collection(building_preset("gabled"), preset("ouster-os1-64"))


@pytest.fixture(scope="module")
def files(plan, tmp_path_factory):
    return export_all(plan, tmp_path_factory.mktemp("export"), FRAME)


def test_waypoints_file_loads_in_pymavlink_with_the_same_waypoints(plan, files):
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    n = loader.load(str(files["wpl"]))
    items = [loader.wp(i) for i in range(n)]
    home, rest = items[0], items[1:]
    lat, lon, alt = FRAME.to_wgs84(plan.origin[None])
    assert (home.x, home.y) == pytest.approx((lat[0], lon[0]), abs=1e-9) and home.z == pytest.approx(alt[0], abs=1e-6)
    wps = [w for w in rest if w.command == MAV_CMD_NAV_WAYPOINT]
    speeds = [w for w in rest if w.command == MAV_CMD_DO_CHANGE_SPEED]
    assert len(wps) == len(plan.waypoints) and len(speeds) == len(plan.tours)
    assert all(w.frame == 3 and w.param4 == pytest.approx(heading_deg(plan.yaw)) for w in wps)
    assert [w.seq for w in rest] == list(range(1, n))
    back = FRAME.to_enu(np.array([w.x for w in wps]), np.array([w.y for w in wps]), np.array([w.z for w in wps]) + plan.origin[2] + FRAME.alt0)
    # Relative altitudes above home; the horizontal position comes back to the millimetre.
    np.testing.assert_allclose(back[:, :2], plan.waypoints[:, :2], atol=1e-3)
    np.testing.assert_allclose([w.z for w in wps], plan.waypoints[:, 2] - plan.origin[2], atol=1e-6)
    assert speeds[0].param2 == plan.tours[0].speed


def test_qgc_plan_json_has_the_fields_qgroundcontrol_reads(plan, files):
    d = json.loads(files["qgc"].read_text())
    assert d["fileType"] == "Plan" and d["version"] == 1
    m = d["mission"]
    assert m["version"] == 2 and len(m["plannedHomePosition"]) == 3
    assert d["geoFence"]["version"] == 2 and d["rallyPoints"]["version"] == 2
    items = m["items"]
    assert all(i["type"] == "SimpleItem" and len(i["params"]) == 7 for i in items)
    wps = [i for i in items if i["command"] == 16]
    assert len(wps) == len(plan.waypoints) and all(i["frame"] == 3 for i in wps)
    assert len({i["params"][3] for i in wps}) == 1  # fixed yaw
    assert [i["doJumpId"] for i in items] == list(range(1, len(items) + 1))
    assert sum(i["command"] == 178 for i in items) == len(plan.tours)
    assert wps[5]["params"][6] == pytest.approx(plan.waypoints[5, 2] - plan.origin[2])


def test_geojson_kml_csv_carry_every_waypoint(plan, files):
    g = json.loads(files["geojson"].read_text())
    line = g["features"][0]
    assert line["geometry"]["type"] == "LineString" and len(line["geometry"]["coordinates"]) == len(plan.waypoints)
    assert line["properties"]["length_m"] == pytest.approx(plan.length)
    assert {f["properties"]["name"] for f in g["features"]} >= {"plan", "sides", "roof", "home"}
    root = ET.parse(files["kml"]).getroot()
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    coords = [c.text.split() for c in root.iterfind(".//k:LineString/k:coordinates", ns)]
    assert sum(len(c) for c in coords) == sum(t.last - t.first + 1 for t in plan.tours)
    rows = list(csv.DictReader(files["csv"].open()))
    assert len(rows) == len(plan.waypoints)
    np.testing.assert_allclose([[float(r[k]) for k in "xyz"] for r in rows], plan.waypoints, atol=1e-4)
    assert {r["orientation"] for r in rows[1:]} <= {"parallel", "perpendicular", "transit"}


def test_recon_plan_exports_too(tmp_path):
    b = building_preset("small-rect")
    p = plan_recon([b], preset("ouster-os1-64"), nominal_roof_height=b.top)
    files = export_all(p, tmp_path, FRAME)
    d = json.loads(files["qgc"].read_text())
    speeds = [i["params"][1] for i in d["mission"]["items"] if i["command"] == 178]
    assert speeds == [4.0]


# QGroundControl's plan file format, written from its documentation (docs.qgroundcontrol.com,
# qgc-dev-guide/file_formats/plan.md) and the checks its loader makes (MissionController::
# _loadJsonMissionFileV2, MissionItem::load, SimpleMissionItem::load): required keys and types,
# fileType "Plan", file version 1, mission version 2, 7 params per SimpleItem (params 1-4 a number
# or null: QGC writes NaN as null), a boolean autoContinue, doJumpId numbered from 1, the altitude
# trio (AltitudeMode, Altitude, AMSLAltAboveTerrain) all or none, required geoFence and rallyPoints.
_NUM_OR_NULL = {"type": ["number", "null"]}
QGC_PLAN_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "type": "object",
    "required": ["fileType", "version", "groundStation", "mission", "geoFence", "rallyPoints"],
    "properties": {
        "fileType": {"const": "Plan"},
        "version": {"const": 1},
        "groundStation": {"type": "string", "minLength": 1},
        "mission": {
            "type": "object",
            "required": ["version", "firmwareType", "vehicleType", "globalPlanAltitudeMode", "cruiseSpeed", "hoverSpeed",
                         "items", "plannedHomePosition"],
            "properties": {
                "version": {"const": 2},
                "firmwareType": {"type": "integer", "minimum": 0, "maximum": 20},  # MAV_AUTOPILOT
                "vehicleType": {"type": "integer", "minimum": 0, "maximum": 43},  # MAV_TYPE
                "globalPlanAltitudeMode": {"type": "integer", "minimum": 0, "maximum": 5},
                "cruiseSpeed": {"type": "number", "exclusiveMinimum": 0},
                "hoverSpeed": {"type": "number", "exclusiveMinimum": 0},
                "plannedHomePosition": {"type": "array", "prefixItems": [{"type": "number", "minimum": -90, "maximum": 90},
                                                                         {"type": "number", "minimum": -180, "maximum": 180},
                                                                         {"type": "number"}], "minItems": 3, "maxItems": 3},
                "items": {"type": "array", "minItems": 1, "items": {"$ref": "#/$defs/simpleItem"}},
            },
        },
        "geoFence": {
            "type": "object", "required": ["version", "circles", "polygons"],
            "properties": {"version": {"const": 2}, "circles": {"type": "array"}, "polygons": {"type": "array"}},
        },
        "rallyPoints": {
            "type": "object", "required": ["version", "points"],
            "properties": {"version": {"enum": [2, 3]}, "points": {"type": "array"}},
        },
    },
    "$defs": {
        "simpleItem": {
            "type": "object",
            "required": ["type", "command", "frame", "params", "autoContinue", "doJumpId"],
            "properties": {
                "type": {"const": "SimpleItem"},
                "command": {"type": "integer", "minimum": 0, "maximum": 65535},  # MAV_CMD
                "frame": {"type": "integer", "minimum": 0, "maximum": 21},  # MAV_FRAME
                "params": {"type": "array", "minItems": 7, "maxItems": 7,
                           "prefixItems": [_NUM_OR_NULL] * 4 + [{"type": "number"}] * 3},
                "autoContinue": {"type": "boolean"},
                "doJumpId": {"type": "integer", "minimum": 1},
                "AltitudeMode": {"type": "integer", "minimum": 0, "maximum": 5},
                "Altitude": {"type": "number"},
                "AMSLAltAboveTerrain": _NUM_OR_NULL,
            },
            "dependentRequired": {k: ["AltitudeMode", "Altitude", "AMSLAltAboveTerrain"] for k in ("AltitudeMode", "Altitude", "AMSLAltAboveTerrain")},
        },
    },
}
# QGC's AltMode for each MAV_FRAME a NAV item may use: relative (3) -> 1, absolute (0) -> 2, terrain (10) -> 4.
_ALTITUDE_MODE_OF_FRAME = {3: 1, 0: 2, 10: 4}


def qgc_plan_problems(d: dict) -> list[str]:
    """Everything in a .plan dict that breaks QGC's published format (empty: it conforms)."""
    jsonschema = pytest.importorskip("jsonschema")
    validator = jsonschema.Draft202012Validator(QGC_PLAN_SCHEMA)
    problems = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in validator.iter_errors(d)]
    if problems:
        return problems
    items = d["mission"]["items"]
    if [i["doJumpId"] for i in items] != list(range(1, len(items) + 1)):
        problems.append("doJumpId must number the items 1, 2, ... (QGC auto-numbers them so)")
    for k, i in enumerate(items):
        if i["command"] == MAV_CMD_NAV_WAYPOINT:
            lat, lon, alt = i["params"][4:7]
            if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (lat, lon) == (0, 0):
                problems.append(f"item {k}: waypoint at {lat}, {lon}")
            if "Altitude" not in i or i["Altitude"] != alt or _ALTITUDE_MODE_OF_FRAME.get(i["frame"]) != i["AltitudeMode"]:
                problems.append(f"item {k}: Altitude/AltitudeMode do not match params[6] / frame {i['frame']}")
    home = d["mission"]["plannedHomePosition"]
    if d["mission"]["globalPlanAltitudeMode"] == 1 and not all(i.get("AltitudeMode", 1) == 1 for i in items):
        problems.append("global altitude mode relative, but an item says otherwise")
    if home[:2] == [0, 0]:
        problems.append("plannedHomePosition at 0, 0")
    return problems


def test_qgc_plan_passes_qgroundcontrols_format(plan, files, tmp_path):
    d = json.loads(files["qgc"].read_text())
    assert qgc_plan_problems(d) == []
    # The rules bite: each of these breaks QGC's loader or the documented format.
    import copy

    def broken(change):
        bad = copy.deepcopy(d)
        change(bad)
        return qgc_plan_problems(bad)

    assert broken(lambda b: b.update(fileType="plan"))
    assert broken(lambda b: b["mission"].update(version=1))
    assert broken(lambda b: b["mission"].pop("globalPlanAltitudeMode"))
    assert broken(lambda b: b.pop("rallyPoints"))
    assert broken(lambda b: b["mission"]["items"][0]["params"].pop())
    assert broken(lambda b: b["mission"]["items"][1].update(autoContinue=1))
    assert broken(lambda b: b["mission"]["items"][0].pop("AMSLAltAboveTerrain"))
    assert broken(lambda b: b["mission"]["items"][2].update(doJumpId=7))
    assert broken(lambda b: b["mission"]["items"][0].update(Altitude=b["mission"]["items"][0]["Altitude"] + 1))
    assert broken(lambda b: b["mission"].update(items=[]))
    # The recon plan's file conforms too, and so does every mount command's.
    from aerotraj.plan.export import to_qgc_plan
    from aerotraj.plan.mount import MOUNT_KINDS, MountConfig

    for kind in MOUNT_KINDS:
        assert qgc_plan_problems(to_qgc_plan(plan, FRAME, MountConfig(kind))) == [], kind

    b = building_preset("small-rect")
    assert qgc_plan_problems(to_qgc_plan(plan_recon([b], preset("ouster-os1-64"), nominal_roof_height=b.top), FRAME)) == []
