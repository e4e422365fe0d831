"""`aerotraj process BAG`: a simulated flight exported as a ROS 2 bag gives the model the in-memory
cloud pipeline builds from the same flight; bags without GPS, cut short, damaged or with clouds it
cannot use say so and process what they can, with no traceback."""

import json

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from aerotraj.cli import app
from aerotraj.ingest import write_bag

LIDAR = "ouster-os1-64"


def _cli(args):
    return CliRunner().invoke(app, args, env={"COLUMNS": "200"})


def _words(text):
    return " ".join(text.split())


@pytest.fixture(scope="module")
def flight():
    """11 frames (1 s) of an OS1-64 flight around small-rect."""
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    return list(fly(world, standin_plan(world), preset(LIDAR), config=SimConfig(duration=1.0)).frames())


def _in_memory(frames, out):
    """The cloud pipeline fed directly, as the mission's drone side feeds the service, less the
    take-off state (a bag has none)."""
    from dataclasses import replace

    from aerotraj.cloud.pipeline import ReconstructionPipeline
    from aerotraj.cloud.protocol import frame_message
    from aerotraj.compress.codec import encode

    g = frames[0].gps
    pipeline = ReconstructionPipeline(out, {"origin": [g.lat, g.lon, g.alt], "density": 7.5, "recalibrate": False, "positioning": "slam"})
    for f in frames:
        f = replace(f, take_off=None)
        pipeline.process(frame_message(f, encode(f, "high"), 1.0, 0.0, 0.0))
    return pipeline.finish()


def test_ros2_bag_gives_the_in_memory_model(flight, tmp_path):
    from rerun.chunk import RrdReader

    from aerotraj.model.io import read_laz

    ref = _in_memory(flight, tmp_path)
    bag = write_bag(tmp_path / "flight_mcap", flight, lidar_topic="/ouster/points")
    out = tmp_path / "run"
    res = _cli(["process", str(bag), "--out", str(out), "--lidar", LIDAR, "--rerun", str(tmp_path / "view.rrd")])
    assert res.exit_code == 0, res.output
    model, want = np.load(out / "model_xyz.npy"), np.load(ref["model_xyz"])
    assert len(model) > 50_000 and np.array_equal(model, want)
    np.testing.assert_array_equal(np.load(out / "slam_trajectory.npy"), np.load(ref["trajectory"]))
    assert json.loads((out / "drift.json").read_text()) == json.loads(open(ref["drift"]).read())
    summary = json.loads((out / "process.json").read_text())
    assert summary["frames"] == len(flight) and summary["skipped"] == 0 and summary["problems"] == []
    assert summary["points"] == len(model) and summary["events"] == []
    # model.laz: the origin's UTM zone (Los Angeles: 11N) in the header, and the ENU model back.
    laz, frame, crs = read_laz(out / "model.laz")
    assert crs.to_epsg() == 32611
    np.testing.assert_allclose(laz.xyz, model, atol=2e-3)  # 1 mm LAS scale
    assert np.allclose([frame.lat0, frame.lon0, frame.alt0], summary["mission"]["origin"])
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape == (len(flight), 8) and np.allclose(tum[:, 0], [f.t for f in flight])
    assert (out / "model_top.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The Rerun recording holds every frame's pose, the fixes, the drift checks and the model.
    chunks = list(RrdReader(tmp_path / "view.rrd").stream())
    entities = {c.entity_path for c in chunks}
    assert {"/world/drone", "/world/drone/lidar", "/world/gps", "/world/model", "/drift/segment_rmse", "/world/drift_segments"} <= entities
    moves = [row for c in chunks if c.entity_path == "/world/drone" for row in c.to_record_batch().column("Transform3D:translation").to_pylist()]
    traj = np.load(out / "slam_trajectory.npy")
    np.testing.assert_allclose(np.array(moves).reshape(-1, 3), traj[:, 2:].reshape(-1, 3, 4)[:, :, 3])


def test_bag_without_gps(flight, tmp_path):
    bag = write_bag(tmp_path / "nogps.bag", flight[:6], gps_topic=None)
    # Nothing places the model on Earth: refused with what to give, never put at some default place.
    res = _cli(["process", str(bag), "--out", str(tmp_path / "run"), "--lidar", LIDAR])
    text = _words(res.output)
    assert res.exit_code == 2 and "Traceback" not in res.output, res.output
    assert text.startswith("error: origin = None") and "no valid GPS fix" in text and "--origin" in text
    # --origin anchors it.
    res = _cli(["process", str(bag), "--out", str(tmp_path / "run2"), "--lidar", LIDAR, "--origin", "47.37,8.54,400", "--copc"])
    summary = json.loads((tmp_path / "run2" / "process.json").read_text())
    assert res.exit_code == 0 and summary["mission"]["origin"] == [47.37, 8.54, 400.0]
    assert summary["frames"] == 6 and summary["drift_checks"] == 0 and summary["points"] > 10_000
    # --copc: the model also as COPC, the CRS of model.laz (Zurich: UTM 32N) and every point.
    with laspy.CopcReader.open(summary["files"]["model_copc"]) as r:
        assert r.header.parse_crs().to_epsg() == 32632 and len(r.query()) == summary["points"]
    res = _cli(["process", str(bag), "--out", str(tmp_path / "run3"), "--origin", "47.37,east"])
    assert res.exit_code == 2 and res.output.startswith("error: origin = '47.37,east'")


def test_cut_short_and_damaged_bags(flight, tmp_path):
    # A ROS 1 bag cut short (recorder killed): the frames before the cut are processed.
    bag = write_bag(tmp_path / "cut.bag", flight)
    bag.write_bytes(bag.read_bytes()[: int(bag.stat().st_size * 0.6)])
    res = _cli(["process", str(bag), "--out", str(tmp_path / "run"), "--lidar", LIDAR])
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    assert "cut short" in _words(res.output)
    summary = json.loads((tmp_path / "run" / "process.json").read_text())
    assert 3 <= summary["frames"] < len(flight) and any("cut short" in p for p in summary["problems"])
    # A ROS 2 mcap file cut short: read linearly up to the damage.
    folder = write_bag(tmp_path / "cut_mcap", flight[:4])
    mcap = next(folder.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: int(mcap.stat().st_size * 0.6)])
    res = _cli(["process", str(mcap), "--out", str(tmp_path / "run2"), "--lidar", LIDAR])
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    assert "reading it linearly up to the damage" in _words(res.output)
    assert 1 <= json.loads((tmp_path / "run2" / "process.json").read_text())["frames"] < 4
    # Not a bag at all: one line, exit code 2, no run folder.
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(1).bytes(5000))
    res = _cli(["process", str(junk), "--out", str(tmp_path / "run3")])
    assert res.exit_code == 2 and res.output.startswith("error: bag =") and len(res.output.strip().splitlines()) == 1
    assert "Traceback" not in res.output and not (tmp_path / "run3").exists()


def test_unknown_point_fields(tmp_path):
    """Clouds with an unknown extra field are processed (the field named); clouds without z cannot be."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    PF = T["sensor_msgs/msg/PointField"]
    rng = np.random.default_rng(0)
    # A box room seen from inside, enough structure for the odometry.
    pts = rng.uniform(-1, 1, (4000, 3)) * [20, 15, 5]
    face = rng.integers(0, 3, len(pts))
    pts[np.arange(len(pts)), face] = np.sign(pts[np.arange(len(pts)), face]) * np.array([20, 15, 5])[face]
    pts = pts.astype(np.float32)
    path = tmp_path / "odd"
    with Writer(path, version=9) as w:
        conn = {n: w.add_connection(n, "sensor_msgs/msg/PointCloud2", typestore=store) for n in ("/xy", "/xyzc")}
        for k in range(4):
            hdr = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](1000 + k, 0), "lidar")
            rec = np.column_stack([pts, np.full(len(pts), 7.0, np.float32)])
            xyzc = T["sensor_msgs/msg/PointCloud2"](hdr, 1, len(pts), [PF(c, 4 * i, 7, 1) for i, c in enumerate(["x", "y", "z", "curvature"])],
                                                    False, 16, 16 * len(pts), np.frombuffer(rec.tobytes(), np.uint8), True)
            xy = T["sensor_msgs/msg/PointCloud2"](hdr, 1, len(pts), [PF("x", 0, 7, 1), PF("y", 4, 7, 1)], False, 8, 8 * len(pts),
                                                  np.frombuffer(np.ascontiguousarray(pts[:, :2]).tobytes(), np.uint8), True)
            w.write(conn["/xyzc"], (1000 + k) * 10**9, store.serialize_cdr(xyzc, "sensor_msgs/msg/PointCloud2"))
            w.write(conn["/xy"], (1000 + k) * 10**9 + 1, store.serialize_cdr(xy, "sensor_msgs/msg/PointCloud2"))
    res = _cli(["process", str(path), "--out", str(tmp_path / "run"), "--lidar-topic", "/xyzc", "--origin", "47.37,8.54,400"])
    text = _words(res.output)
    assert res.exit_code == 0 and "Traceback" not in res.output, res.output
    assert "fields not used: curvature" in text and "'lidar' is no preset" in text
    assert text.count("no per-point time field") == 1 and "taken as instantaneous" in text  # said once, processed anyway
    assert json.loads((tmp_path / "run" / "process.json").read_text())["frames"] == 4
    res = _cli(["process", str(path), "--out", str(tmp_path / "run2"), "--lidar-topic", "/xy", "--origin", "47.37,8.54,400"])
    assert res.exit_code == 2 and res.output.startswith("error: bag =") and "no z field" in res.output
    assert "Traceback" not in res.output
    res = _cli(["process", str(path), "--out", str(tmp_path / "run3"), "--profile", "huge"])
    assert res.exit_code == 2 and "error: profile = 'huge'" in res.output


@pytest.mark.slow
def test_drift_detected_offline(tmp_path):
    """A 9 s flight whose GPS walks off east from 4 s on (what SLAM drift looks like against GPS):
    `process` flags excessive drift, leaves the drifted frames out of the model, and shows the
    segments in the Rerun recording."""
    from dataclasses import replace

    from rerun.chunk import RrdReader

    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    sim = fly(world, standin_plan(world, speed=3.0), preset(LIDAR), config=SimConfig(duration=9.0))
    frames, prev = [], None
    for k in range(0, len(sim), 2):  # 5 Hz, each frame with every IMU sample since the previous one
        f = sim.simulate(k)[0]
        if prev is not None:
            t = sim.imu[:, 0]
            f.imu = sim.imu[np.searchsorted(t, prev, side="right"):np.searchsorted(t, f.t, side="right")]
        frames.append(f)
        prev = f.t
    m_per_deg = 111_320 * np.cos(np.radians(frames[0].gps.lat))
    moved = {}
    for f in frames:
        g = f.gps
        moved.setdefault(id(g), replace(g, lon=g.lon + 10.0 * max(g.t - 4.0, 0.0) / m_per_deg))
        f.gps = moved[id(g)]
    bag = write_bag(tmp_path / "drift.bag", frames)
    res = _cli(["process", str(bag), "--out", str(tmp_path / "run"), "--lidar", LIDAR, "--rerun", str(tmp_path / "v.rrd")])
    assert res.exit_code == 0, res.output
    assert "1 excessive" in _words(res.output)
    s = json.loads((tmp_path / "run" / "process.json").read_text())
    (event,) = [e for e in s["events"] if e["event"] == "excessive_drift"]
    assert event["rmse"] > 6.0 and event["frames_dropped"] > 0 and s["max_segment_rmse_m"] > 6.0
    chunks = list(RrdReader(tmp_path / "v.rrd").stream())
    colours = [row for c in chunks if c.entity_path == "/world/drift_segments"
               for row in c.to_record_batch().column("LineStrips3D:colors").to_pylist() if row]
    assert colours and all(row == [0xDC3232FF] for row in colours)  # the one segment, red (beyond the threshold) from its first verdict
