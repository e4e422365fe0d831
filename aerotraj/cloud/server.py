"""The cloud service: authenticates drones, logs frames durably, runs one pipeline per session in
its own worker process, acknowledges, and sends commands back.

Guarantees: a frame is acked only after it is fsync'ed to the session log; frames are processed
exactly once and in sequence order (duplicates are re-acked, early ones wait for the gap); after a
restart the session's pipeline is rebuilt by replaying its log, so the final model equals an
uninterrupted run's. One bad client (no or wrong token, another drone's session, malformed or
oversized messages, floods) gets an error and its connection closed; the others are unaffected.
"""

from __future__ import annotations

import asyncio
import importlib
import json
import logging
import multiprocessing as mp
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from aerotraj.cloud import protocol
from aerotraj.cloud.auth import DroneRegistry, valid_id
from aerotraj.cloud.latency import LatencyStats
from aerotraj.cloud.log import SessionLog

log = logging.getLogger("aerotraj.cloud")

# WebSocket close codes (4000-4999 are the application's).
CLOSE_UNAUTHENTICATED, CLOSE_FORBIDDEN, CLOSE_POLICY, CLOSE_UNAVAILABLE = 4001, 4003, 1008, 1013
WORKER_START_TIMEOUT_S = 120.0


@dataclass
class ServiceConfig:
    max_message_bytes: int = 4 << 20
    max_strikes: int = 3  # malformed messages tolerated per connection
    rate_msgs_per_s: float = 100.0
    rate_burst: int = 300
    reorder_window: int = 256  # frames buffered while waiting for a missing sequence number
    # Session kind (named in hello) -> pipeline class "module:Class".
    pipelines: dict = field(default_factory=lambda: {
        "collection": "aerotraj.cloud.pipeline:ReconstructionPipeline",
        "recon": "aerotraj.cloud.pipeline:ReconCloudPipeline",
    })
    pipeline_config: dict = field(default_factory=dict)  # defaults under each session's mission settings


SERVER_ONLY_SETTINGS = frozenset({"rerun"})  # pipeline settings a drone's hello may not set


def _worker(pipeline_path: str, session_dir: str, config: dict, inbox, outbox) -> None:
    """Worker process: one pipeline, frames in sequence order."""
    import queue

    module, name = pipeline_path.split(":")
    pipeline = getattr(importlib.import_module(module), name)(Path(session_dir), config)
    outbox.put(("ready", {}, False))
    parent = mp.parent_process()
    while True:
        try:
            item = inbox.get(timeout=1.0)
        except queue.Empty:
            # A service killed with SIGKILL cannot stop its workers: don't outlive it.
            if parent is not None and not parent.is_alive():
                return
            continue
        if item[0] == "frame":
            _, raw, replay = item
            msg = protocol.unpack(raw)
            try:
                result = pipeline.process(msg)
            except Exception as exc:  # a frame the pipeline cannot use must not end the session
                result = {"seq": msg["seq"], "error": f"{type(exc).__name__}: {exc}"}
            outbox.put(("result", result, replay))
        elif item[0] == "finish":
            outbox.put(("done", pipeline.finish(), False))
        else:
            return


class Session:
    def __init__(self, service: "CloudService", session_id: str, owner: str, kind: str, mission: dict):
        self.id, self.owner, self.service, self.kind = session_id, owner, service, kind
        self.dir = service.data_dir / "sessions" / session_id
        self.log = SessionLog(self.dir)
        self.stats = LatencyStats()
        self.connection = None
        self.received_at: dict[int, float] = {}
        self.pending: dict[int, bytes] = {}
        self.processed = 0
        self.errors: list[str] = []
        self.commands: list[dict] = []
        self.last_status: dict = {}
        self.done: asyncio.Future | None = None
        self.loop = asyncio.get_running_loop()
        self.ready = self.loop.create_future()  # set when the worker has built its pipeline
        ctx = mp.get_context("spawn")
        self.inbox, self.outbox = ctx.Queue(), ctx.Queue()
        self.worker = ctx.Process(
            target=_worker,
            args=(service.config.pipelines[kind], str(self.dir), {**service.config.pipeline_config, **mission}, self.inbox, self.outbox),
            daemon=True,
        )
        self.worker.start()
        threading.Thread(target=self._drain, daemon=True).start()
        logged = self.log.read()
        for seq in sorted(logged):
            self.inbox.put(("frame", logged[seq], True))
        self.last_seq = max(logged, default=-1)

    def _drain(self) -> None:
        import queue

        while True:
            try:
                item = self.outbox.get(timeout=1.0)
            except queue.Empty:
                if not self.worker.is_alive():
                    # The pipeline process died (crash, OOM kill): fail the session loudly.
                    reason = f"pipeline worker exited with code {self.worker.exitcode}"
                    log.error("session %s: %s", self.id, reason)
                    self.loop.call_soon_threadsafe(self._on_result, "done", {"error": reason}, False)
                    return
                continue
            except (EOFError, OSError):
                return
            self.loop.call_soon_threadsafe(self._on_result, *item)
            if item[0] == "done":
                return

    def _on_result(self, kind: str, result: dict, replay: bool) -> None:
        if kind == "ready":
            if not self.ready.done():
                self.ready.set_result(True)
            return
        if kind == "done":
            if not self.ready.done():
                self.ready.set_exception(RuntimeError(result.get("error", "pipeline worker ended")))
            if self.done is not None and not self.done.done():
                self.done.set_result(result)
            return
        self.processed += 1
        if "error" in result:
            self.errors.append(result["error"])
            log.warning("session %s frame %s skipped: %s", self.id, result.get("seq"), result["error"])
        self.last_status = {k: v for k, v in result.items() if k in ("seq", "drift", "session_index")}
        if replay:
            return
        now = time.time()
        seq = result.get("seq")
        msg_times = self.received_at.pop(seq, None)
        if msg_times is not None:
            captured_at, sent_at, received_at, enc_ms = msg_times
            self.stats.add("compression", enc_ms)
            self.stats.add("network", (received_at - sent_at) * 1e3)
            self.stats.add("end_to_end", (now - captured_at) * 1e3)
        for stage in ("decompression", "reconstruction"):
            if f"{stage}_ms" in result:
                self.stats.add(stage, result[f"{stage}_ms"])
        if self.connection is not None:
            # Lets the drone see how far behind the cloud is (its flight loop paces on this).
            asyncio.ensure_future(self._send(protocol.pack({"type": "processed", "seq": seq})))
        if result.get("command"):
            cmd = {"type": "command", **result["command"], "seq": seq}
            self.commands.append(cmd)
            if self.connection is not None:
                asyncio.ensure_future(self._send(protocol.pack(cmd)))

    async def _send(self, data: bytes) -> None:
        try:
            await self.connection.send(data)
        except Exception:  # the drone reconnects and asks for status; commands stay in self.commands
            pass

    def accept(self, raw: bytes, msg: dict) -> list[int]:
        """Log and queue a frame (and any buffered successors); returns the seqs now durable."""
        seq = msg["seq"]
        if seq <= self.last_seq:
            return [seq]  # duplicate: already durable, ack again, never reprocess
        if seq > self.last_seq + 1:
            if len(self.pending) >= self.service.config.reorder_window:
                raise protocol.ProtocolError("reorder_window", f"frame {seq} is too far ahead of {self.last_seq + 1}")
            self.pending[seq] = raw
            return []
        self.received_at[seq] = (msg.get("captured_at", msg["sent_at"]), msg["sent_at"], time.time(), msg.get("enc_ms", 0.0))
        acked = []
        while True:
            # The pipeline may start before the fsync: its state dies with the service anyway, and
            # the ack (what the drone relies on) still waits for the log.
            self.inbox.put(("frame", raw, False))
            self.log.append(seq, raw, int(msg["t"] * 1e9))
            self.last_seq = seq
            acked.append(seq)
            raw = self.pending.pop(seq + 1, None)
            if raw is None:
                return acked
            seq += 1
            msg = protocol.unpack(raw)
            self.received_at[seq] = (msg.get("captured_at", msg["sent_at"]), msg["sent_at"], time.time(), msg.get("enc_ms", 0.0))

    def status(self) -> dict:
        return {
            "type": "status",
            "session": self.id,
            "last_seq": self.last_seq,
            "processed": self.processed,
            "skipped": len(self.errors),
            "latency_ms": self.stats.summary(),
            "commands": self.commands,
            **self.last_status,
        }

    async def finish(self) -> dict:
        self.done = self.loop.create_future()
        self.inbox.put(("finish",))
        summary = await self.done
        return {**summary, "latency_ms": self.stats.summary(), "latency_samples_ms": self.stats.samples(),
                "commands": self.commands, "skipped": len(self.errors)}

    def close(self) -> None:
        self.inbox.put(("stop",))
        self.worker.join(timeout=10)
        if self.worker.is_alive():
            self.worker.terminate()
        self.log.close()


class _Bucket:
    """Token bucket: rate messages per second with a burst allowance."""

    def __init__(self, rate: float, burst: int):
        self.rate, self.burst, self.tokens, self.t = rate, burst, float(burst), time.monotonic()

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1:
            self.tokens -= 1
            return True
        return False


class CloudService:
    def __init__(self, data_dir: Path, config: ServiceConfig | None = None):
        self.data_dir = Path(data_dir)
        self.config = config or ServiceConfig()
        self.registry = DroneRegistry(self.data_dir / "drones.json")
        self.sessions: dict[str, Session] = {}
        self._server = None

    async def start(self, host: str = "127.0.0.1", port: int = 0, ssl=None) -> int:
        from websockets.asyncio.server import serve

        self._server = await serve(self._handle, host, port, ssl=ssl, max_size=self.config.max_message_bytes, compression=None)
        return self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        for s in self.sessions.values():
            s.close()
        self.sessions.clear()

    def _record_of(self, session_id: str) -> dict | None:
        """Owner, kind and mission settings of a session that exists on disk."""
        path = self.data_dir / "sessions" / session_id / "session.json"
        return json.loads(path.read_text()) if path.exists() else None

    async def _refuse(self, ws, code: str, message: str, close_code: int) -> None:
        try:
            await ws.send(protocol.pack({"type": "error", "code": code, "message": message}))
            await ws.close(close_code, code)
        except Exception:
            pass

    async def _hello(self, ws) -> Session | None:
        try:
            raw = await asyncio.wait_for(ws.recv(), protocol.HELLO_TIMEOUT_S)
            msg = protocol.unpack(raw)
        except protocol.ProtocolError as exc:
            await self._refuse(ws, exc.code, str(exc), CLOSE_UNAUTHENTICATED)
            return None
        except Exception:
            await self._refuse(ws, "no_hello", "send hello first", CLOSE_UNAUTHENTICATED)
            return None
        if msg["type"] != "hello":
            await self._refuse(ws, "unauthenticated", "the first message must be hello", CLOSE_UNAUTHENTICATED)
            return None
        drone, session_id = msg["drone_id"], msg["session"]
        if not self.registry.verify(drone, msg["token"]):
            log.warning("refused drone %r: bad credentials", drone)  # never log the token
            await self._refuse(ws, "unauthenticated", "unknown drone or wrong token", CLOSE_UNAUTHENTICATED)
            return None
        if not valid_id(session_id):
            await self._refuse(ws, "bad_field", "session: 1-64 letters, digits, '_', '.', '-'", CLOSE_POLICY)
            return None
        record = self._record_of(session_id)
        owner = record["owner"] if record else None
        if owner is not None and owner != drone:
            log.warning("refused drone %r: session %r belongs to another drone", drone, session_id)
            await self._refuse(ws, "forbidden", "this session belongs to another drone", CLOSE_FORBIDDEN)
            return None
        session = self.sessions.get(session_id)
        if session is None:
            if record is None:
                kind, mission = msg.get("kind", "collection"), msg.get("mission", {})
                if kind not in self.config.pipelines or not isinstance(mission, dict):
                    await self._refuse(ws, "bad_field", f"hello.kind must be one of {sorted(self.config.pipelines)}, hello.mission a map", CLOSE_POLICY)
                    return None
                # Where a session writes its live view is the operator's choice, not the drone's:
                # a drone naming a file path would write anywhere on the server.
                mission = {k: v for k, v in mission.items() if k not in SERVER_ONLY_SETTINGS}
                record = {"owner": drone, "kind": kind, "mission": mission}
                folder = self.data_dir / "sessions" / session_id
                folder.mkdir(parents=True, exist_ok=True)
                (folder / "session.json").write_text(json.dumps(record))
            session = self.sessions[session_id] = Session(self, session_id, drone, record["kind"], record["mission"])
        if session.connection is not None:
            await self._refuse(session.connection, "replaced", "a newer connection took over this session", CLOSE_POLICY)
        session.connection = ws
        try:
            # Welcome only once the pipeline runs, so the first frames don't wait on its start-up.
            await asyncio.wait_for(asyncio.shield(session.ready), WORKER_START_TIMEOUT_S)
        except Exception:
            await self._refuse(ws, "unavailable", "the session's pipeline did not start", CLOSE_UNAVAILABLE)
            return None
        await ws.send(protocol.pack({"type": "welcome", "session": session_id, "last_seq": session.last_seq}))
        return session

    async def _handle(self, ws) -> None:
        session = await self._hello(ws)
        if session is None:
            return
        bucket, strikes = _Bucket(self.config.rate_msgs_per_s, self.config.rate_burst), 0
        try:
            async for raw in ws:
                if not bucket.take():
                    await self._refuse(ws, "rate_limited", f"more than {self.config.rate_msgs_per_s:g} messages/s", CLOSE_POLICY)
                    return
                try:
                    msg = protocol.unpack(raw)
                    if msg["type"] == "frame":
                        for seq in session.accept(raw, msg):
                            await ws.send(protocol.pack({"type": "ack", "seq": seq}))
                    elif msg["type"] == "status":
                        await ws.send(protocol.pack(session.status()))
                    elif msg["type"] == "end":
                        if msg["last_seq"] != session.last_seq:
                            raise protocol.ProtocolError("incomplete", f"end at {msg['last_seq']} but frames up to {session.last_seq} are logged")
                        await ws.send(protocol.pack({"type": "done", "summary": await session.finish()}))
                    else:
                        raise protocol.ProtocolError("unexpected", f"{msg['type']} is not valid after hello")
                except protocol.ProtocolError as exc:
                    strikes += 1
                    await ws.send(protocol.pack({"type": "error", "code": exc.code, "message": str(exc)}))
                    if strikes >= self.config.max_strikes:
                        await ws.close(CLOSE_POLICY, "too many bad messages")
                        return
        except Exception as exc:  # connection dropped, oversized message (1009), ...
            log.info("session %s connection ended: %s", session.id, type(exc).__name__)
        finally:
            if session.connection is ws:
                session.connection = None
