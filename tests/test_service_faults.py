"""The cloud service under faults and hostile input, for real on loopback (issue 24): torn and failed
log writes, invalid frames, path escapes, registry changes while running, failed-hello storms,
finished sessions, session limits, the client's reconnect.

Most sessions here run `EchoPipeline` (aerotraj.eval.faulty_service: decodes the payload, keeps the
seqs it saw) in the service's worker processes, so a service restart costs a second, not a SLAM pipeline's start-up."""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import os
import random
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from aerotraj.cloud import log as log_mod
from aerotraj.cloud import protocol
from aerotraj.cloud.client import DroneClient
from aerotraj.cloud.log import MAGIC, LogCorrupt, LogError, SessionLog, encode_record
from aerotraj.cloud.server import ServiceConfig

AEROTRAJ = str(Path(sys.executable).with_name("aerotraj"))
ECHO = {"collection": "aerotraj.eval.faulty_service:EchoPipeline"}  # decodes, keeps the seqs it saw


@pytest.fixture(scope="module")
def payload() -> bytes:
    from aerotraj.compress.codec import encode
    from aerotraj.frame import Frame

    rng = np.random.default_rng(0)
    return encode(Frame(seq=0, t=0.0, points=rng.uniform(-20, 20, (300, 3))), "high", "zstd-float")


def frame_msg(seq: int, payload: bytes, **override) -> dict:
    now = time.time()
    msg = {"type": "frame", "seq": seq, "t": 0.1 * seq, "captured_at": now, "sent_at": now, "enc_ms": 1.0, "payload": payload,
           "gps": [0.1 * seq, 47.0, 8.0, 400.0, 2.0, 4.0, 0], "imu": np.zeros((3, 7)).tobytes(), "mount": np.eye(4).ravel().tolist(),
           "leg": 0, "slam_session": 0, "sensor": ""}
    msg.update(override)
    return msg


def pack(seq: int, payload: bytes, **override) -> bytes:
    return protocol.pack(frame_msg(seq, payload, **override))


@pytest.fixture
def running(running):
    """conftest's services, with echo pipelines unless a config is given."""
    return lambda config=None, data=None: running(config or ServiceConfig(pipelines=ECHO), data=data)


def recv(ws, timeout: float = 30) -> dict:
    return msgpack.unpackb(ws.recv(timeout=timeout), raw=False)


def hello(ws, drone, token, session, **extra) -> dict:
    ws.send(protocol.pack({"type": "hello", "drone_id": drone, "token": token, "session": session, **extra}))
    return recv(ws)


def until(ws, kind: str, timeout: float = 30) -> dict:
    while (m := recv(ws, timeout))["type"] != kind:
        assert m["type"] in ("processed", "ack"), m
    return m


def closed(ws, timeout: float = 10.0):
    got = []
    try:
        while True:
            got.append(recv(ws, timeout))
    except ConnectionClosed as exc:
        return got, exc.rcvd.code if exc.rcvd else None


# ------------------------------------------------------------------------------------------------
# The log on its own: torn tails at every byte, failed writes at every byte.


def _write_log(folder: Path, n: int, size: int = 40) -> tuple[Path, list[bytes]]:
    log = SessionLog(folder)
    datas = [bytes([k]) * (size + k) for k in range(n)]
    for k, d in enumerate(datas):
        log.append(k, d)
    log.close()
    (seg,) = log.segments()
    return seg, datas


def test_log_torn_tail_cut_at_every_offset_of_the_last_record(tmp_path):
    """A kill can stop the write of the last record at any byte: every earlier (acked) record reads
    back, the torn tail is cut at restart, and the next run's records follow it cleanly."""
    seg, datas = _write_log(tmp_path / "ref", 4, size=150)
    whole = seg.read_bytes()
    last = len(whole) - len(encode_record(3, datas[3]))
    injections = 0
    for cut in list(range(last, len(whole))) + list(range(0, len(MAGIC))):
        folder = tmp_path / f"cut{cut}"
        folder.mkdir()
        (folder / seg.name).write_bytes(whole[:cut])
        log = SessionLog(folder)
        want = {k: datas[k] for k in range(3)} if cut >= last else {}
        assert log.read(repair=True) == want, cut
        log.append(3, b"after restart")  # the next service run
        log.close()
        got = SessionLog(folder).read()
        assert got == {**want, 3: b"after restart"}, cut
        injections += 1
    # A crash can also leave the file's tail zero-filled (size updated, data not): torn as well.
    folder = tmp_path / "zeros"
    folder.mkdir()
    (folder / seg.name).write_bytes(whole[:last] + b"\0" * 100)
    assert SessionLog(folder).read(repair=True) == {k: datas[k] for k in range(3)}
    assert injections >= 100


def test_log_corruption_before_the_tail_is_refused_not_dropped(tmp_path):
    seg, datas = _write_log(tmp_path / "d", 4)
    data = bytearray(seg.read_bytes())
    data[len(MAGIC) + 20] ^= 0xFF  # inside the first record, three good ones after it
    seg.write_bytes(bytes(data))
    with pytest.raises(LogCorrupt, match="checksum"):
        SessionLog(seg.parent).read()


@pytest.mark.parametrize("undo_fails", [False, True])
def test_log_write_failing_midway(tmp_path, monkeypatch, undo_fails):
    """A write that fails after any number of bytes (disk full) leaves the log as it was: the
    frame is not logged (so not acked), the next append works. If even the roll-back fails (as
    when the process dies there), the log takes no more records and a restart cuts the tail."""
    real_write, real_truncate = log_mod._write_all, os.ftruncate
    record = encode_record(2, b"x" * 50)
    for upto in range(len(record)):
        folder = tmp_path / f"w{upto}"
        log = SessionLog(folder)
        log.append(0, b"zero")
        log.append(1, b"one")

        def torn(fd, data, upto=upto):
            os.write(fd, data[:upto])
            raise OSError(errno.ENOSPC, "No space left on device")

        monkeypatch.setattr(log_mod, "_write_all", torn)
        if undo_fails:
            monkeypatch.setattr(log_mod.os, "ftruncate", lambda fd, n: (_ for _ in ()).throw(OSError(errno.EIO, "I/O error")))
        with pytest.raises(LogError, match="frame 2"):
            log.append(2, b"x" * 50)
        monkeypatch.setattr(log_mod, "_write_all", real_write)
        monkeypatch.setattr(log_mod.os, "ftruncate", real_truncate)
        if undo_fails:
            with pytest.raises(LogError, match="unusable"):
                log.append(2, b"x" * 50)
            log.close()
            log = SessionLog(folder)  # the restart
            assert log.read(repair=True) == {0: b"zero", 1: b"one"}
        log.append(2, b"x" * 50)
        log.close()
        assert SessionLog(folder).read() == {0: b"zero", 1: b"one", 2: b"x" * 50}, upto


def test_old_mcap_log_is_migrated(running, tmp_path, payload):
    """A session logged by an earlier version (MCAP segments, one killed mid-record) is migrated
    at open: the service resumes it from the right frame."""
    from mcap.writer import CompressionType, Writer

    r = running()
    token = r.service.registry.add("d1")
    folder = r.data / "sessions" / "old"
    folder.mkdir(parents=True)
    (folder / "session.json").write_text(json.dumps({"owner": "d1", "kind": "collection", "mission": {}}))
    with open(folder / "frames-0000.mcap", "wb") as f:
        w = Writer(f, use_chunking=False, compression=CompressionType.NONE)
        w.start(profile="aerotraj", library="aerotraj.cloud")
        ch = w.register_channel(topic="/aerotraj/frame_msg", message_encoding="msgpack", schema_id=0)
        for k in range(3):
            w.add_message(ch, log_time=k, data=pack(k, payload), publish_time=k, sequence=k)
        f.flush()
        f.truncate(f.tell() - 5)  # killed inside the last record
    with connect(r.url) as ws:
        assert hello(ws, "d1", token, "old")["last_seq"] == 1
        ws.send(pack(2, payload))
        assert until(ws, "ack")["seq"] == 2
        ws.send(protocol.pack({"type": "end", "last_seq": 2}))
        assert until(ws, "done")["summary"]["seqs"] == [0, 1, 2]
    assert (folder / "frames-0000.mcap.migrated").exists() and sorted(SessionLog(folder).read()) == [0, 1, 2]


# ------------------------------------------------------------------------------------------------
# The service with faults injected into its log writes.


def test_acked_frames_survive_torn_writes_and_restarts(running, tmp_path, monkeypatch, payload):
    """Fault injection at random points of the log's writes, on the real service: a write that
    fails part-way (disk full; the service rolls back and closes the connection), or one that is
    cut and never rolled back (the service dies there: stopped, restarted on the same folder).
    Every frame the drone saw acked reads back, and the final pipeline processed each frame once."""
    rng = random.Random(24)
    data, n = tmp_path / "data", 40
    real_write, real_truncate = log_mod._write_all, os.ftruncate
    faults = {"n": 0, "crash": 0, "enospc": 0}
    plan = {"arm": False}

    def faulty(fd, buf):
        if plan["arm"] and len(buf) > len(MAGIC) and rng.random() < 0.25:
            plan["arm"] = False
            os.write(fd, buf[: rng.randrange(len(buf))])
            faults["n"] += 1
            if rng.random() < 0.5:  # dies mid-write: the roll-back never happens
                faults["crash"] += 1
                plan["crashed"] = True
                monkeypatch.setattr(log_mod.os, "ftruncate", lambda fd, size: (_ for _ in ()).throw(OSError(errno.EIO, "killed")))
            else:
                faults["enospc"] += 1
            raise OSError(errno.ENOSPC, "No space left on device")
        real_write(fd, buf)

    monkeypatch.setattr(log_mod, "_write_all", faulty)
    r = running(data=data)
    token = r.service.registry.add("d1")
    acked: set[int] = set()
    rounds = 0
    while True:
        rounds += 1
        assert rounds < 200
        plan.update(arm=True, crashed=False)
        try:
            with connect(r.url) as ws:
                resume = hello(ws, "d1", token, "s")["last_seq"] + 1
                assert set(range(resume)) >= acked  # the service still has every frame it acked
                for seq in range(resume, n):
                    ws.send(pack(seq, payload))
                    while True:
                        m = recv(ws)
                        if m["type"] == "processed":
                            continue
                        if m["type"] == "error":  # the write failed: not acked, the service closes
                            assert m["code"] == "unavailable" and f"frame {seq} could not be logged" in m["message"], m
                            closed(ws)
                            raise ConnectionClosed(None, None)
                        assert m["type"] == "ack" and m["seq"] == seq, m
                        acked.add(m["seq"])
                        break
                plan["arm"] = False
                ws.send(protocol.pack({"type": "end", "last_seq": n - 1}))
                done = until(ws, "done", 60)
                break
        except ConnectionClosed:
            pass
        if plan["crashed"]:  # the service "died" in the write: a new one on the same folder
            monkeypatch.setattr(log_mod.os, "ftruncate", real_truncate)
            r.stop()
            r = running(data=data)
    assert faults["crash"] >= 2 and faults["enospc"] >= 2, faults
    assert acked == set(range(n))
    assert sorted(SessionLog(data / "sessions" / "s").read()) == list(range(n))
    assert done["summary"]["seqs"] == list(range(n))  # every frame once, in order, after all the restarts
    print(f"\nfault injections: {faults}, connections: {rounds}")


# ------------------------------------------------------------------------------------------------
# Invalid frames.


def _corrupt_step(payload: bytes) -> bytes:
    b = bytearray(payload)
    b[12:20] = np.float64(0.048).tobytes()
    return bytes(b)


BAD_FRAMES = {
    "seq": [{"seq": -1}, {"seq": "3"}, {"seq": True}, {"seq": 2**60}],
    "t": [{"t": float("nan")}, {"t": float("inf")}, {"t": -1.0}, {"t": "0"}],
    "captured_at": [{"captured_at": "yesterday"}, {"captured_at": float("nan")}],
    "sent_at": [{"sent_at": float("-inf")}],
    "enc_ms": [{"enc_ms": float("inf")}, {"enc_ms": -5.0}],
    "slam_session": [{"slam_session": -1}, {"slam_session": 1.5}],
    "payload": [{"payload": b"junk"}, {"payload": b""}],
    "gps": [{"gps": [1, 2]}, {"gps": [0.0, 1000.0, 8.0, 400.0, 2.0, 4.0, 0]}, {"gps": [0.0, 47.0, 8.0, float("inf"), 2.0, 4.0, 0]},
            {"gps": [0.0, 47.0, 8.0, 400.0, 2.0, 4.0, 7]}, {"gps": [0.0, 47.0, 8.0, 400.0, 2.0, 4.0, 0, 1e4, 0.0, 0.0, 0.05, 0.1]},
            {"gps": [0.0, 47.0, 8.0, 400.0, 2.0, 4.0, 0, 1.0, 0.0, 0.0, -0.05, 0.1]}, {"gps": [0.0, 47.0, 8.0, 400.0, 2.0, 4.0, 0, 1.0]}],
    "imu": [{"imu": b"abc"}, {"imu": np.full((1, 7), np.nan).tobytes()}, {"imu": [1, 2]}],
    "mount": [{"mount": [1.0] * 15}, {"mount": [float("nan")] * 16}],
    "pose_true": [{"pose_true": [0.0] * 3}],
    "take_off": [{"take_off": [0.0] * 7}, {"take_off": [float("nan")] * 8}],
    "leg": [{"leg": "x"}],
    "sensor": [{"sensor": 5}],
}


def test_invalid_frames_refused_naming_the_field_never_logged(running, payload, caplog):
    """Each bad field gets an error naming it (and the frame's seq), is logged once with the
    drone, and is neither logged nor processed; good frames around them are served."""
    caplog.set_level(logging.INFO, logger="aerotraj.cloud")
    r = running(ServiceConfig(pipelines=ECHO, max_strikes=1000))
    token = r.service.registry.add("d1")
    cases = [(name, o) for name, overrides in BAD_FRAMES.items() for o in overrides]
    cases.append(("payload", {"payload": _corrupt_step(payload)}))  # a changed header: the checksum says so
    with connect(r.url) as ws:
        assert hello(ws, "d1", token, "s")["type"] == "welcome"
        ws.send(pack(0, payload))
        assert until(ws, "ack")["seq"] == 0
        for name, override in cases:
            caplog.clear()
            ws.send(protocol.pack({**frame_msg(1, payload), **override}))
            m = recv(ws)
            while m["type"] == "processed":
                m = recv(ws)
            assert m["type"] == "error" and m["code"] == "bad_field" and m["message"].startswith(f"frame.{name}"), (name, m)
            if isinstance(override.get("seq"), int) and not isinstance(override.get("seq"), bool):
                assert m["seq"] == override["seq"]
            mine = [rec for rec in caplog.records if rec.name == "aerotraj.cloud" and "bad_field" in rec.getMessage()]
            assert len(mine) == 1 and "d1" in mine[0].getMessage() and f"frame.{name}" in mine[0].getMessage(), name
        ws.send(pack(1, payload))
        assert until(ws, "ack")["seq"] == 1
        ws.send(protocol.pack({"type": "end", "last_seq": 1}))
        assert until(ws, "done")["summary"]["seqs"] == [0, 1]
    assert sorted(r.logged("s")) == [0, 1]


def test_undecodable_payload_is_an_error_not_processed(running, payload):
    """A payload whose header and checksum hold but whose body does not decode is logged (it was
    acked) but answered with an error, never with "processed"."""
    from aerotraj.compress import codec

    header, _ = codec.Header.unpack(payload)
    bad = header.pack(codec.blob(b"\x28\xb5\x2f\xfd garbage"))  # a re-signed body that is not zstd
    r = running()
    token = r.service.registry.add("d1")
    with connect(r.url) as ws:
        assert hello(ws, "d1", token, "s")["type"] == "welcome"
        ws.send(pack(0, bad))
        got = [recv(ws), recv(ws)]
    assert (got[0]["type"], got[0]["seq"]) == ("ack", 0) and got[0]["lag"]["frames"] == 1  # the frame just queued
    assert got[1]["type"] == "error" and got[1]["code"] == "frame_skipped" and got[1]["seq"] == 0 and "CodecError" in got[1]["message"]


# ------------------------------------------------------------------------------------------------
# Paths.


ESCAPES = ["..", ".", "../x", "a/b", "/tmp/x", "a\\b", "x\n", "", "a" * 65, ".hidden", "a..b", "sessions/../.."]


def test_session_ids_cannot_leave_the_data_folder(running, tmp_path):
    r = running()
    token = r.service.registry.add("d1")
    before = sorted(p.name for p in r.data.iterdir())
    for sid in ESCAPES:
        with connect(r.url) as ws:
            m = hello(ws, "d1", token, sid)
            _, code = closed(ws)
        assert m["type"] == "error" and m["code"] == "bad_field" and "hello.session" in m["message"] and code == 1008, sid
    outside = tmp_path / "outside"
    outside.mkdir()
    (r.data / "sessions").mkdir(exist_ok=True)
    (r.data / "sessions" / "planted").symlink_to(outside)  # a link inside sessions/ pointing out
    with connect(r.url) as ws:
        assert hello(ws, "d1", token, "planted")["code"] == "bad_field"
    assert list(outside.iterdir()) == [] and sorted(p.name for p in r.data.iterdir()) == sorted(set(before) | {"sessions"})
    assert sorted(p.name for p in (r.data / "sessions").iterdir()) == ["planted"]
    for name in ("..", "a/b", "x.y", ""):
        with pytest.raises(Exception, match="drone_id"):
            r.service.registry.add(name)


@pytest.mark.skipif(not Path(AEROTRAJ).exists(), reason="the aerotraj script is not installed")
def test_fly_checks_its_inputs_first_and_simulates_only_once_the_session_is_accepted(monkeypatch):
    """`aerotraj fly`'s frames: bad inputs are refused before it connects, and a simulated flight is
    simulated only when its frames are asked for (after the hello was accepted), so that a refused
    session costs nothing."""
    import aerotraj.sim.flight as sim_flight
    from aerotraj.commands.cloud import _frames
    from aerotraj.errors import InputError

    class Flight:  # what `fly` gives, without the simulation
        def frames(self):
            return iter(())

        def __len__(self):
            return 0

    flown = []
    monkeypatch.setattr(sim_flight, "fly", lambda *args, **kwargs: flown.append(args) or Flight())
    with pytest.raises(InputError, match="duration"):
        _frames("small-rect", None, None, None, -1.0)
    with pytest.raises(InputError):
        _frames("no-such-scene", None, None, None, 0.2)
    make_frames, mission, problems = _frames("small-rect", None, None, None, 0.2)
    assert flown == [] and mission is None and problems == []
    frames, total = make_frames()
    assert len(flown) == 1 and list(frames) == [] and total == 0


def test_fly_session_dotdot_refused(tmp_path):
    """`aerotraj fly --session ..` against a real `aerotraj serve`: refused, one line, exit 2,
    nothing written beside drones.json."""
    from test_cloud import _free_port, _serve

    data, port = tmp_path / "data", _free_port()
    added = subprocess.run([AEROTRAJ, "serve", "--add-drone", "d1", "--data", str(data)], check=True, capture_output=True, text=True)
    (tmp_path / "token").write_text(added.stdout.strip().splitlines()[-1])
    bad = subprocess.run([AEROTRAJ, "serve", "--add-drone", "../evil", "--data", str(data)], capture_output=True, text=True)
    assert bad.returncode == 2 and "drone_id" in bad.stderr and "Traceback" not in bad.stderr
    proc = _serve(data, port, tmp_path / "serve.log")
    try:
        for sid in ("..", "../x"):
            done = subprocess.run([AEROTRAJ, "fly", "--server", f"ws://127.0.0.1:{port}", "--drone", "d1", "--token-file", str(tmp_path / "token"),
                                   "--session", sid, "--scene", "small-rect", "--duration", "0.2", "--as-fast-as-possible"],
                                  capture_output=True, text=True, timeout=300)
            assert done.returncode == 2 and "bad_field" in done.stderr and "hello.session" in done.stderr and "Traceback" not in done.stderr, done.stderr
    finally:
        import signal

        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
    assert sorted(p.name for p in data.iterdir()) in (["drones.json", "drones.json.lock"], ["drones.json", "drones.json.lock", "sessions"])
    assert not (data / "sessions").exists() or list((data / "sessions").iterdir()) == []


# ------------------------------------------------------------------------------------------------
# Credentials.


def _try(url, drone, token, session="s") -> str:
    with connect(url) as ws:
        m = hello(ws, drone, token, session)
    return m["type"] if m["type"] != "error" else m["code"]


def test_registry_changes_reach_the_running_service(running, tmp_path):
    """Another process (the CLI) re-keys, adds and removes drones: the running service follows at
    once; an unreadable registry file leaves it with the drones it had."""
    from aerotraj.cloud.auth import DroneRegistry

    r = running()
    old = r.service.registry.add("d1")
    assert _try(r.url, "d1", old) == "welcome"
    cli = DroneRegistry(r.data / "drones.json")  # as `aerotraj serve --add-drone` in another process
    new = cli.add("d1")
    assert _try(r.url, "d1", old) == "unauthenticated" and _try(r.url, "d1", new) == "welcome"
    t2 = cli.add("d2")
    assert _try(r.url, "d2", t2, "s2") == "welcome"
    removed = subprocess.run([AEROTRAJ, "serve", "--remove-drone", "d2", "--data", str(r.data)], capture_output=True, text=True)
    assert removed.returncode == 0, removed.stderr
    assert _try(r.url, "d2", t2, "s2") == "unauthenticated"
    again = subprocess.run([AEROTRAJ, "serve", "--remove-drone", "d2", "--data", str(r.data)], capture_output=True, text=True)
    assert again.returncode == 2 and "no such drone" in again.stderr
    (r.data / "drones.json").write_text("{ torn")
    assert _try(r.url, "d1", new) == "welcome"  # kept, not "no drones" and not "anyone"


def test_bad_hellos_do_not_stall_a_good_drone(running):
    """Four clients sending bad hellos: a connected drone's status round trips stay fast (scrypt
    runs off the event loop), and an address that keeps failing is refused without hashing."""
    r = running(ServiceConfig(pipelines=ECHO, rate_msgs_per_s=1000, rate_burst=1000))
    token = r.service.registry.add("good")
    stop, outcome = threading.Event(), {"unauthenticated": 0, "rate_limited": 0}
    lock = threading.Lock()

    def attacker():
        while not stop.is_set():
            try:
                code = _try(r.url, "good", "wrong-token")
            except Exception:  # noqa: BLE001 - closed under us
                continue
            with lock:
                outcome[code] = outcome.get(code, 0) + 1

    with connect(r.url) as ws:
        assert hello(ws, "good", token, "g")["type"] == "welcome"

        def round_trips(seconds: float) -> list[float]:
            out, end = [], time.monotonic() + seconds
            while time.monotonic() < end:
                t0 = time.perf_counter()
                ws.send(protocol.pack({"type": "status"}))
                assert until(ws, "status")["session"] == "g"
                out.append(time.perf_counter() - t0)
                time.sleep(0.01)
            return out

        quiet = round_trips(1.0)
        threads = [threading.Thread(target=attacker, daemon=True) for _ in range(4)]
        for t in threads:
            t.start()
        storm = round_trips(3.0)
        stop.set()
        for t in threads:
            t.join(10)
    print(f"\nstatus round trip, quiet: median {statistics.median(quiet) * 1e3:.1f} ms; with 4 bad-hello clients: "
          f"median {statistics.median(storm) * 1e3:.1f} ms, max {max(storm) * 1e3:.1f} ms; hellos {outcome}")
    assert max(storm) < 0.5
    assert outcome["rate_limited"] > outcome["unauthenticated"]  # hashed: only the burst and the refills
    assert outcome["unauthenticated"] <= 15


def test_hashing_runs_off_the_event_loop(running):
    """Without the per-address limit, every bad hello is hashed: still in the thread pool, so the
    good drone's round trips hold."""
    r = running(ServiceConfig(pipelines=ECHO, hello_failures_burst=10**6, rate_msgs_per_s=1000, rate_burst=1000))
    token = r.service.registry.add("good")
    stop, hashed = threading.Event(), [0]

    def attacker():
        while not stop.is_set():
            try:
                if _try(r.url, "good", "wrong-token") == "unauthenticated":
                    hashed[0] += 1
            except Exception:  # noqa: BLE001
                pass

    with connect(r.url) as ws:
        assert hello(ws, "good", token, "g")["type"] == "welcome"
        threads = [threading.Thread(target=attacker, daemon=True) for _ in range(4)]
        for t in threads:
            t.start()
        times, end = [], time.monotonic() + 3.0
        while time.monotonic() < end:
            t0 = time.perf_counter()
            ws.send(protocol.pack({"type": "status"}))
            until(ws, "status")
            times.append(time.perf_counter() - t0)
            time.sleep(0.01)
        stop.set()
        for t in threads:
            t.join(10)
    print(f"\nall bad hellos hashed ({hashed[0]} in 3 s): status round trip median {statistics.median(times) * 1e3:.1f} ms, "
          f"max {max(times) * 1e3:.1f} ms")
    assert hashed[0] >= 8 and max(times) < 0.5


# ------------------------------------------------------------------------------------------------
# Session lifecycle.


def test_finished_session_is_read_only_and_its_worker_exits(running, payload, caplog):
    caplog.set_level(logging.INFO)
    r = running()
    token = r.service.registry.add("d1")
    with connect(r.url) as ws:
        assert hello(ws, "d1", token, "s")["type"] == "welcome"
        worker = r.service.sessions["s"].worker
        for k in range(3):
            ws.send(pack(k, payload))
            until(ws, "ack")
        ws.send(protocol.pack({"type": "end", "last_seq": 2}))
        summary = until(ws, "done")["summary"]
    assert summary["seqs"] == [0, 1, 2]
    deadline = time.time() + 20
    while worker.is_alive() and time.time() < deadline:
        time.sleep(0.1)
    assert not worker.is_alive() and worker.exitcode == 0 and "s" not in r.service.sessions  # memory given back
    # Re-flying it does not hang: the client is told at once.
    t0 = time.monotonic()
    client = DroneClient(r.url, "d1", token, "s").start()
    try:
        assert not client.wait_connected(30)
        assert "finished" in client.failure and "new session id" in client.failure and time.monotonic() - t0 < 10
    finally:
        client.close()
    # Read-only on the wire: logged frames re-acked, a new one refused, `end` gives the summary again.
    for rr in (r, None):
        if rr is None:  # ... and after a restart
            r.stop()
            rr = running(data=r.data)
        with connect(rr.url) as ws:
            w = hello(ws, "d1", token, "s")
            assert w["type"] == "welcome" and w["finished"] and w["last_seq"] == 2
            ws.send(pack(1, payload))
            assert recv(ws) == {"v": 1, "type": "ack", "seq": 1}
            ws.send(protocol.pack({"type": "end", "last_seq": 2}))
            assert until(ws, "done")["summary"]["seqs"] == [0, 1, 2]
            ws.send(pack(3, payload))
            got, code = closed(ws)
        assert got[0]["code"] == "finished" and code == 1008
        assert "s" not in rr.service.sessions
    assert not [rec for rec in caplog.records if rec.levelno >= logging.ERROR], [rec.getMessage() for rec in caplog.records if rec.levelno >= logging.ERROR]


def test_open_session_limits(running, payload):
    r = running(ServiceConfig(pipelines=ECHO, max_sessions_per_drone=2, max_open_sessions=3))
    t1, t2 = r.service.registry.add("d1"), r.service.registry.add("d2")
    import contextlib

    with contextlib.ExitStack() as stack:
        socks = [stack.enter_context(connect(r.url)) for _ in range(3)]
        for ws, (drone, token, sid) in zip(socks, (("d1", t1, "a"), ("d1", t1, "b"), ("d2", t2, "c"))):
            assert hello(ws, drone, token, sid)["type"] == "welcome"
        with connect(r.url) as ws:
            m = hello(ws, "d1", t1, "x")
        assert m["code"] == "too_many_sessions" and "limit 2" in m["message"] and "a, b" in m["message"]
        with connect(r.url) as ws:
            m = hello(ws, "d2", t2, "y")
        assert m["code"] == "busy" and "limit max_open_sessions = 3" in m["message"]
        with connect(r.url) as ws:  # a reconnect to an open session is not a new one
            assert hello(ws, "d1", t1, "a")["type"] == "welcome"
        ws = socks[1]  # finishing one frees its slot
        ws.send(protocol.pack({"type": "end", "last_seq": -1}))
        until(ws, "done")
        with connect(r.url) as ws:
            assert hello(ws, "d1", t1, "x")["type"] == "welcome"


def test_reorder_buffer_limited_in_bytes(running, payload):
    r = running(ServiceConfig(pipelines=ECHO, max_pending_bytes=3 * len(pack(5, payload)) + 10, max_strikes=100))
    token = r.service.registry.add("d1")
    with connect(r.url) as ws:
        assert hello(ws, "d1", token, "s")["type"] == "welcome"
        for seq in (5, 6, 7):
            ws.send(pack(seq, payload))
        ws.send(pack(8, payload))
        m = recv(ws)
        assert m["code"] == "reorder_window" and "KiB" in m["message"] and m["seq"] == 8


# ------------------------------------------------------------------------------------------------
# The client.


def test_client_waits_for_welcome_and_gets_missed_commands():
    """After a reconnect the service may have "processed" notices in flight: the client reads up to
    the welcome (it used to take the first message for the welcome and fail with KeyError), and
    takes the pipeline's progress and the commands so far from it."""
    from websockets.asyncio.server import serve

    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()

    async def fake(ws):
        await ws.recv()
        await ws.send(protocol.pack({"type": "processed", "seq": 0}))
        cmd = {"type": "command", "cmd": "return_to_origin", "seq": 2, "reason": "drift"}
        await ws.send(protocol.pack({"type": "welcome", "session": "s", "last_seq": 4, "processed_seq": 3, "finished": False, "commands": [cmd]}))
        await ws.send(protocol.pack(cmd))  # the same command again: handed over once
        await ws.wait_closed()

    async def start():
        return await serve(fake, "127.0.0.1", 0)

    server = asyncio.run_coroutine_threadsafe(start(), loop).result(10)
    port = server.sockets[0].getsockname()[1]
    client = DroneClient(f"ws://127.0.0.1:{port}", "d1", "t", "s").start()
    try:
        assert client.wait_connected(10) and client.processed_seq == 3
        time.sleep(0.3)
        assert [c["cmd"] for c in client.poll_commands()] == ["return_to_origin"]
    finally:
        client.close()

        async def stop():
            server.close()
            await server.wait_closed()

        asyncio.run_coroutine_threadsafe(stop(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)


def test_client_rejected_frame_fails_finish_at_once(running, payload):
    r = running()
    token = r.service.registry.add("d1")
    client = DroneClient(r.url, "d1", token, "s").start()
    try:
        assert client.wait_connected(30)
        client.send_frame(frame_msg(0, payload))
        client.send_frame(frame_msg(1, payload, t=float("nan")))
        t0 = time.monotonic()
        with pytest.raises(Exception, match="rejected 1 frames .*frame.t"):
            client.finish(1, timeout=30)
        assert time.monotonic() - t0 < 10 and client.backlog == 0
    finally:
        client.close()
