"""Backpressure and admission in the cloud service, for real on loopback (issues 21 and 24): a
pipeline made slow on purpose makes the service report its lag and `behind`, the drone's
`KeepUp` skips frames (counted) with their IMU carried on and nothing acked lost; new sessions
wait while a session is behind; buffered bytes are limited per drone and in all, naming the limit;
the bench's command-line options."""

from __future__ import annotations

import base64
import os
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from aerotraj.cloud import protocol
from aerotraj.cloud.client import DroneClient
from aerotraj.cloud.protocol import Lag
from aerotraj.cloud.server import ServiceConfig
from aerotraj.drone import KeepUp, Streamer
from aerotraj.frame import Frame, TakeOff

SLOW = {"collection": "test_backpressure:SlowPipeline"}
PERIOD_S = 0.02  # the test drone's frames: 50 Hz


class SlowPipeline:
    """Decodes each payload and sleeps `delay_s` (a session setting); keeps the seqs and the IMU
    sample times it received, which `finish` returns."""

    def __init__(self, session_dir, config):
        self.delay = float(config.get("delay_s", 0.1))
        self.seqs: list[int] = []
        self.imu_t: list[float] = []

    def process(self, msg: dict) -> dict:
        from aerotraj.compress.codec import decode

        decode(msg["payload"])
        time.sleep(self.delay)
        self.seqs.append(msg["seq"])
        self.imu_t += np.frombuffer(msg["imu"]).reshape(-1, 7)[:, 0].tolist()
        return {"seq": msg["seq"]}

    def finish(self) -> dict:
        return {"seqs": self.seqs, "imu_t": self.imu_t}


class FinishingPipeline(SlowPipeline):
    """SlowPipeline whose `finish` holds a marker file beside the session folders for `finish_s`:
    a session finishing meanwhile finds it there and says so."""

    def __init__(self, session_dir, config):
        super().__init__(session_dir, config)
        self.marker, self.hold = Path(session_dir).parent / "finishing", float(config.get("finish_s", 0.3))

    def finish(self) -> dict:
        try:
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            return {"overlapped": True}
        time.sleep(self.hold)
        self.marker.unlink()
        return {"overlapped": False, **super().finish()}


def frames(n: int, points: int = 300) -> list[Frame]:
    """`n` frames at 50 Hz, each with two IMU samples since the one before (times unique)."""
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        t = PERIOD_S * k
        imu = np.zeros((2, 7))
        imu[:, 0] = (t - PERIOD_S / 2, t)
        out.append(Frame(seq=k, t=t, points=rng.uniform(-20, 20, (points, 3)), imu=imu))
    return out


def service(running, **config):
    cfg = ServiceConfig(pipelines=SLOW, **{"max_lag_s": 0.3, **config.pop("service", {}), **config})
    return running(cfg)


def recv(ws, timeout: float = 30) -> dict:
    return msgpack.unpackb(ws.recv(timeout=timeout), raw=False)


def reply(ws, timeout: float = 30) -> dict:
    """The next ack or error (skipping "processed" notices)."""
    while (m := recv(ws, timeout))["type"] == "processed":
        pass
    return m


def hello(ws, drone: str, token: str, session: str, **mission) -> dict:
    ws.send(protocol.pack({"type": "hello", "drone_id": drone, "token": token, "session": session, "mission": mission}))
    return recv(ws)


def frame_bytes(seq: int, payload: bytes) -> bytes:
    now = time.time()
    return protocol.pack({"type": "frame", "seq": seq, "t": 0.1 * seq, "captured_at": now, "sent_at": now, "enc_ms": 1.0,
                          "payload": payload, "gps": None, "imu": np.zeros((1, 7)).tobytes(), "mount": np.eye(4).ravel().tolist(),
                          "leg": 0, "slam_session": 0, "sensor": ""})


@pytest.fixture(scope="module")
def payload() -> bytes:
    from aerotraj.compress.codec import encode

    return encode(frames(1)[0], "high", "zstd-float")


def test_keep_up_policy():
    """Every frame while the cloud keeps up (whatever rate it reports); once behind with 9 frames
    waiting, 1 in ceil(50 Hz / (0.9 x 10 Hz - 9 / 2 s)) = 12, then 1 in ceil(50 / 9) = 6 once
    they are worked off; the skipped frames' IMU and take-off ride on the next frame sent, seqs
    stay consecutive."""
    keep, fs = KeepUp(), frames(40)
    fs[7].take_off = TakeOff((0.0, 0.0, 1.0), 0.5)
    lags = [Lag(rate_hz=12.0)] * 5 + [Lag(frames=9, age_s=1.0, behind=True, rate_hz=10.0)] * 20 + [Lag(rate_hz=10.0)] * 15
    sent = [keep.admit(f, lag) for f, lag in zip(fs, lags)]
    kept = [s for s in sent if s is not None]
    assert all(s is not None for s in sent[:5]) and sent[5:16] == [None] * 11 and sent[16] is not None and keep.stride == 6
    assert [s.seq for s in kept] == list(range(len(kept))) and keep.skipped == 40 - len(kept)
    assert kept[5].take_off == fs[7].take_off and len(kept[5].imu) == 2 * 12
    last = next(k for k in range(39, -1, -1) if sent[k] is not None)
    assert np.array_equal(np.vstack([s.imu for s in kept]), np.vstack([f.imu for f in fs[: last + 1]]))
    assert keep.admit(fs[0], Lag(frames=40, behind=True, rate_hz=10.0)) is None and keep.stride == round(KeepUp.MAX_GAP_S / PERIOD_S)  # a frame a second


def test_slow_pipeline_reports_behind_streamer_skips_nothing_acked_lost(running):
    r = service(running, pipeline_config={"delay_s": 0.1})
    token = r.add("d1")
    client = DroneClient(r.url, "d1", token, "s").start()
    fs, told = frames(100), []
    try:
        assert client.wait_connected(60)
        streamer = Streamer(client, "high", realtime=True, keep_up=True)
        streamed = streamer.stream(((f, 0) for f in fs), on_frame=lambda f: told.append(client.lag))
        summary = client.finish(streamer.last_seq, timeout=60)
    finally:
        client.close()
    assert any(lag is not None and lag.behind and lag.rate_hz and lag.bound_s == 0.3 for lag in told)
    assert max(lag.frames for lag in told if lag) >= 3 and max(lag.age_s for lag in told if lag) > 0.3
    assert streamed.skipped == streamer.skipped > 30 and streamed.frames + streamed.skipped == len(fs)
    # Every frame sent was acked, logged and processed once, in order; every IMU sample reached the cloud.
    assert summary["seqs"] == list(range(streamed.frames)) == sorted(r.logged("s"))
    assert client.stats.acked == streamed.frames and client.stats.dropped == 0
    all_t = np.concatenate([f.imu[:, 0] for f in fs])
    # ... up to the last frame sent (those skipped after it had no frame to ride on)
    assert np.array_equal(summary["imu_t"], all_t[: len(summary["imu_t"])]) and len(summary["imu_t"]) >= len(all_t) - 2 * streamer.keep_up.stride
    lag = summary["lag_samples"]
    assert len(lag["t"]) == streamed.frames and max(lag["frames"]) >= 3 and max(lag["age_s"]) > 0.3
    # The report's figures and plot of the lag over the flight, on the mission clock.
    from types import SimpleNamespace

    from aerotraj.report import _png
    from aerotraj.report_lag import lag_png, lag_rows

    mission = SimpleNamespace(recon_summary={}, results=[SimpleNamespace(name="b0", summary=summary, time_shift_s=100.0)])
    (row,) = lag_rows(mission)
    assert row["session"] == "b0" and row["frames"] == streamed.frames and row["max_age_s"] == max(lag["age_s"]) > 0.3
    assert row["max_frames_waiting"] == max(lag["frames"])
    uri = lag_png(mission, _png)
    assert uri.startswith("data:image/png;base64,") and base64.b64decode(uri.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"


def test_new_sessions_wait_while_one_is_behind(running, payload):
    r = service(running, pipeline_config={"delay_s": 0.1}, busy_retry_s=0.3)
    t1, t2 = r.add("d1"), r.add("d2")
    with connect(r.url) as ws:
        assert hello(ws, "d1", t1, "a")["type"] == "welcome"
        for seq in range(25):  # 2.5 s of work queued at once
            ws.send(frame_bytes(seq, payload))
        acks = [reply(ws) for _ in range(25)]
        assert acks[-1]["lag"]["frames"] >= 10
        time.sleep(0.5)
        with connect(r.url) as other:
            m = hello(other, "d2", t2, "b")
        assert m["code"] == "busy" and "max_lag_s = 0.3 s" in m["message"] and "session a" in m["message"] and m["retry_after_s"] == 0.3
        client = DroneClient(r.url, "d2", t2, "b").start()  # waits at the door, then gets in
        try:
            time.sleep(0.5)
            assert not client._connected.is_set() and "busy" in client.waiting and client.failure is None
            assert client.wait_connected(30) and client.waiting is None and client.stats.reconnects >= 1
        finally:
            client.close()


def test_buffered_bytes_limited_per_drone_and_in_all(running, payload):
    size = len(frame_bytes(0, payload))
    r = service(running, pipeline_config={"delay_s": 0.4}, max_buffered_bytes_per_drone=int(2.5 * size), max_buffered_bytes=int(3.5 * size),
                max_strikes=2)
    t1, t2 = r.add("d1"), r.add("d2")
    with connect(r.url) as ws, connect(r.url) as ws2:
        assert hello(ws, "d1", t1, "a")["type"] == "welcome" and hello(ws2, "d2", t2, "b")["type"] == "welcome"
        for seq in range(5):  # 0 and 1 fit; 2, 3, 4 are refused: more than max_strikes, no strike
            ws.send(frame_bytes(seq, payload))
        got = [reply(ws) for _ in range(5)]
        assert [m["type"] for m in got] == ["ack", "ack", "error", "error", "error"]
        assert all(m["code"] == "backlog_full" and "max_buffered_bytes_per_drone" in m["message"] and m["retry_after_s"] == 0.15
                   for m in got[2:]) and [m["seq"] for m in got[2:]] == [2, 3, 4]
        ws2.send(frame_bytes(0, payload))
        ws2.send(frame_bytes(1, payload))
        m = [reply(ws2), reply(ws2)]
        assert m[0]["type"] == "ack" and m[1]["code"] == "backlog_full" and "limit max_buffered_bytes =" in m[1]["message"]
        assert sorted(r.logged("a")) == [0, 1]  # a refused frame is not logged
        time.sleep(1.0)  # the pipelines catch up: the frame fits again, on the same connection
        ws.send(frame_bytes(2, payload))
        assert reply(ws)["type"] == "ack"


def test_client_resends_frames_the_service_deferred(running, payload):
    size = len(frame_bytes(0, payload))
    r = service(running, pipeline_config={"delay_s": 0.05}, max_buffered_bytes_per_drone=int(2.5 * size))
    token = r.add("d1")
    client = DroneClient(r.url, "d1", token, "s").start()
    try:
        assert client.wait_connected(60)
        for f in frames(12):
            client.send_frame(protocol.frame_message(f, payload, 1.0, time.time(), time.time()))
        summary = client.finish(11, timeout=60)
    finally:
        client.close()
    assert summary["seqs"] == list(range(12)) and client.stats.deferred > 0 and not client.stats.rejected


def test_sessions_ending_together_build_their_models_in_turn(running, payload):
    """max_finishing 1: of three sessions ending at once, one finishes at a time; each gets its model."""
    r = running(ServiceConfig(pipelines={"collection": "test_backpressure:FinishingPipeline"}, max_finishing=1,
                              pipeline_config={"delay_s": 0.0}))
    token = r.add("d1")
    with connect(r.url) as a, connect(r.url) as b, connect(r.url) as c:
        for ws, session in ((a, "a"), (b, "b"), (c, "c")):
            assert hello(ws, "d1", token, session)["type"] == "welcome"
            ws.send(frame_bytes(0, payload))
            assert reply(ws)["type"] == "ack"
        for ws in (a, b, c):
            ws.send(protocol.pack({"type": "end", "last_seq": 0}))
        done = []
        for ws in (a, b, c):
            while (m := recv(ws))["type"] != "done":
                pass
            done.append(m["summary"])
    assert [d["overlapped"] for d in done] == [False] * 3 and [d["seqs"] for d in done] == [[0]] * 3


def test_bench_options():
    from aerotraj.commands.bench import bench_options
    from aerotraj.errors import InputError
    from aerotraj.eval.bench_cloud import run

    assert bench_options("service", run, ["--drones", "4", "--seconds=12.5", "--keep-up", "false"]) == {"drones": 4, "seconds": 12.5, "keep_up": False}
    with pytest.raises(InputError, match=r"--nope.*takes --drones \(int, default 0\), --seconds"):
        bench_options("service", run, ["--nope", "1"])
    with pytest.raises(InputError, match="must be a int"):
        bench_options("service", run, ["--drones", "many"])
    with pytest.raises(InputError, match="needs a value"):
        bench_options("service", run, ["--drones"])


def test_bench_frames_keep_their_message_and_the_payload_their_points():
    from aerotraj.cloud.protocol import frame_message
    from aerotraj.compress.codec import decode
    from aerotraj.eval.bench_cloud import _prepare

    frames = _prepare(1.0)
    assert len(frames) == 11
    for frame, payload, enc_ms in frames:
        assert len(frame) == 0 and (frame.point_time is None or len(frame.point_time) == 0)
        assert all(getattr(frame, name) is None or getattr(frame, name).base is None for name in ("points", "point_time", "ring"))  # not views of the sweep
        assert frame.pose_true is None and enc_ms > 0
        assert len(decode(payload).points) > 1000
        assert frame_message(frame, payload, enc_ms, 0.0, 0.0)["imu"]


def test_bench_cli_passes_options_and_refuses_unknown_ones():
    from typer.testing import CliRunner

    from aerotraj.cli import app

    res = CliRunner().invoke(app, ["bench", "service", "--drones", "1", "--seconds", "0.5"])
    assert res.exit_code == 2 and "seconds" in res.output and "[1, 900]" in res.output  # reached run(), which checked it
    res = CliRunner().invoke(app, ["bench", "service", "--stride", "1"])
    assert res.exit_code == 2 and "--stride" in res.output and "--drones" in res.output


def test_bench_lag_timeline_says_when_the_service_fell_behind():
    from aerotraj.eval.bench_cloud import _lag_told

    t = np.arange(0.0, 30.0, 0.1)  # 30 s offered at 10 Hz; a stall from 12 to 14 s, caught up by 16 s
    age = np.where((t >= 12) & (t < 16), np.minimum(t - 12, 16 - t) * 2, 0.05)
    samples = np.column_stack([t, age, (age * 10).astype(int), np.zeros_like(t)])
    told = _lag_told(samples, window_s=10.0)
    assert told["max_age_s"] == pytest.approx(4.0, abs=0.2) and 13.8 <= told["max_age_at_s"] <= 14.2 and told["end_age_s"] == 0.05
    rows = told["timeline"]["rows"]
    assert [r[0] for r in rows] == [0.0, 10.0, 20.0] and rows[0][1] == rows[2][1] == 0.05 and rows[1][1] == told["max_age_s"]
    assert rows[1][2] == told["max_frames"] == int(samples[:, 2].max()) > 30
