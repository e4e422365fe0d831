"""The cloud service for real: loopback WebSockets, the real reconstruction pipeline in its worker
processes, real MCAP logs; simulated OS1-64 frames over the small-rect scene.

TLS certificates are made with the `openssl` CLI (the `cryptography` package is not installed)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from aerotraj.cloud import protocol
from aerotraj.cloud.client import DroneClient
from aerotraj.cloud.log import SessionLog
from aerotraj.cloud.server import ServiceConfig

AEROTRAJ = str(Path(sys.executable).with_name("aerotraj"))
DURATION_S = 2.0  # simulated flight: 21 frames


@pytest.fixture(scope="module")
def frames():
    """(Frame, payload) pairs of a short simulated flight, compressed with the `high` profile."""
    from aerotraj.compress.codec import encode
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    flight = fly(world, standin_plan(world), preset("ouster-os1-64"), config=SimConfig(duration=DURATION_S))
    return [(f, encode(f, "high")) for f in flight.frames()]


def _msg(frame, payload) -> bytes:
    now = time.time()
    return protocol.pack(protocol.frame_message(frame, payload, 1.0, now, now))


def _hello(ws, drone, token, session) -> dict:
    ws.send(protocol.pack({"type": "hello", "drone_id": drone, "token": token, "session": session}))
    return msgpack.unpackb(ws.recv(timeout=60), raw=False)


def _next(ws, kind: str, timeout: float = 60) -> dict:
    """The next message of type `kind` (skipping the service's per-frame "processed" notices)."""
    while (m := msgpack.unpackb(ws.recv(timeout=timeout), raw=False))["type"] != kind:
        assert m["type"] == "processed", m
    return m


def _stream(client: DroneClient, frames) -> dict:
    """Send (frame, payload) pairs on a started client, finish the session and close; its summary."""
    try:
        assert client.wait_connected(60)
        for f, p in frames:
            assert client.send_frame(protocol.frame_message(f, p, 1.0, time.time(), time.time()))
        return client.finish(len(frames) - 1, timeout=120)
    finally:
        client.close()


def _closed(ws, timeout: float = 10.0):
    """Read until the service closes the connection; returns (messages read, close code)."""
    got = []
    try:
        while True:
            got.append(msgpack.unpackb(ws.recv(timeout=timeout), raw=False))
    except ConnectionClosed as exc:
        return got, exc.rcvd.code if exc.rcvd else None


def test_refused_before_any_frame(running, frames, caplog):
    caplog.set_level(logging.DEBUG)
    r = running()
    t1, t2 = r.add("d1"), r.add("d2")
    frame = _msg(*frames[0])
    with connect(r.url) as ws:  # d2 owns session s2
        assert _hello(ws, "d2", t2, "s2")["type"] == "welcome"
    attempts = {
        "no token": ({"type": "hello", "drone_id": "d1", "session": "x1"}, 4001, "bad_field", "x1"),
        "wrong token": ({"type": "hello", "drone_id": "d1", "token": t2, "session": "x2"}, 4001, "unauthenticated", "x2"),
        "unknown drone": ({"type": "hello", "drone_id": "d9", "token": t1, "session": "x3"}, 4001, "unauthenticated", "x3"),
        "another's session": ({"type": "hello", "drone_id": "d1", "token": t1, "session": "s2"}, 4003, "forbidden", "s2"),
        "frame first": (None, 4001, "unauthenticated", "x4"),
    }
    for name, (hello, code, err, session) in attempts.items():
        with connect(r.url) as ws:
            if hello is not None:
                ws.send(protocol.pack(hello))
            try:
                ws.send(frame)  # sent straight after: must never reach a pipeline
            except ConnectionClosed:
                pass  # the refusal closed the connection first (a race the service may win)
            got, close = _closed(ws)
        assert close == code and got and got[0]["type"] == "error" and got[0]["code"] == err, name
        assert r.logged(session) == {}, name
    assert not (r.data / "sessions" / "x1").exists() and not (r.data / "sessions" / "x2").exists()
    assert json.loads((r.data / "sessions" / "s2" / "session.json").read_text())["owner"] == "d2"
    # No secret in the service's logs (the tokens, right and wrong, went over the wire above).
    assert caplog.records and t1 not in caplog.text and t2 not in caplog.text
    assert t1 not in (r.data / "drones.json").read_text()


def test_bad_clients_closed_others_served(running, frames):
    r = running(ServiceConfig(max_message_bytes=256 << 10, rate_msgs_per_s=50, rate_burst=100))
    good_token, bad_token = r.add("good"), r.add("bad")
    with connect(r.url) as good:
        assert _hello(good, "good", good_token, "g")["type"] == "welcome"
        sent = 0

        def good_frame():
            nonlocal sent
            good.send(_msg(*frames[sent]))
            assert _next(good, "ack")["seq"] == sent
            sent += 1

        good_frame()
        # Malformed msgpack and an unknown type: errors, then closed after max_strikes.
        with connect(r.url) as ws:
            assert _hello(ws, "bad", bad_token, "b")["type"] == "welcome"
            ws.send(b"\xc1\xff not msgpack")
            ws.send(protocol.pack({"type": "teleport"}))
            ws.send(msgpack.packb([1, 2, 3]))
            got, close = _closed(ws)
        assert [m["code"] for m in got] == ["malformed", "unknown_type", "malformed"] and close == 1008
        good_frame()
        # A message over max_message_bytes: the connection is closed with 1009 (message too big).
        with connect(r.url, max_size=None) as ws:
            assert _hello(ws, "bad", bad_token, "b")["type"] == "welcome"
            ws.send(os.urandom(300 << 10))
            _, close = _closed(ws)
        assert close == 1009
        good_frame()
        # A flood: closed once the token bucket is empty.
        with connect(r.url) as ws:
            assert _hello(ws, "bad", bad_token, "b")["type"] == "welcome"
            status, got = protocol.pack({"type": "status"}), []
            try:
                for _ in range(2000):
                    ws.send(status)
                    while True:  # keep reading what comes back, as a client must
                        try:
                            got.append(msgpack.unpackb(ws.recv(timeout=0), raw=False))
                        except TimeoutError:
                            break
            except ConnectionClosed:
                pass
            more, close = _closed(ws)
            got += more
        assert close == 1008 and got[-1]["code"] == "rate_limited"
        good_frame()
        assert r.logged("b") == {}
        good.send(protocol.pack({"type": "end", "last_seq": sent - 1}))
        msg = _next(good, "done", 120)
    assert msg["summary"]["odometry"]["frames"] == sent == 4 and msg["summary"]["skipped"] == 0


def test_duplicates_and_out_of_order(running, frames):
    r = running()
    token = r.add("d1")
    order = [0, 2, 1, 1, 0, 3, 5, 4, 5]
    with connect(r.url) as ws:
        assert _hello(ws, "d1", token, "s")["type"] == "welcome"
        got: dict[str, list] = {"ack": [], "processed": []}
        for seq in order:
            ws.send(_msg(*frames[seq]))
        while len(got["ack"]) < len(order) or len(got["processed"]) < 6:  # 2 and 5 wait for their gap
            m = msgpack.unpackb(ws.recv(timeout=60), raw=False)
            got[m["type"]].append(m["seq"])
        ws.send(protocol.pack({"type": "status"}))
        assert _next(ws, "status")["processed"] == 6
        ws.send(protocol.pack({"type": "end", "last_seq": 5}))
        m = _next(ws, "done", 120)
    assert got["ack"] == [0, 1, 2, 1, 0, 3, 4, 5, 5] and got["processed"] == list(range(6))  # once each, in order
    summary = m["summary"]
    assert summary["odometry"]["frames"] == 6 and summary["odometry"]["skipped_out_of_order"] == 0
    traj = np.load(summary["trajectory"])
    np.testing.assert_array_equal(traj[:, 0], [frames[k][0].t for k in range(6)])
    assert sorted(r.logged("s")) == list(range(6))


def test_tls(running, frames, tmp_path):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=IP:127.0.0.1"],
                   check=True, capture_output=True)
    server_ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server_ctx.load_cert_chain(cert, key)
    r = running(ssl_ctx=server_ctx)
    token = r.add("d1")
    with pytest.raises(ssl.SSLError):  # a client that does not trust the certificate is turned away
        connect(r.url, open_timeout=10).close()
    client = DroneClient(r.url, "d1", token, "tls", ssl=ssl.create_default_context(cafile=str(cert))).start()
    summary = _stream(client, frames[:3])
    assert summary["odometry"]["frames"] == 3 and summary["points"] > 0 and client.stats.acked == 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(data: Path, port: int, log: Path) -> subprocess.Popen:
    """`aerotraj serve` in its own process group (so a SIGKILL takes its workers with it, like a crash)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = open(log, "ab")
    proc = subprocess.Popen([AEROTRAJ, "serve", "--port", str(port), "--data", str(data)], stdout=out, stderr=out, env=env, start_new_session=True)
    deadline = time.time() + 60
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    raise AssertionError("aerotraj serve did not start: " + log.read_text())


@pytest.mark.slow
@pytest.mark.skipif(shutil.which(AEROTRAJ) is None, reason="the aerotraj script is not installed")
def test_kill_and_restart_resumes_exactly(frames, tmp_path):
    data, port, log = tmp_path / "data", _free_port(), tmp_path / "serve.log"
    added = subprocess.run([AEROTRAJ, "serve", "--add-drone", "d1", "--data", str(data)], check=True, capture_output=True, text=True)
    token = added.stdout.strip().splitlines()[-1]
    (tmp_path / "token").write_text(token)
    url, n = f"ws://127.0.0.1:{port}", len(frames)
    proc = _serve(data, port, log)
    try:
        # Uninterrupted reference: the `aerotraj fly` CLI flies the same simulated flight, every frame of it.
        ref = subprocess.run([AEROTRAJ, "fly", "--server", url, "--drone", "d1", "--token-file", str(tmp_path / "token"),
                              "--session", "ref", "--scene", "small-rect", "--duration", str(DURATION_S), "--as-fast-as-possible",
                              "--every-frame"],  # a loaded machine's service is behind: the reference must not skip
                             check=True, capture_output=True, text=True, timeout=300)
        assert token not in ref.stdout + ref.stderr
        ref_model = np.load(data / "sessions" / "ref" / "model_xyz.npy")
        assert len(ref_model) > 1000 and sorted(SessionLog(data / "sessions" / "ref").read()) == list(range(n))

        client = DroneClient(url, "d1", token, "killed").start()
        try:
            assert client.wait_connected(60)
            for k, (f, p) in enumerate(frames):
                client.send_frame(protocol.frame_message(f, p, 1.0, time.time(), time.time()))
                time.sleep(0.05)
                if k == n // 2:
                    deadline = time.time() + 30
                    while client.stats.acked < n // 3 and time.time() < deadline:
                        time.sleep(0.05)
                    acked_before = client.stats.acked
                    os.killpg(proc.pid, signal.SIGKILL)  # mid-flight, with frames in flight
                    proc.wait()
            proc = _serve(data, port, log)
            summary = client.finish(n - 1, timeout=240)
        finally:
            client.close()
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
    assert 0 < acked_before < n and client.stats.reconnects >= 1 and client.stats.dropped == 0
    assert sorted(SessionLog(data / "sessions" / "killed").read()) == list(range(n))  # none lost
    assert len(SessionLog(data / "sessions" / "killed").segments()) == 2  # really two service runs
    assert summary["odometry"]["frames"] == n and summary["skipped"] == 0  # none processed twice
    np.testing.assert_array_equal(np.load(summary["model_xyz"]), ref_model)
    assert token not in log.read_text()


def test_fly_replay_cli(running, tmp_path):
    """`aerotraj fly --replay` streams a recording (written here by the simulator) and prints the summary."""
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.sim.recording import write_flight
    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    write_flight(tmp_path / "flight.mcap", fly(world, standin_plan(world), preset("ouster-os1-64"), config=SimConfig(duration=0.5)))
    r = running()
    (tmp_path / "token").write_text(r.add("d1") + "\n")
    cmd = [AEROTRAJ, "fly", "--server", r.url, "--drone", "d1", "--token-file", str(tmp_path / "token"), "--session", "replay",
           "--replay", str(tmp_path / "flight.mcap"), "--lte"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["odometry"]["frames"] == 6 and summary["client"]["acked"] == 6 and summary["latency_ms"]["network"]["mean"] > 50
    assert summary["client"]["skipped_to_keep_up"] == 0 and "lag_samples" not in summary  # a cloud that keeps up gets every frame
    # A wrong token: refused, exit code 2 and a one-line error.
    (tmp_path / "token").write_text("not-the-token")
    bad = subprocess.run(cmd[:-1], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unauthenticated" in bad.stderr and r.logged("replay").keys() == set(range(6))


@pytest.mark.parametrize("name", ["f.bag", pytest.param("f_db3", marks=pytest.mark.slow), pytest.param("f_mcap", marks=pytest.mark.slow)])
def test_fly_replay_ros_bag(running, frames, tmp_path, name):
    """`aerotraj fly --replay BAG` streams a ROS 1 .bag, a ROS 2 sqlite3 or a ROS 2 mcap bag to the
    service; the session's model is the one `aerotraj process` builds offline from the same bag."""
    from aerotraj.ingest import write_bag
    from aerotraj.ingest.process import process_bag

    flight = [f for f, _ in frames[:6]]
    bag = write_bag(tmp_path / name, flight, storage="sqlite3" if name.endswith("db3") else "mcap")
    want = np.load(process_bag(bag, tmp_path / "offline", lidar="ouster-os1-64")["files"]["model_xyz"])
    r = running()
    (tmp_path / "token").write_text(r.add("d1"))
    fly = [AEROTRAJ, "fly", "--server", r.url, "--drone", "d1", "--token-file", str(tmp_path / "token"), "--as-fast-as-possible"]
    done = subprocess.run(fly + ["--session", "s", "--replay", str(bag), "--lidar", "ouster-os1-64"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)
    assert summary["odometry"]["frames"] == 6 and summary["client"]["acked"] == 6 and sorted(r.logged("s")) == list(range(6))
    np.testing.assert_array_equal(np.load(summary["model_xyz"]), want)
    g = flight[0].gps  # the mission frame sits at the first fix
    assert json.loads((r.data / "sessions" / "s" / "session.json").read_text())["mission"]["origin"] == [g.lat, g.lon, g.alt]
    if name != "f.bag":
        return
    # A bag without GPS cannot be georeferenced: refused, one line, unless --origin gives the frame;
    # a missing bag is one line and exit code 2.
    nogps = write_bag(tmp_path / "nogps.bag", flight[:3], gps_topic=None)
    done = subprocess.run(fly + ["--session", "nogps", "--replay", str(nogps)], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2 and "no valid GPS fix" in " ".join(done.stderr.split()) and "Traceback" not in done.stderr
    done = subprocess.run(fly + ["--session", "nogps", "--replay", str(nogps), "--origin", "47.37,8.54,400"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and json.loads(done.stdout)["odometry"]["frames"] == 3, done.stderr
    done = subprocess.run(fly + ["--session", "x", "--replay", str(tmp_path / "missing.bag")], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and done.stderr.startswith("error: replay =") and "Traceback" not in done.stderr


def test_a_closed_client_leaves_the_service_at_once(running, frames):
    """DroneClient.close() right after finish() ends the connection with the close handshake: the
    service's handler returns now, not at its close or ping timeout (10-20 s) as when the close was
    cancelled mid-way (it was, about every other time)."""
    r = running()
    token = r.add("d1")
    for k in range(4):
        _stream(DroneClient(r.url, "d1", token, f"s{k}").start(), frames[:1])
        t0 = time.monotonic()
        while r.service._server.all_connections and time.monotonic() - t0 < 3.0:
            time.sleep(0.05)
        assert not r.service._server.all_connections, f"session s{k}: the service still holds the connection 3 s after close()"


def test_service_session_logs_to_rerun(running, frames, tmp_path):
    """A service whose sessions have a `rerun` setting writes one .rrd per session (read back)."""
    from rerun.chunk import RrdReader

    from aerotraj.viz import per_session

    target = per_session(str(tmp_path / "view.rrd"))
    r = running(ServiceConfig(pipeline_config={"rerun": target}))
    summary = _stream(DroneClient(r.url, "d1", r.add("d1"), "s1").start(), frames[:4])
    path = tmp_path / "view.s1.rrd"
    chunks = list(RrdReader(path).stream())
    assert {"/world/drone", "/world/drone/lidar", "/world/gps", "/world/model", "/drift/segment_rmse"} <= {c.entity_path for c in chunks}
    moves = [row for c in chunks if c.entity_path == "/world/drone" for row in c.to_record_batch().column("Transform3D:translation").to_pylist()]
    # The view shows the poses as they arrived: the odometry's, before the session's refinement.
    online = np.load(Path(summary["trajectory"]).with_name("odometry_trajectory.npy"))
    np.testing.assert_allclose(np.array(moves).reshape(-1, 3), online[:, 1:].reshape(-1, 3, 4)[:, :, 3])


def test_a_drone_cannot_choose_where_the_server_writes_its_view(running, frames, tmp_path):
    """`rerun` is the operator's setting: a drone's hello naming a file is ignored (it would
    otherwise let a client write anywhere on the server)."""
    r = running()
    target = tmp_path / "planted.rrd"
    summary = _stream(DroneClient(r.url, "d1", r.add("d1"), "s1", mission={"rerun": str(target)}).start(), frames[:2])
    assert "error" not in summary and not target.exists()
    assert "rerun" not in json.loads((r.data / "sessions" / "s1" / "session.json").read_text())["mission"]
