"""The cloud service: authenticates drones, logs frames durably, runs one pipeline per session in
its own worker process, acknowledges, and sends commands back.

Guarantees: every field of a frame is checked (aerotraj.cloud.validate) before anything is acked,
logged or processed; a frame is acked only after its checksummed record is fsync'ed to the
session log (aerotraj.cloud.log), and reaches the pipeline only after that; frames are processed
exactly once and in sequence order (duplicates are re-acked, early ones wait for the gap, within
a frame and a byte budget); after a restart the session's pipeline is rebuilt by replaying its
log, so the final model equals an uninterrupted run's. One bad client (no or wrong token, another
drone's session, a session id that is not a plain name, malformed or oversized messages, floods)
gets an error naming the reason, logged once with the drone, and its connection closed; the
others are unaffected. Token checks (scrypt) run off the event loop, at most a few at a time per
address, and an address whose hellos keep failing is refused for a while without hashing.

Session lifecycle: a session's worker is forked from a server process that has the pipelines'
libraries imported (aerotraj.cloud.session.worker_context; started with the service, so that its
imports never hold up a session's start), so the workers share those pages. A finished
session's worker process exits; the session is then read-only (frames it logged are re-acked, new
ones refused, `end` returns the stored summary), so a drone that lost the `done` on a reconnect
still gets it. Open sessions are limited per drone and in all.

Backpressure and admission: every ack and "processed" carries the session's lag (protocol.Lag),
`behind` once its oldest unprocessed frame has waited longer than `max_lag_s`; the drone is
expected to send fewer frames then (aerotraj.drone.KeepUp). While any session is behind, new
sessions are refused as "busy" with a time to retry (the drone client waits and retries: a queue
at the door, rather than one more session slowing every other). Bytes held in memory (frames
waiting for a pipeline or for a gap) are limited per drone and in all; a frame past a limit is
refused as "backlog_full", not acked, for the drone to resend (no strike against it). At most
`max_finishing` sessions build their models at once (a session's peak memory is there); a later
`end` waits its turn.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from aerotraj.cloud import protocol
from aerotraj.cloud.protocol import CLOSE_FORBIDDEN, CLOSE_POLICY, CLOSE_UNAUTHENTICATED, CLOSE_UNAVAILABLE, Overloaded
from aerotraj.cloud.auth import ID_RULE, DroneRegistry, valid_id
from aerotraj.cloud.log import LogError
from aerotraj.cloud.session import WORKER_PRELOAD, FinishedSession, Session, WriteFailed, start_worker_server, write_json
from aerotraj.cloud.validate import check_frame
from aerotraj.errors import require

log = logging.getLogger("aerotraj.cloud")

WORKER_START_TIMEOUT_S = 120.0


@dataclass
class ServiceConfig:
    max_message_bytes: int = 4 << 20
    max_strikes: int = 3  # malformed messages tolerated per connection
    rate_msgs_per_s: float = 100.0
    rate_burst: int = 300
    reorder_window: int = 256  # frames buffered while waiting for a missing sequence number
    max_pending_bytes: int = 64 << 20  # ... and their bytes, per session
    max_open_sessions: int = 16  # sessions with a running pipeline, all drones together
    max_sessions_per_drone: int = 4
    max_lag_s: float = 1.0  # a session whose oldest unprocessed frame waited longer is behind
    busy_retry_s: float = 5.0  # a drone refused as busy hellos again after this (each hello costs a token check)
    max_buffered_bytes_per_drone: int = 256 << 20  # frames in memory (waiting for a pipeline or a gap), a drone's sessions together
    max_buffered_bytes: int = 1 << 30  # ... all drones together
    # Sessions building their models at once; the others' `end` waits its turn. Building one (the
    # refinement, the kept frames placed, the model) is a core's work and most of a session's peak
    # memory, so drones that land together do not all peak together.
    max_finishing: int = 2
    auth_threads: int = 4  # scrypt checks at once (each ~0.1 s of one core)
    hello_inflight_per_address: int = 2  # token checks at once from one address; more wait
    hello_failures_burst: int = 5  # failed hellos an address may make before it is refused ...
    hello_failures_per_s: float = 0.5  # ... regaining one this often
    # Session kind (named in hello) -> pipeline class "module:Class".
    pipelines: dict = field(default_factory=lambda: {
        "collection": "aerotraj.cloud.pipeline:ReconstructionPipeline",
        "recon": "aerotraj.cloud.pipeline:ReconCloudPipeline",
    })
    pipeline_config: dict = field(default_factory=dict)  # defaults under each session's mission settings
    # The module the session workers' fork server imports once (the pipelines' libraries, shared by
    # every worker); a service running other pipelines names theirs.
    worker_preload: str = WORKER_PRELOAD


SERVER_ONLY_SETTINGS = frozenset({"rerun"})  # pipeline settings a drone's hello may not set


class _Bucket:
    """Token bucket: rate messages per second with a burst allowance."""

    def __init__(self, rate: float, burst: int):
        self.rate, self.burst, self.tokens, self.t = rate, burst, float(burst), time.monotonic()

    def _refill(self) -> None:
        now = time.monotonic()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now

    def take(self) -> bool:
        self._refill()
        if self.tokens >= 1:
            self.tokens -= 1
            return True
        return False

    def peek(self) -> bool:
        self._refill()
        return self.tokens >= 1


class _Gate:
    """Per remote address: token checks in flight (a semaphore) and failed hellos (a bucket)."""

    def __init__(self, config: ServiceConfig):
        self.checks = asyncio.Semaphore(config.hello_inflight_per_address)
        self.failures = _Bucket(config.hello_failures_per_s, config.hello_failures_burst)
        self.waiting = 0


class CloudService:
    def __init__(self, data_dir: Path, config: ServiceConfig | None = None):
        self.data_dir = Path(data_dir)
        self.config = config or ServiceConfig()
        self.registry = DroneRegistry(self.data_dir / "drones.json")
        self.sessions: dict[str, Session] = {}
        self._server = None
        self._auth = ThreadPoolExecutor(max_workers=self.config.auth_threads, thread_name_prefix="aerotraj-auth")
        self._gates: dict[str, _Gate] = {}
        require(self.config.max_finishing >= 1, "max_finishing", self.config.max_finishing, "must be at least 1 (sessions building their models at once)")
        self.finishing = asyncio.Semaphore(self.config.max_finishing)

    async def start(self, host: str = "127.0.0.1", port: int = 0, ssl=None) -> int:
        from websockets.asyncio.server import serve

        await asyncio.get_running_loop().run_in_executor(None, start_worker_server, self.config.worker_preload)
        self._server = await serve(self._handle, host, port, ssl=ssl, max_size=self.config.max_message_bytes, compression=None)
        return self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        for s in list(self.sessions.values()):
            try:
                s.close()
            except Exception as exc:  # noqa: BLE001 - one session's trouble must not leave the others open
                log.error("session %s: closing failed: %s", s.id, exc)
        self.sessions.clear()
        self._auth.shutdown(wait=False, cancel_futures=True)

    def _drop(self, session: Session) -> None:
        if self.sessions.get(session.id) is session:
            del self.sessions[session.id]

    def check_buffers(self, session: Session, seq: int, size: int) -> None:
        """Overloaded if frame `seq` (`size` bytes) would take the drone's or the service's buffered
        bytes past their limit (a frame when nothing is buffered always fits)."""
        cfg, mib = self.config, lambda n: f"{n / (1 << 20):.1f} MiB" if n >= 1 << 20 else f"{n / 1024:.1f} KiB"
        mine = sum(s.buffered_bytes for s in self.sessions.values() if s.owner == session.owner)
        total = sum(s.buffered_bytes for s in self.sessions.values())
        for held, limit, name, whose in ((mine, cfg.max_buffered_bytes_per_drone, "max_buffered_bytes_per_drone", f"drone {session.owner}'s sessions hold"),
                                         (total, cfg.max_buffered_bytes, "max_buffered_bytes", "the service holds")):
            if held and held + size > limit:
                raise Overloaded(f"frame {seq} not accepted: {whose} {mib(held)} of frames waiting for their pipelines "
                                 f"(limit {name} = {mib(limit)}); resend it when the lag falls", retry_after_s=cfg.max_lag_s / 2)

    def _behind(self) -> str | None:
        """Why the service cannot take a new session now (a session behind), or None."""
        for s in self.sessions.values():
            lag = s.lag()
            if lag.behind:
                return (f"the service is behind: session {s.id} has {lag.frames} frames waiting, the oldest for {lag.age_s:.1f} s "
                        f"(limit max_lag_s = {self.config.max_lag_s:g} s); retry later")
        return None

    def session_dir(self, session_id: str) -> Path | None:
        """DATA/sessions/<id>, or None if the id is not a plain name or the path leaves that folder
        (a `..`, a separator, a symlink planted inside)."""
        if not valid_id(session_id):
            return None
        root = (self.data_dir / "sessions").resolve()
        path = (root / session_id).resolve()
        return path if path.parent == root and path.name == session_id else None

    @staticmethod
    def _record_of(folder: Path) -> dict | None:
        """Owner, kind and mission settings of a session that exists on disk."""
        path = folder / "session.json"
        return json.loads(path.read_text()) if path.exists() else None

    async def _refuse(self, ws, code: str, message: str, close_code: int, drone: str | None = None, **extra) -> None:
        """Send an error (with `extra` fields) and close; logged once here, with the drone (as claimed) and the address."""
        addr = getattr(ws, "remote_address", None)
        log.warning("refused drone %r from %s: %s: %s", drone, addr[0] if addr else "?", code, message)
        try:
            await ws.send(protocol.pack({"type": "error", "code": code, "message": message, **extra}))
            await ws.close(close_code, code)
        except Exception:
            pass

    def _gate(self, addr: str) -> _Gate:
        gate = self._gates.get(addr)
        if gate is None:
            if len(self._gates) > 10_000:  # forget addresses with nothing against them
                for a in [a for a, g in self._gates.items() if not g.waiting and g.failures.tokens >= g.failures.burst]:
                    del self._gates[a]
            gate = self._gates[addr] = _Gate(self.config)
        return gate

    async def _authenticate(self, ws, drone: str, token) -> bool:
        addr = (getattr(ws, "remote_address", None) or ("?",))[0]
        gate = self._gate(addr)
        if not gate.failures.peek():
            await self._refuse(ws, "rate_limited", "too many failed hellos from this address; wait and retry", CLOSE_POLICY, drone)
            return False
        gate.waiting += 1
        try:
            async with gate.checks:  # scrypt in the thread pool: the event loop keeps serving
                ok = await asyncio.get_running_loop().run_in_executor(self._auth, self.registry.verify, drone, token)
        finally:
            gate.waiting -= 1
        if not ok:
            gate.failures.take()
            await self._refuse(ws, "unauthenticated", "unknown drone or wrong token", CLOSE_UNAUTHENTICATED, drone)  # never log the token
        return ok

    async def _hello(self, ws) -> Session | FinishedSession | None:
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
        if not valid_id(drone):
            await self._refuse(ws, "bad_field", f"hello.drone_id: {ID_RULE}", CLOSE_UNAUTHENTICATED, drone[:80])
            return None
        if not await self._authenticate(ws, drone, msg["token"]):
            return None
        folder = self.session_dir(session_id)
        if folder is None:
            await self._refuse(ws, "bad_field", f"hello.session {session_id[:80]!r}: {ID_RULE}", CLOSE_POLICY, drone)
            return None
        try:
            record = self._record_of(folder)
        except (OSError, ValueError) as exc:
            await self._refuse(ws, "unavailable", f"session {session_id}: unreadable record ({exc})", CLOSE_UNAVAILABLE, drone)
            return None
        owner = record["owner"] if record else None
        if owner is not None and owner != drone:
            await self._refuse(ws, "forbidden", "this session belongs to another drone", CLOSE_FORBIDDEN, drone)
            return None
        session = self.sessions.get(session_id)
        if session is None and record is not None and record.get("finished"):
            session = FinishedSession(session_id, drone, folder, record)
        elif session is None:
            session = await self._open(ws, drone, session_id, folder, record, msg)
            if session is None:
                return None
        try:
            # Welcome only once the pipeline runs, so the first frames don't wait on its start-up.
            await asyncio.wait_for(asyncio.shield(session.ready), WORKER_START_TIMEOUT_S)
        except Exception:
            await self._refuse(ws, "unavailable", "the session's pipeline did not start", CLOSE_UNAVAILABLE, drone)
            return None
        # The welcome goes first: nothing of this session reaches the new connection before it.
        # It carries how far the pipeline is and the commands so far (a reconnect may have missed some).
        await ws.send(protocol.pack({"type": "welcome", "session": session_id, "last_seq": session.last_seq,
                                     "processed_seq": session.processed_seq, "finished": session.finished,
                                     "commands": session.commands}))
        old, session.connection = session.connection, ws
        if old is not None and old is not ws:
            await self._refuse(old, "replaced", "a newer connection took over this session", CLOSE_POLICY, drone)
        return session

    async def _open(self, ws, drone: str, session_id: str, folder: Path, record: dict | None, msg: dict) -> Session | None:
        """Start a session's pipeline (a new session, or one whose log is replayed), within the limits."""
        cfg = self.config
        running = list(self.sessions.values())
        mine = [s.id for s in running if s.owner == drone]
        if len(mine) >= cfg.max_sessions_per_drone:
            await self._refuse(ws, "too_many_sessions", f"drone {drone} has {len(mine)} open sessions ({', '.join(sorted(mine))}; "
                               f"limit {cfg.max_sessions_per_drone}): end one first", CLOSE_POLICY, drone)
            return None
        if len(running) >= cfg.max_open_sessions:
            await self._refuse(ws, "busy", f"the service runs {len(running)} sessions (limit max_open_sessions = {cfg.max_open_sessions}); "
                               "retry later", CLOSE_UNAVAILABLE, drone, retry_after_s=cfg.busy_retry_s)
            return None
        if (behind := self._behind()) is not None:
            await self._refuse(ws, "busy", behind, CLOSE_UNAVAILABLE, drone, retry_after_s=cfg.busy_retry_s)
            return None
        if record is None:
            kind, mission = msg.get("kind", "collection"), msg.get("mission", {})
            if not isinstance(kind, str) or kind not in cfg.pipelines or not isinstance(mission, dict):
                await self._refuse(ws, "bad_field", f"hello.kind must be one of {sorted(cfg.pipelines)}, hello.mission a map", CLOSE_POLICY, drone)
                return None
            # Where a session writes its live view is the operator's choice, not the drone's:
            # a drone naming a file path would write anywhere on the server.
            mission = {k: v for k, v in mission.items() if k not in SERVER_ONLY_SETTINGS}
            record = {"owner": drone, "kind": kind, "mission": mission}
            folder.mkdir(parents=True, exist_ok=True)
            write_json(folder / "session.json", record)
        try:
            session = Session(self, session_id, drone, record["kind"], record["mission"], folder)
        except LogError as exc:
            log.error("session %s: %s", session_id, exc)
            await self._refuse(ws, "unavailable", f"session {session_id}: its log cannot be read ({exc})", CLOSE_UNAVAILABLE, drone)
            return None
        self.sessions[session_id] = session
        return session

    @staticmethod
    async def _ack(ws, session, seqs: list[int]) -> None:
        """Ack frames now durable, each with the session's lag (none for a finished session)."""
        for s in seqs:
            session.overloaded = False
            lag = session.lag()
            await ws.send(protocol.pack({"type": "ack", "seq": s, **({"lag": lag.to_wire()} if lag is not None else {})}))

    async def _handle(self, ws) -> None:
        session = await self._hello(ws)
        if session is None:
            return
        bucket, strikes = _Bucket(self.config.rate_msgs_per_s, self.config.rate_burst), 0
        try:
            async for raw in ws:
                if not bucket.take():
                    await self._refuse(ws, "rate_limited", f"more than {self.config.rate_msgs_per_s:g} messages/s", CLOSE_POLICY, session.owner)
                    return
                seq = None
                try:
                    msg = protocol.unpack(raw)
                    if msg["type"] == "frame":
                        seq = msg["seq"]
                        timing = check_frame(msg, self.config.max_message_bytes)
                        try:
                            acked = session.accept(raw, msg, timing)
                        except WriteFailed as exc:
                            await self._ack(ws, session, exc.acked)
                            await self._refuse(ws, "unavailable", f"frame {seq} could not be logged ({exc.reason}); reconnect and resend",
                                               CLOSE_UNAVAILABLE, session.owner)
                            return
                        await self._ack(ws, session, acked)
                    elif msg["type"] == "status":
                        await ws.send(protocol.pack(session.status()))
                    elif msg["type"] == "end":
                        if msg["last_seq"] != session.last_seq:
                            raise protocol.ProtocolError("incomplete", f"end at {msg['last_seq']} but frames up to {session.last_seq} are logged")
                        summary = await session.finish()
                        await ws.send(protocol.pack({"type": "done", "summary": summary}))
                        if "error" not in summary and not session.finished:
                            finished = FinishedSession(session.id, session.owner, session.dir, self._record_of(session.dir))
                            finished.connection, session = ws, finished
                    else:
                        raise protocol.ProtocolError("unexpected", f"{msg['type']} is not valid after hello")
                except Overloaded as exc:  # the service's limit, not the drone's fault: no strike
                    if not session.overloaded:
                        log.warning("drone %s session %s: %s", session.owner, session.id, exc)
                    session.overloaded = True
                    await ws.send(protocol.pack({"type": "error", "code": exc.code, "message": str(exc), "seq": seq,
                                                 "retry_after_s": exc.retry_after_s}))
                except protocol.ProtocolError as exc:
                    strikes += 1
                    fatal = exc.code == "finished" or strikes >= self.config.max_strikes
                    log.warning("drone %s session %s: %s: %s%s", session.owner, session.id, exc.code, exc, "; closing" if fatal else "")
                    error = {"type": "error", "code": exc.code, "message": str(exc)}
                    if isinstance(seq, int) and not isinstance(seq, bool):
                        error["seq"] = seq
                    await ws.send(protocol.pack(error))
                    if fatal:
                        await ws.close(CLOSE_POLICY, exc.code if exc.code == "finished" else "too many bad messages")
                        return
        except Exception as exc:  # connection dropped, oversized message (1009), ...
            log.info("drone %s session %s: connection ended: %s", session.owner, session.id, type(exc).__name__)
        finally:
            if session.connection is ws:
                session.connection = None
