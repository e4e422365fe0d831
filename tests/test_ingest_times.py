"""Per-point times through ingest: every driver layout written and read back with its times (absolute
ones as offsets from the stamp), a simulated Ouster-layout flight's `t` bit-exact from `aerotraj
simulate` through the reader `aerotraj process` uses, clouds without times warned about once, and
nonsense times refused with the field named."""

import json
import logging

import numpy as np
import pytest
from typer.testing import CliRunner

from aerotraj.cli import app
from aerotraj.errors import InputError
from aerotraj.frame import Frame, GpsFix
from aerotraj.ingest import Problems, inspect_bag, read_bag, write_bag
from aerotraj.ingest.layouts import LAYOUTS, TIME_FIELDS, decode_cloud

T0 = 1_700_000_000.0
BEAMS, COLUMNS, SWEEP = 16, 256, 0.1


def _cli(args):
    return CliRunner().invoke(app, args, env={"COLUMNS": "200"})


def _words(text):
    return " ".join(text.split())


def _frames(n=4, stamp="start", seed=0):
    """Organised sweeps of a spinning sensor: each column fires at its own whole-ns time, stamped at
    the sweep's start (times in [0, 0.1)) or end (times <= 0); IMU at 200 Hz, each frame holding the
    samples after the previous sweep's last point up to its own (the convention the readers keep)."""
    rng = np.random.default_rng(seed)
    e = np.linspace(-0.3, 0.3, BEAMS)[:, None]
    a = (np.arange(COLUMNS) * 2 * np.pi / COLUMNS)[None, :]
    rays = np.stack(np.broadcast_arrays(np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)), -1).reshape(-1, 3)
    col_ns = np.round(np.arange(COLUMNS) * (SWEEP * 1e9 / COLUMNS))
    if stamp == "end":
        col_ns -= col_ns.max()
    imu_t = T0 - 0.2 + np.arange(int((n + 2) * SWEEP * 200)) / 200.0
    imu = np.column_stack([imu_t, rng.normal(size=(len(imu_t), 6))])
    frames, prev_end = [], -np.inf
    for k in range(n):
        t = T0 + SWEEP * k
        keep = np.flatnonzero(rng.random(len(rays)) > 0.2)
        column = (keep % COLUMNS).astype(np.uint16)
        pt = col_ns[column] / 1e9
        end = t + pt.max()
        frames.append(Frame(
            seq=k, t=t, points=(rays[keep] * rng.uniform(2, 60, (len(keep), 1))).astype(np.float32),
            ring=(keep // COLUMNS).astype(np.uint16), column=column, intensity=rng.uniform(0, 200, len(keep)).astype(np.float32),
            gps=GpsFix(t - 0.02, 48.137, 11.575, 520.0), imu=imu[(imu_t > prev_end) & (imu_t <= end)], point_time=pt,
        ))
        prev_end = end
    return frames


def _raw_clouds(path):
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as r:
        conns = [c for c in r.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        return [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)]


# (layout, stamped at, what the driver writes for a point at `rel` s after a stamp of `stamp_ns`,
#  how exactly the reader gives `rel` back)
DRIVERS = {
    "ouster": ("start", "t", lambda rel, ns: np.rint(rel * 1e9), 0.0),
    "velodyne": ("end", "time", lambda rel, ns: rel.astype(np.float32), 0.0),  # float32 s: exact to its rounding
    "hesai": ("start", "timestamp", lambda rel, ns: ns / 1e9 + rel, 1e-6),  # absolute epoch s: float64 holds ~0.2 us
    "robosense": ("end", "timestamp", lambda rel, ns: ns / 1e9 + rel, 1e-6),
    "livox": ("start", "timestamp", lambda rel, ns: ns + np.rint(rel * 1e9), 256e-9),  # absolute ns: 256 ns steps
    "livox-custom": ("start", "offset_time", lambda rel, ns: np.rint(rel * 1e9), 0.0),
}


@pytest.mark.parametrize("layout", list(DRIVERS))
def test_each_layout_writes_and_reads_back_its_times(tmp_path, layout):
    stamp, field, written, atol = DRIVERS[layout]
    src = _frames(stamp=stamp)
    path = write_bag(tmp_path / "flight_mcap", src, layout=layout)
    msg = _raw_clouds(path)[1]
    lay = LAYOUTS[layout]
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == list(lay.fields) and msg.point_step == lay.point_step
    # The bytes hold the time as the driver writes it (absolute ones from the message's own stamp).
    cloud = decode_cloud(msg)
    stamp_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    f = cloud.fields
    valid = np.flatnonzero(np.isfinite(f["x"]) & ((f["x"] != 0) | (f["y"] != 0) | (f["z"] != 0)))
    np.testing.assert_allclose(f[field][valid], written(src[1].point_time, stamp_ns), rtol=0, atol=atol * (1e9 if layout == "livox" else 1))
    problems = Problems()
    back = list(read_bag(path, problems=problems))
    assert len(back) == len(src) and not any("time" in p for p in problems)
    for a, b in zip(src, back):
        assert np.array_equal(a.points, b.points) and b.point_time.dtype == np.float64
        want = a.point_time.astype(np.float32).astype(np.float64) if layout == "velodyne" else a.point_time
        if atol:
            np.testing.assert_allclose(b.point_time, want, rtol=0, atol=atol)
        else:
            assert np.array_equal(b.point_time, want)
        # After the previous sweep's last point, up to this sweep's last (epoch stamps: ns in the bag).
        assert a.imu.shape == b.imu.shape and np.allclose(a.imu, b.imu, rtol=0, atol=1e-6)
    assert (back[1].point_time <= atol).all() if stamp == "end" else (back[1].point_time >= -atol).all()
    assert np.ptp(back[1].point_time) == pytest.approx(SWEEP * (COLUMNS - 1) / COLUMNS, abs=1e-6)
    info = inspect_bag(path)
    assert info.cloud["time"]["field"] == field and info.cloud["time"]["refused"] is None
    assert info.cloud["time"]["span_s"] == pytest.approx(np.ptp(src[0].point_time), abs=1e-6)
    out = _cli(["info", str(path)])
    assert out.exit_code == 0 and f"per-point time: field '{field}'" in _words(out.output), out.output
    assert "spanning 0.0996" in _words(out.output)


def test_simulated_ouster_t_is_bit_exact_from_simulate_to_the_process_reader(tmp_path):
    """`aerotraj simulate` records each point's column time as the Ouster driver's t (uint32 ns);
    the reader `aerotraj process` uses (bag_frames) and read_frames give the simulator's times back
    bit for bit, and each frame the IMU samples up to its sweep's last point."""
    from aerotraj.ingest.process import bag_frames
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.sim.recording import read_frames
    from aerotraj.world import scene_preset

    lidar = "ouster-os1-32@512x10"
    res = _cli(["simulate", "--out", str(tmp_path / "sim"), "--building", "small-rect", "--lidar", lidar, "--duration", "0.3"])
    assert res.exit_code == 0, res.output
    path = tmp_path / "sim" / "flight.mcap"
    world = scene_preset("small-rect")
    sim = fly(world, standin_plan(world), preset(lidar), seed=0, config=SimConfig(duration=0.3))
    ref = list(sim.frames())
    (msg, *_) = _raw_clouds(path)
    t_field = next(f for f in msg.fields if f.name == "t")
    assert t_field.datatype == 6  # UINT32
    raw = np.frombuffer(bytes(msg.data), np.dtype({"names": ["t"], "formats": ["<u4"], "offsets": [t_field.offset], "itemsize": msg.point_step}))
    assert np.array_equal(raw["t"], np.rint(ref[0].point_time * 1e9))
    problems = Problems()
    for back in (list(bag_frames(path, lidar=lidar, problems=problems)), list(read_frames(path))):
        assert len(back) == len(ref) == 4
        for k, (a, b) in enumerate(zip(ref, back)):
            assert a.point_time.dtype == b.point_time.dtype == np.float64 and np.array_equal(a.point_time, b.point_time)
            assert np.array_equal(a.points, b.points) and a.imu.shape == b.imu.shape
            assert np.allclose(a.imu, b.imu, rtol=0, atol=1e-12)
            if k < len(ref) - 1:  # the flight's IMU ends at its last stamp
                assert b.imu[-1, 0] <= sim.sweep_end(k) < b.imu[-1, 0] + 0.01 and b.imu[-1, 0] > a.t + 0.09
    assert not any("time" in p for p in problems)


def test_cloud_without_times_is_warned_about_once_and_read(tmp_path, caplog):
    src = _frames(n=5)
    for f in src:
        f.imu = f.imu[f.imu[:, 0] <= f.t]  # ... without times every point is at the stamp
    path = write_bag(tmp_path / "xyzi_mcap", src, layout="xyzi")
    with caplog.at_level(logging.WARNING, "aerotraj.ingest"):
        back = list(read_bag(path))
    warned = [r.getMessage() for r in caplog.records if "no per-point time field" in r.getMessage()]
    assert len(warned) == 1 and "taken as instantaneous" in warned[0] and all(tf.name in warned[0] for tf in TIME_FIELDS)
    assert len(back) == 5 and all(b.point_time is None and np.array_equal(a.points, b.points) for a, b in zip(src, back))
    assert all(a.imu.shape == b.imu.shape and np.allclose(a.imu, b.imu, rtol=0, atol=1e-6) for a, b in zip(src, back))
    info = inspect_bag(path)
    assert info.cloud["time"] is None and any(m.startswith("per-point time:") and "instantaneous" in m for m in info.missing)
    out = _cli(["info", str(path)])
    assert out.exit_code == 0 and "missing per-point time:" in _words(out.output)


def _bag(path, table, rec, stamp=(1000, 0)):
    """A rosbag2 folder with three clouds of the structured points `rec` under the field table
    [(name, offset, datatype)] on /points."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    T = store.types
    PF = T["sensor_msgs/msg/PointField"]
    with Writer(path, version=9) as w:
        conn = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=store)
        for k in range(3):
            hdr = T["std_msgs/msg/Header"](T["builtin_interfaces/msg/Time"](stamp[0] + k, stamp[1]), "lidar")
            msg = T["sensor_msgs/msg/PointCloud2"](hdr, 1, len(rec), [PF(n, o, d, 1) for n, o, d in table], False, rec.itemsize,
                                                   rec.nbytes, np.frombuffer(rec.tobytes(), np.uint8), True)
            w.write(conn, (stamp[0] + k) * 10**9, store.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    return path


NONSENSE = {  # time field (name, datatype), its values, what the refusal says
    "nan": (("time", 7), lambda n: np.where(np.arange(n) == 7, np.nan, np.linspace(0, 0.09, n)), ["= nan", "must be finite"]),
    "negative": (("t", 7), lambda n: np.linspace(-5e6, 9e7, n), ["= -5000000.0", "cannot be negative"]),
    "relative in an absolute field": (("timestamp", 8), lambda n: np.linspace(0, 0.09, n), ["from the header stamp", "three sweeps"]),
    "longer than three sweeps": (("time", 7), lambda n: np.linspace(-0.25, 0.25, n), ["spans more than three sweeps (0.3 s)"]),
}


@pytest.mark.parametrize("case", list(NONSENSE))
def test_nonsense_times_are_refused_naming_the_field(tmp_path, case):
    (name, datatype), values, says = NONSENSE[case]
    n = 500
    fmt = {7: "<f4", 8: "<f8"}[datatype]
    rec = np.zeros(n, np.dtype({"names": ["x", "y", "z", name], "formats": ["<f4"] * 3 + [fmt], "offsets": [0, 4, 8, 12],
                                "itemsize": 12 + np.dtype(fmt).itemsize}))
    rec["x"], rec["y"], rec["z"] = np.random.default_rng(1).normal(size=(3, n)) * 10
    rec[name] = values(n)
    path = _bag(tmp_path / "odd", [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), (name, 12, datatype)], rec)
    with pytest.raises(InputError) as err:
        list(read_bag(path))
    text = str(err.value)
    assert text.startswith(f"/points: point field '{name}'") and all(s in text for s in says), text
    res = _cli(["process", str(path), "--out", str(tmp_path / "run"), "--origin", "47.37,8.54,400"])
    assert res.exit_code == 2 and res.output.startswith(f"error: /points: point field '{name}'") and "Traceback" not in res.output
    out = _cli(["info", str(path), "--json"])
    assert out.exit_code == 0 and says[-1] in json.loads(out.output)["cloud"]["time"]["refused"]
