"""Mount changes at the tour boundaries: the gimbal angles, the mission items of each `--mount`, and
the exports carried through real MAVLink tools: MAVSDK's QGroundControl and Mission Planner
importers, its mission_raw client uploading to its mission_raw_server over UDP loopback (the MAVLink
mission protocol: MISSION_COUNT, MISSION_REQUEST_INT, MISSION_ITEM_INT, MISSION_ACK), and
pymavlink's mavwp reading the .waypoints file."""

from __future__ import annotations

import json
import math
import queue
import socket
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from typer.testing import CliRunner

from aerotraj.cli import app
from aerotraj.errors import InputError
from aerotraj.geo import LocalFrame
from aerotraj.lidar import preset
from aerotraj.plan.collection import plan_collection
from aerotraj.plan.export import export_all, mission_items
from aerotraj.plan.flightplan import SubTour
from aerotraj.plan.mount import MOUNT_KINDS, MountConfig, mount_angles, mount_command
from aerotraj.world.presets import building_preset

FRAME = LocalFrame(47.3769, 8.5417, 410.0)
NAN = math.nan


@pytest.fixture(scope="module")
def plan():
    return plan_collection(building_preset("gabled"), preset("ouster-os1-64"))


def _gimbal_frd(a) -> np.ndarray:
    """Body (forward, right, down) <- gimbal for MAVLink angles: yaw about down (right positive),
    then pitch about right (up positive), then roll about forward (right side down positive)."""
    y, p, r = np.radians([a.yaw, a.pitch, a.roll])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    return rz @ ry @ rx


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.4])
def test_gimbal_angles_rebuild_the_tours_mount(yaw):
    # The LiDAR in the gimbal: azimuth zero along the pointing axis, spin axis along the gimbal's up.
    sensor_in_gimbal = np.diag([1.0, -1.0, -1.0])  # sensor (x, y left, z up) in the gimbal's FRD
    frd_of_flu = np.diag([1.0, -1.0, -1.0])
    c, s = np.cos(yaw), np.sin(yaw)
    body_of_world = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]])
    tours = [SubTour("sides", "sides", 0, 1), SubTour("roof", "roof", 0, 1, (np.cos(1.1), np.sin(1.1), 0.0), (0.0, 0.0, -1.0)),
             SubTour("tilted", "sides", 0, 1, (0.0, np.sin(0.5), np.cos(0.5)), (1.0, 0.0, 0.0))]
    for t in tours:
        want = frd_of_flu @ body_of_world @ t.rotation()
        np.testing.assert_allclose(_gimbal_frd(mount_angles(t, yaw)) @ sensor_in_gimbal, want, atol=1e-9, err_msg=t.name)


def test_the_sides_mount_is_neutral_and_the_roofs_points_down(plan):
    sides, roof = (mount_angles(t, plan.yaw) for t in plan.tours)
    assert (sides.pitch, sides.roll, sides.yaw) == (0.0, 0.0, 0.0)
    # gabled's ridge runs east-west: the roof's spin axis points north, the body's left at yaw 0 (east).
    assert plan.yaw == 0.0 and (roof.pitch, roof.roll, roof.yaw) == (-90.0, 0.0, -90.0)


# Per --mount: the command and its seven parameters for gabled's sides and roof tours.
EXPECTED = {
    "gimbal-manager": (1000, [0, 0, NAN, NAN, 32, 0, 0], [-90, -90, NAN, NAN, 32, 0, 0]),
    "mount-control": (205, [0, 0, 0, 0, 0, 0, 2], [-90, 0, -90, 0, 0, 0, 2]),
    "servo": (183, [10, 1000, 0, 0, 0, 0, 0], [10, 2000, 0, 0, 0, 0, 0]),
    "manual": (193, [0] * 7, [0] * 7),
}


def _config(kind: str) -> MountConfig:
    return MountConfig(kind, hover_s=3.5, servo_channel=10, servo_pwm_vertical=1000, servo_pwm_horizontal=2000)


@pytest.mark.parametrize("kind", MOUNT_KINDS)
def test_each_tour_starts_with_its_mount_a_hover_and_its_speed(plan, kind):
    items = mission_items(plan, FRAME, _config(kind))
    wps = [k for k, it in enumerate(items) if it["command"] == 16]
    assert len(wps) == len(plan.waypoints) and len(items) == len(plan.waypoints) + 3 * len(plan.tours)
    command, *params = EXPECTED[kind]
    for t, want in zip(plan.tours, params):
        at = items[wps[t.first]]
        mount, hover, speed = items[wps[t.first] + 1 : wps[t.first] + 4]
        assert (mount["command"], mount["frame"]) == (command, 2)
        np.testing.assert_array_equal(mount["params"], want)
        # Hover where the tour starts, at the plan's fixed heading, while the mount turns.
        assert (hover["command"], hover["frame"], hover["params"][0]) == (19, 3, 3.5)
        assert hover["params"][3:] == at["params"][3:]
        assert speed["command"] == 178 and speed["params"][1] == t.speed
    assert len({it["params"][3] for it in items if it["command"] in (16, 19)}) == 1  # the yaw stays fixed


def test_mounts_a_command_cannot_set_are_refused():
    tilted = SubTour("tilted", "sides", 0, 1, (0.0, np.sin(0.5), np.cos(0.5)), (1.0, 0.0, 0.0))  # needs roll
    with pytest.raises(InputError) as e:
        mount_command(tilted, 0.0, MountConfig("gimbal-manager"))
    assert e.value.field == "tours[tilted]" and "mount-control" in e.value.limit
    assert mount_command(tilted, 0.0, MountConfig("mount-control"))["params"][1] == pytest.approx(-math.degrees(0.5))
    half = SubTour("half", "roof", 0, 1, (0.0, np.sin(0.5), np.cos(0.5)), (0.0, np.cos(0.5), -np.sin(0.5)))  # pitch -28.6°
    with pytest.raises(InputError, match="two positions"):
        mount_command(half, 0.0, MountConfig("servo"))
    for bad, field in [({"kind": "gimbal"}, "mount"), ({"hover_s": 0}, "hover_s"), ({"servo_channel": 0}, "servo_channel"),
                       ({"servo_pwm_horizontal": 3000}, "servo_pwm_horizontal")]:
        with pytest.raises(InputError) as e:
            MountConfig(**bad)
        assert e.value.field == field


def _as_mission_item_int(seq: int, it: dict) -> tuple:
    """What MISSION_ITEM_INT carries for one of our items: float32 params, int x/y (degE7 where global)."""
    p = it["params"]
    xy = (round(p[4] * 1e7), round(p[5] * 1e7)) if it["frame"] == 3 else (int(p[4]), int(p[5]))
    return (seq, it["frame"], it["command"], 1, *np.float32(p[:4]).tolist(), *xy, float(np.float32(p[6])))


def _received(items) -> list[tuple]:
    return [(i.seq, i.frame, i.command, i.autocontinue, i.param1, i.param2, i.param3, i.param4, i.x, i.y, i.z) for i in items]


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def mavlink_pair():
    """A MAVSDK autopilot with mission_raw_server and a MAVSDK ground station on UDP loopback:
    (the ground station's mission_raw, a queue of the missions the autopilot receives)."""
    from mavsdk import ComponentType, Configuration, ConnectionResult, Mavsdk
    from mavsdk.plugins.mission_raw import MissionRaw
    from mavsdk.plugins.mission_raw_server import MissionRawServer

    port = _free_udp_port()
    vehicle = Mavsdk(Configuration.create_with_component_type(ComponentType.AUTOPILOT))
    gcs = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert vehicle.add_any_connection(f"udpin://127.0.0.1:{port}") == ConnectionResult.SUCCESS
        server = MissionRawServer(vehicle.server_component())
        received = queue.Queue()
        server.subscribe_incoming_mission(lambda result, mission, _: received.put((result, mission.mission_items)))
        assert gcs.add_any_connection(f"udpout://127.0.0.1:{port}") == ConnectionResult.SUCCESS
        system = gcs.first_autopilot(10.0)
        assert system is not None, "the ground station found no autopilot on loopback"
        yield MissionRaw(system), received
    finally:
        gcs.destroy()
        vehicle.destroy()


def test_plan_imports_in_mavsdk_and_uploads_over_the_mavlink_mission_protocol(plan, tmp_path, mavlink_pair):
    from mavsdk.plugins.mission_raw_server import MissionRawServerResult

    client, received = mavlink_pair
    for kind in MOUNT_KINDS:
        files = export_all(plan, tmp_path / kind, FRAME, mount=_config(kind))
        want = [_as_mission_item_int(k, it) for k, it in enumerate(mission_items(plan, FRAME, _config(kind)))]
        imported = client.import_qgroundcontrol_mission(str(files["qgc"])).mission_items
        np.testing.assert_array_equal(_received(imported), want, err_msg=f"{kind}: QGC import")
        # Mission Planner's importer reads the .waypoints file; its line 0 is home, the items follow.
        wpl = client.import_mission_planner_mission(str(files["wpl"])).mission_items
        np.testing.assert_array_equal([(r[0] - 1, *r[1:]) for r in _received(wpl[1:])], want, err_msg=f"{kind}: WPL import")
        client.upload_mission(imported)
        result, got = received.get(timeout=10)
        assert result == MissionRawServerResult.SUCCESS
        np.testing.assert_array_equal(_received(got), want, err_msg=f"{kind}: received by the autopilot")


def test_waypoints_file_reads_back_in_mavwp_with_every_item(plan, tmp_path):
    from pymavlink import mavwp

    cfg = _config("gimbal-manager")
    loader = mavwp.MAVWPLoader()
    n = loader.load(str(export_all(plan, tmp_path, FRAME, mount=cfg)["wpl"]))
    back = [loader.wp(i) for i in range(1, n)]
    items = mission_items(plan, FRAME, cfg)
    assert [(w.seq, w.command, w.frame) for w in back] == [(k, it["command"], it["frame"]) for k, it in enumerate(items, start=1)]
    np.testing.assert_array_equal([[w.param1, w.param2, w.param3, w.param4, w.x, w.y, w.z] for w in back], [it["params"] for it in items])


def test_geojson_and_kml_carry_the_mount_changes(plan, tmp_path):
    files = export_all(plan, tmp_path, FRAME, mount=_config("mount-control"))
    lat, lon, _ = FRAME.to_wgs84(plan.waypoints)
    marks = [f for f in json.loads(files["geojson"].read_text())["features"] if f["properties"]["name"].startswith("mount")]
    assert [f["properties"]["tour"] for f in marks] == [t.name for t in plan.tours]
    for f, t in zip(marks, plan.tours):
        assert f["geometry"]["type"] == "Point"
        assert f["geometry"]["coordinates"][:2] == pytest.approx([lon[t.first], lat[t.first]], abs=1e-12)
        assert f["properties"]["command"] == "MAV_CMD_DO_MOUNT_CONTROL" and f["properties"]["hover_s"] == 3.5
    assert [f["properties"]["params"] for f in marks] == [[float(v) for v in p] for p in EXPECTED["mount-control"][1:]]
    gm = json.loads(export_all(plan, tmp_path / "gm", FRAME)["geojson"].read_text())  # NaN rates as null: JSON has no NaN
    assert [f["properties"]["params"][2:4] for f in gm["features"] if f["properties"]["name"] == "mount: roof"] == [[None, None]]
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    points = [p for p in ET.parse(files["kml"]).getroot().iterfind(".//k:Placemark", ns) if p.find("k:Point", ns) is not None]
    assert [p.findtext("k:name", namespaces=ns) for p in points] == ["mount: sides", "mount: roof"]
    assert "MAV_CMD_DO_MOUNT_CONTROL" in points[1].findtext("k:description", namespaces=ns)


def test_cli_mount_options_reach_the_exports(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["plan", "--building", "small-rect", "--mount", "servo", "--servo-channel", "11",
                                 "--servo-pwm-horizontal", "1750", "--hover", "2.5", "--out", str(out)])
    assert r.exit_code == 0, r.output
    items = json.loads((out / "plan.plan").read_text())["mission"]["items"]
    assert [i["params"][:2] for i in items if i["command"] == 183] == [[11.0, 1100.0], [11.0, 1750.0]]
    assert {i["params"][0] for i in items if i["command"] == 19} == {2.5}
    assert json.loads((out / "config.json").read_text())["mount"]["kind"] == "servo"
    r = CliRunner().invoke(app, ["plan", "--building", "small-rect", "--mount", "gimbal", "--out", str(tmp_path / "bad")])
    assert r.exit_code == 2 and "error: mount" in r.output and "gimbal-manager" in r.output
