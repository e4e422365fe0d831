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
    coords = [c.text.split() for c in root.iterfind(".//k:coordinates", ns)]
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
