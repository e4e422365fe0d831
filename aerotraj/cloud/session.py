"""One drone session inside the cloud service: its worker process running the session's pipeline
(aerotraj.cloud.pipeline), the durable log every frame is written to before it is acked, the
reordering of early frames, the results and commands sent back, the session's lag (frames logged
but not yet processed: aerotraj.cloud.protocol.Lag, sent with every ack and "processed", sampled
over the flight for the report), and the read-only view of a finished session. The service
(aerotraj.cloud.server) authenticates, routes and admits; this holds a session's state.
"""

from __future__ import annotations

import asyncio
import collections
import importlib
import json
import logging
import multiprocessing as mp
import os
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from aerotraj.cloud import protocol
from aerotraj.cloud.protocol import CLOSE_UNAVAILABLE, Lag
from aerotraj.cloud.latency import LatencyStats
from aerotraj.cloud.log import LogError, SessionLog

if TYPE_CHECKING:
    from aerotraj.cloud.server import CloudService

log = logging.getLogger("aerotraj.cloud")
STOP_GRACE_S = 2.0  # s a closing session's worker gets to finish its frame
RATE_SMOOTHING = 0.2  # weight of the newest frame in the pipeline's time per frame
WORKER_PRELOAD = "aerotraj.cloud.preload"


def worker_context(preload: str = WORKER_PRELOAD):
    """Where session workers come from: a fork server that imported their libraries once
    (`preload`, by default aerotraj.cloud.preload), so that the workers share those pages instead
    of each importing a copy. Not a plain fork of the service, whose threads (its event loop, the
    token checks, the result readers) make forking it unsafe."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload([preload])  # read when the server starts, the first time a worker is asked for (once a process)
    return ctx


def _nothing() -> None:
    """A worker with nothing to do (start_worker_server)."""


def start_worker_server(preload: str = WORKER_PRELOAD) -> None:
    """Start the workers' fork server and wait until it has imported their libraries (its first
    fork waits for that), so that no session's start, on the service's event loop, waits for it."""
    process = worker_context(preload).Process(target=_nothing)
    process.start()
    process.join()


def _worker(pipeline_path: str, session_dir: str, config: dict, inbox, outbox) -> None:
    """Worker process: one pipeline, frames in sequence order; exits after `finish`."""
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
            try:
                summary = pipeline.finish()
            except Exception as exc:  # noqa: BLE001 - reported to the drone, not a dead worker
                summary = {"error": f"finishing the session failed: {type(exc).__name__}: {exc}"}
            outbox.put(("done", summary, False))
            outbox.close()
            outbox.join_thread()
            return  # the session is over: give its memory back
        else:
            return


class WriteFailed(Exception):
    def __init__(self, acked: list[int], reason: str):
        self.acked, self.reason = acked, reason
        super().__init__(reason)


def write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, default=str)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


class Session:
    finished = False
    overloaded = False  # its last frame was refused for the buffer limits (logged once per episode)

    def __init__(self, service: "CloudService", session_id: str, owner: str, kind: str, mission: dict, folder: Path):
        self.id, self.owner, self.service, self.kind = session_id, owner, service, kind
        self.dir = folder
        self.log = SessionLog(self.dir)  # LogCorrupt: refused by the caller, nothing started
        logged = self.log.read(repair=True)
        self.stats = LatencyStats()
        self.connection = None
        self.received_at: dict[int, tuple] = {}
        self.pending: dict[int, tuple[bytes, dict]] = {}
        self.pending_bytes = 0
        self.processed = 0
        self.processed_seq = -1
        self.errors: list[str] = []
        self.commands: list[dict] = []
        self.last_status: dict = {}
        # Frames on their way through the pipeline, oldest first: seq -> (t, bytes, monotonic time queued).
        self.backlog: collections.OrderedDict[int, tuple[float, int, float]] = collections.OrderedDict()
        self.backlog_bytes = 0
        self.lag_samples: list[tuple[float, int, float]] = []  # (frame t, frames behind, age s) as each frame arrives
        self._frame_s: float | None = None  # the pipeline's wall time per frame, smoothed (the first frame, its warm-up, left out)
        self._warm = False
        self._last_done = time.monotonic()
        self._behind = False
        self.done: asyncio.Future | None = None
        self.dead: str | None = None
        self._closing = False
        self._finishing: asyncio.Future | None = None
        self.loop = asyncio.get_running_loop()
        self.ready = self.loop.create_future()  # set when the worker has built its pipeline
        ctx = worker_context(service.config.worker_preload)
        self.inbox, self.outbox = ctx.Queue(), ctx.Queue()
        self.worker = ctx.Process(
            target=_worker,
            args=(service.config.pipelines[kind], str(self.dir), {**service.config.pipeline_config, **mission}, self.inbox, self.outbox),
            daemon=True,
        )
        self.worker.start()
        threading.Thread(target=self._drain, daemon=True).start()
        for seq in sorted(logged):
            self._queue(seq, logged[seq], protocol.msgpack.unpackb(logged[seq], raw=False).get("t", 0.0), True)
        self.last_seq = max(logged, default=-1)

    def _queue(self, seq: int, raw: bytes, t: float, replay: bool) -> None:
        self.backlog[seq] = (float(t), len(raw), time.monotonic())
        self.backlog_bytes += len(raw)
        self.inbox.put(("frame", raw, replay))

    @property
    def buffered_bytes(self) -> int:
        """Bytes this session holds in memory: frames waiting for the pipeline or for a gap."""
        return self.backlog_bytes + self.pending_bytes

    def lag(self) -> Lag:
        """The session's lag now; `behind` from the oldest frame's wait past max_lag_s until it is
        back under half of it (a drone that slows down is not told at once to speed up again)."""
        bound = self.service.config.max_lag_s
        frames, age, flight = len(self.backlog), 0.0, 0.0
        if frames:
            (t0, _, queued), (t1, _, _) = next(iter(self.backlog.values())), next(reversed(self.backlog.values()))
            age, flight = time.monotonic() - queued, max(0.0, t1 - t0)
        self._behind = age > bound or (self._behind and age > bound / 2)
        rate = None if not self._frame_s else 1.0 / self._frame_s
        return Lag(frames, self.backlog_bytes, flight, age, self._behind, rate, bound)

    def _processed_one(self) -> None:
        """A result came back: the oldest queued frame is done; time it (from when the pipeline
        could start it: its arrival or the previous result, whichever came later). A worker's
        first frame also loads what the pipeline loads lazily: not a frame's time."""
        now = time.monotonic()
        if self.backlog:
            _, (_, size, queued) = self.backlog.popitem(last=False)
            self.backlog_bytes -= size
            took = now - max(queued, self._last_done)
            if self._warm:
                self._frame_s = took if self._frame_s is None else (1 - RATE_SMOOTHING) * self._frame_s + RATE_SMOOTHING * took
            self._warm = True
        self._last_done = now

    def _drain(self) -> None:
        import queue

        while True:
            try:
                item = self.outbox.get(timeout=1.0)
            except queue.Empty:
                if not self.worker.is_alive():
                    code = self.worker.exitcode
                    if self._closing:
                        log.debug("session %s: pipeline worker stopped (exit code %s)", self.id, code)
                        return
                    # The pipeline process died (crash, OOM kill): fail the session loudly.
                    reason = f"pipeline worker exited with code {code}"
                    (log.error if code else log.warning)("session %s: %s", self.id, reason)
                    self.loop.call_soon_threadsafe(self._on_result, "done", {"error": reason}, False)
                    return
                continue
            except (EOFError, OSError, ValueError):
                return
            self.loop.call_soon_threadsafe(self._on_result, *item)
            if item[0] == "done":
                return

    def _on_result(self, kind: str, result: dict, replay: bool) -> None:
        if kind == "ready":
            self._last_done = time.monotonic()  # the pipeline's start-up is not a frame's time
            if not self.ready.done():
                self.ready.set_result(True)
            return
        if kind == "done":
            if not self.ready.done():
                self.ready.set_exception(RuntimeError(result.get("error", "pipeline worker ended")))
            if self.done is not None and not self.done.done():
                self.done.set_result(result)
            elif self.done is None:  # died mid-flight: the next hello starts a new worker from the log
                self.dead = result.get("error", "pipeline worker ended")
                self.service._drop(self)
                self._closing = True
                self.log.close()
                if self.connection is not None:
                    asyncio.ensure_future(self.service._refuse(self.connection, "unavailable", f"session {self.id}: {self.dead}; reconnect",
                                                               CLOSE_UNAVAILABLE, self.owner))
            return
        self.processed += 1
        self._processed_one()
        seq = result.get("seq")
        self.processed_seq = max(self.processed_seq, seq) if isinstance(seq, int) else self.processed_seq
        if "error" in result:
            self.errors.append(result["error"])
            log.warning("drone %s session %s: frame %s skipped: %s", self.owner, self.id, seq, result["error"])
        self.last_status = {k: v for k, v in result.items() if k in ("seq", "drift", "session_index")}
        if replay:
            return
        now = time.time()
        msg_times = self.received_at.pop(seq, None)
        if msg_times is not None:
            captured_at, sent_at, received_at, enc_ms = msg_times
            self.stats.add("compression", enc_ms)
            self.stats.add("network", (received_at - sent_at) * 1e3)
            self.stats.add("end_to_end", (now - captured_at) * 1e3)
        for stage in ("decompression", "reconstruction"):
            if f"{stage}_ms" in result:
                self.stats.add(stage, result[f"{stage}_ms"])
        if result.get("command"):  # sent before the frame's "processed": a drone that has seen that has the command
            cmd = {"type": "command", **result["command"], "seq": seq}
            self.commands.append(cmd)
            if self.connection is not None:
                asyncio.ensure_future(self._send(protocol.pack(cmd)))
        if self.connection is not None:
            # Lets the drone see how far behind the cloud is (its flight loop paces on this); a
            # frame the pipeline could not use (an undecodable payload) is an error, not "processed".
            if "error" in result:
                reply = {"type": "error", "code": "frame_skipped", "seq": seq, "message": f"frame {seq}: {result['error']}"}
            else:
                reply = {"type": "processed", "seq": seq, "lag": self.lag().to_wire()}
            asyncio.ensure_future(self._send(protocol.pack(reply)))

    async def _send(self, data: bytes) -> None:
        ws = self.connection
        if ws is None:
            return
        try:
            await ws.send(data)
        except Exception:  # the drone reconnects; its welcome carries the commands again
            pass

    def accept(self, raw: bytes, msg: dict, timing: dict) -> list[int]:
        """Log, then queue, a checked frame (and any buffered successors); returns the seqs now
        durable. A failed write raises WriteFailed with those logged before it; a new frame past
        the service's buffer limits raises Overloaded (aerotraj.cloud.server.CloudService.check_buffers)."""
        seq = msg["seq"]
        stamp = (timing["captured_at"], timing["sent_at"], time.time(), timing["enc_ms"])
        if seq <= self.last_seq:
            return [seq]  # duplicate: already durable, ack again, never reprocess
        if self._finishing is not None:
            raise protocol.ProtocolError("finished", f"session {self.id} is finishing (frames 0..{self.last_seq}); "
                                         "fly again under a new session id")
        cfg = self.service.config
        if seq in self.pending:
            return []
        self.service.check_buffers(self, seq, len(raw))
        if seq > self.last_seq + 1:
            if len(self.pending) >= cfg.reorder_window or self.pending_bytes + len(raw) > cfg.max_pending_bytes:
                raise protocol.ProtocolError("reorder_window", f"frame {seq} is too far ahead of {self.last_seq + 1} "
                                             f"({len(self.pending)} frames, {self.pending_bytes >> 10} KiB buffered; "
                                             f"limits {cfg.reorder_window}, {cfg.max_pending_bytes >> 10} KiB)")
            self.pending[seq] = (raw, stamp)
            self.pending_bytes += len(raw)
            return []
        acked = []
        while True:
            try:
                self.log.append(seq, raw)
            except LogError as exc:
                if acked:  # a buffered successor: keep it for the retry
                    self.pending[seq] = (raw, stamp)
                    self.pending_bytes += len(raw)
                log.error("drone %s session %s: %s", self.owner, self.id, exc)
                raise WriteFailed(acked, str(exc)) from None
            self.last_seq = seq
            self.received_at[seq] = stamp
            t = msg["t"] if seq == msg["seq"] else protocol.msgpack.unpackb(raw, raw=False)["t"]
            self._queue(seq, raw, t, False)  # only once it is on disk
            lag = self.lag()
            self.lag_samples.append((float(t), lag.frames, round(lag.age_s, 3)))
            acked.append(seq)
            nxt = self.pending.pop(seq + 1, None)
            if nxt is None:
                return acked
            raw, stamp = nxt
            self.pending_bytes -= len(raw)
            seq += 1

    def status(self) -> dict:
        return {
            "type": "status",
            "session": self.id,
            "last_seq": self.last_seq,
            "processed": self.processed,
            "skipped": len(self.errors),
            "latency_ms": self.stats.summary(),
            "commands": self.commands,
            "finished": False,
            "lag": self.lag().to_wire(),
            **self.last_status,
        }

    async def finish(self) -> dict:
        """Finish the model once (a second `end`, e.g. after a reconnect, waits for the same)."""
        if self.dead:
            return {"error": self.dead}
        if self._finishing is None:
            self._finishing = asyncio.ensure_future(self._finish())
        return await asyncio.shield(self._finishing)

    async def _finish(self) -> dict:
        self.done = self.loop.create_future()  # before the wait: a worker that dies meanwhile answers it
        async with self.service.finishing:  # ServiceConfig.max_finishing; the worker goes on with its frames meanwhile
            self.inbox.put(("finish",))
            summary = await self.done
        t, frames, age = (list(c) for c in zip(*self.lag_samples)) if self.lag_samples else ([], [], [])
        out = {**summary, "latency_ms": self.stats.summary(), "latency_samples_ms": self.stats.samples(),
               "lag_samples": {"t": t, "frames": frames, "age_s": age}, "commands": self.commands, "skipped": len(self.errors)}
        if "error" not in summary:
            write_json(self.dir / "summary.json", out)
            record = json.loads((self.dir / "session.json").read_text())
            write_json(self.dir / "session.json", {**record, "finished": True, "last_seq": self.last_seq, "processed": self.processed})
            log.info("drone %s session %s finished: %d frames", self.owner, self.id, self.last_seq + 1)
        self.service._drop(self)
        await self.loop.run_in_executor(None, self.close)  # the worker has exited; reap it
        return out

    def close(self) -> None:
        self._closing = True
        if self.worker.is_alive():
            # Every acked frame is in the log already (a restart replays it), so a worker still busy
            # with its backlog is stopped after a short grace rather than waited for.
            self.inbox.put(("stop",))
            self.worker.join(timeout=STOP_GRACE_S)
            if self.worker.is_alive():
                self.worker.terminate()
        self.worker.join(timeout=5)
        self.log.close()


class FinishedSession:
    """A finished session, read-only: logged frames re-acked, new ones refused, `end` answered with
    the stored summary. No worker, no log opened for writing."""

    finished = True
    overloaded = False

    def __init__(self, session_id: str, owner: str, folder: Path, record: dict):
        self.id, self.owner, self.dir = session_id, owner, folder
        self.last_seq, self.processed = int(record.get("last_seq", -1)), int(record.get("processed", 0))
        self.processed_seq = self.last_seq
        self.connection = None
        self.commands: list[dict] = []
        self.ready = asyncio.get_running_loop().create_future()
        self.ready.set_result(True)

    def _summary(self) -> dict:
        path = self.dir / "summary.json"
        return json.loads(path.read_text()) if path.exists() else {}

    def accept(self, raw: bytes, msg: dict, timing: dict) -> list[int]:
        if msg["seq"] <= self.last_seq:
            return [msg["seq"]]
        raise protocol.ProtocolError("finished", f"session {self.id} is finished (frames 0..{self.last_seq}); "
                                     "fly again under a new session id")

    def status(self) -> dict:
        s = self._summary()
        return {"type": "status", "session": self.id, "last_seq": self.last_seq, "processed": self.processed,
                "skipped": s.get("skipped", 0), "latency_ms": s.get("latency_ms", {}), "commands": s.get("commands", []), "finished": True}

    async def finish(self) -> dict:
        return self._summary()

    def lag(self) -> None:
        return None  # nothing waits: no lag to report

    def close(self) -> None:
        pass
