"""The drone side of the link: a bounded, never-blocking send queue, resume after reconnects,
commands from the cloud handed to the flight loop.

The flight loop calls `send_frame` (returns at once) and `poll_commands`; a background thread runs
the asyncio connection. Frames stay queued until the service acks them (it acks only what is on
its disk), and after a reconnect the service's `last_seq` says where to resume, so a service
restart loses nothing and duplicates nothing. Nothing of a session is read before its welcome (a
reconnect's welcome also carries how far the pipeline is and the commands sent so far); a frame
the service rejects (a bad field) is dropped from the queue and fails `finish` at once; a
refusal (wrong token, a finished session, TLS verification) is reported as such, not waited out.

Backpressure: `lag` is the service's latest report of how far its pipeline is behind
(protocol.Lag, from every ack and "processed"); the flight loop decides what to send
(aerotraj.drone.KeepUp). A "busy" service (no new session now) is asked again after the time it
names, the reason kept in `waiting`; a frame it defers ("backlog_full") is resent, with the ones
after it, after the time it names (`stats.deferred` counts them).
"""

from __future__ import annotations

import asyncio
import collections
import logging
import ssl as _ssl
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

from aerotraj.cloud import protocol
from aerotraj.cloud.netem import Link, LinkConfig

log = logging.getLogger("aerotraj.cloud.client")


class ClientError(RuntimeError):
    pass


@dataclass
class ClientStats:
    sent: int = 0
    acked: int = 0
    dropped: int = 0
    reconnects: int = 0
    bytes_sent: int = 0
    deferred: int = 0  # frames the service refused for now (its buffers full) and that were resent
    rejected: dict = field(default_factory=dict)  # seq -> why the service refused that frame
    errors: list = field(default_factory=list)


class DroneClient:
    def __init__(self, url: str, drone_id: str, token: str, session: str, ssl=None, link: LinkConfig | None = None,
                 queue_limit: int = 3000, kind: str = "collection", mission: dict | None = None,
                 on_durable: Callable[[int], None] | None = None):
        """`on_durable(seq)` is called (on the connection thread) for each frame the service holds
        durably, once it leaves the queue: acked, or named by a reconnect's welcome (its `last_seq`)."""
        self.url, self.drone_id, self._token, self.session, self.ssl = url, drone_id, token, session, ssl
        self._on_durable = on_durable
        self.kind, self.mission = kind, mission or {}
        self.link = Link(link)
        self.queue_limit = queue_limit
        self.stats = ClientStats()
        self._unacked: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self._lock = threading.Lock()
        self._commands: collections.deque = collections.deque()
        self._wake: asyncio.Event | None = None
        self._done: asyncio.Future | None = None
        self._ended_seq: int | None = None
        self._closing = False
        self._ws = None  # the open connection, for close()'s handshake
        self._fatal: str | None = None
        self.processed_seq = -1  # newest frame the cloud's pipeline has finished (or skipped)
        self.lag: protocol.Lag | None = None  # the service's latest report
        self.waiting: str | None = None  # why the service keeps this drone waiting (busy), if it does
        self._retry_after = 0.0
        self._rewind: tuple[int, float] | None = None  # (first deferred seq, monotonic time to resend)
        self._welcomed = False
        self._seen_commands: set = set()
        self._connected = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)

    # -- flight-loop side -------------------------------------------------------------------
    def start(self) -> "DroneClient":
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._run(), self._loop)
        return self

    def send_frame(self, msg: dict) -> bool:
        """Queue a frame message (protocol.frame_message); False if the queue is full (dropped)."""
        data = protocol.pack(msg)
        with self._lock:
            if len(self._unacked) >= self.queue_limit:
                self.stats.dropped += 1
                return False
            self._unacked[msg["seq"]] = data
        self._loop.call_soon_threadsafe(self._poke)
        return True

    def wait_connected(self, timeout: float = 60.0) -> bool:
        """Block until the service has welcomed this drone (its pipeline is running); False on timeout or refusal."""
        return self._connected.wait(timeout) and not self._fatal

    def poll_commands(self) -> list[dict]:
        out = []
        while self._commands:
            out.append(self._commands.popleft())
        return out

    @property
    def backlog(self) -> int:
        with self._lock:
            return len(self._unacked)

    def finish(self, last_seq: int, timeout: float = 300.0) -> dict:
        """Wait until every frame is acked, end the session, return the service's summary."""
        fut = asyncio.run_coroutine_threadsafe(self._finish(last_seq), self._loop)
        try:
            return fut.result(timeout)
        except TimeoutError:
            raise ClientError(f"the service did not finish within {timeout:g} s ({self.backlog} frames unacked)") from None

    @property
    def failure(self) -> str | None:
        """Why the service refused this drone, if it did."""
        return self._fatal

    def close(self) -> None:
        """Stop the connection thread: the connection closed with the close handshake (cancelled
        mid-way, it would leave the socket open, and the service would hold the session's handler
        until its ping or close timeout), its tasks cancelled and awaited, then the loop closed (a
        loop stopped under running coroutines leaves them to the garbage collector)."""
        self._closing = True
        if self._thread.is_alive():
            async def shutdown():
                if self._ws is not None:
                    try:
                        await asyncio.wait_for(self._ws.close(), 2.0)
                    except Exception:  # noqa: BLE001 - a dead link: the cancel below ends it
                        pass
                tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
                for t in tasks:
                    t.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)

            try:
                asyncio.run_coroutine_threadsafe(shutdown(), self._loop).result(5)
            except Exception:  # noqa: BLE001 - closing anyway
                pass
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)
        if not self._thread.is_alive() and not self._loop.is_closed():
            self._loop.close()

    # -- connection side --------------------------------------------------------------------
    def _poke(self) -> None:
        if self._wake is not None:
            self._wake.set()

    async def _finish(self, last_seq: int) -> dict:
        if self._fatal:  # refused before finish was asked for: say so instead of timing out
            raise ClientError(self._fatal)
        if self.stats.rejected:
            raise ClientError(_rejected(self.stats.rejected))
        self._done = self._loop.create_future()
        self._ended_seq = last_seq
        self._poke()
        return await self._done

    async def _run(self) -> None:
        from websockets.asyncio.client import connect

        self._wake = asyncio.Event()
        delay = 0.2
        while not self._closing:
            try:
                async with connect(self.url, ssl=self.ssl, max_size=None, compression=None, open_timeout=10) as ws:
                    self._ws = ws
                    await ws.send(protocol.pack({"type": "hello", "drone_id": self.drone_id, "token": self._token, "session": self.session,
                                              "kind": self.kind, "mission": self.mission}))
                    welcome = await self._welcome(ws)
                    if welcome is None:
                        if self._fatal:
                            return
                        raise ConnectionError("hello refused for now")
                    delay = 0.2
                    self._connected.set()
                    tasks = [asyncio.ensure_future(self._sender(ws)), asyncio.ensure_future(self._receiver(ws))]
                    done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                    for t in pending:
                        t.cancel()
                    for t in done:
                        t.result()  # re-raise a connection error so we reconnect
                    if self._fatal or (self._done is not None and self._done.done()):
                        return
            except _ssl.SSLCertVerificationError as exc:
                self._fail(f"TLS: the server's certificate is not trusted ({exc.verify_message}); give its CA with --tls-ca")
                return
            except Exception as exc:
                if self._closing or self._fatal:
                    return
                self.stats.reconnects += 1
                wait, self._retry_after = max(delay, self._retry_after), 0.0
                log.info("link down (%s); reconnecting in %.1f s", type(exc).__name__, wait)
                await asyncio.sleep(wait)
                delay = min(delay * 2, 2.0)

    async def _welcome(self, ws) -> dict | None:
        """Read up to the welcome; None if refused (fatal unless only rate-limited for now)."""
        while True:
            msg = protocol.msgpack.unpackb(await ws.recv(), raw=False)
            kind = msg.get("type") if isinstance(msg, dict) else None
            if kind == "error":
                reason = f"refused: {msg.get('code')}: {msg.get('message')}"
                if msg.get("code") in ("rate_limited", "busy"):  # for now: hello again later
                    log.warning("%s", reason)
                    self.waiting, self._retry_after = reason, _seconds(msg.get("retry_after_s"))
                    return None
                self._fail(reason)
                return None
            if kind == "welcome":
                break
        if msg.get("finished") and not (self._welcomed and self._ended_seq is not None):
            # A finished session is read-only: only the `end` of the flight that finished it may come back.
            self._fail(f"refused: finished: session {self.session} is finished (frames 0..{msg.get('last_seq')}); "
                       "fly again under a new session id")
            return None
        with self._lock:
            durable = [s for s in self._unacked if s <= msg["last_seq"]]
            for seq in durable:
                del self._unacked[seq]
        for seq in durable:
            self._durable(seq)
        self.processed_seq = max(self.processed_seq, int(msg.get("processed_seq", -1)))
        for cmd in msg.get("commands", []):
            self._command(cmd)
        self._welcomed, self.waiting = True, None
        return msg

    def _durable(self, seq: int) -> None:
        if self._on_durable is not None:
            self._on_durable(seq)

    def _command(self, cmd: dict) -> None:
        key = (cmd.get("cmd"), cmd.get("seq"))
        if key not in self._seen_commands:
            self._seen_commands.add(key)
            self._commands.append(cmd)

    def _fail(self, reason: str) -> None:
        self._fatal = reason
        self._connected.set()  # wake wait_connected, which then reports the refusal
        self.stats.errors.append(reason)
        if self._done is not None and not self._done.done():
            self._done.set_exception(ClientError(reason))

    async def _sender(self, ws) -> None:
        deliveries: asyncio.Queue = asyncio.Queue()

        async def deliver():
            while True:
                arrive, data = await deliveries.get()
                wait = arrive - time.monotonic()
                if wait > 0:
                    await asyncio.sleep(wait)
                await ws.send(data)

        task = asyncio.ensure_future(deliver())
        sent_upto = -1
        end_sent = False
        try:
            while True:
                if self._rewind is not None:  # frames the service deferred: resend from the first, in time
                    if time.monotonic() < self._rewind[1]:
                        await asyncio.sleep(self._rewind[1] - time.monotonic())
                    sent_upto, self._rewind = min(sent_upto, self._rewind[0] - 1), None
                with self._lock:
                    todo = [(s, d) for s, d in self._unacked.items() if s > sent_upto]
                for seq, data in todo:
                    # Stamp the send time now (the link may hold the message a while).
                    data = _restamp(data)
                    deliveries.put_nowait((self.link.arrival(len(data)), data))
                    self.stats.sent += 1
                    self.stats.bytes_sent += len(data)
                    sent_upto = seq
                if self._ended_seq is not None and not end_sent and self.backlog == 0:
                    deliveries.put_nowait((time.monotonic(), protocol.pack({"type": "end", "last_seq": self._ended_seq})))
                    end_sent = True
                if task.done():
                    task.result()
                self._wake.clear()
                try:
                    await asyncio.wait_for(self._wake.wait(), 0.5)
                except TimeoutError:
                    pass
        finally:
            task.cancel()

    def _deferred(self, msg: dict) -> None:
        """The service refused frame msg["seq"] for now: resend from it after the wait it names."""
        self.stats.deferred += 1
        if self._rewind is None:
            log.warning("service deferred frame %s: %s", msg["seq"], msg.get("message"))
        first = msg["seq"] if self._rewind is None else min(msg["seq"], self._rewind[0])
        self._rewind = (first, time.monotonic() + _seconds(msg.get("retry_after_s")))
        self._poke()

    async def _receiver(self, ws) -> None:
        async for raw in ws:
            msg = protocol.msgpack.unpackb(raw, raw=False)
            kind = msg.get("type")
            if kind == "ack":
                with self._lock:
                    first = self._unacked.pop(msg["seq"], None) is not None
                    self.stats.acked += first
                if first:
                    self._durable(msg["seq"])
                self.lag = protocol.Lag.from_wire(msg.get("lag")) or self.lag
                self._poke()
            elif kind == "processed":
                self.processed_seq = max(self.processed_seq, msg["seq"])
                self.lag = protocol.Lag.from_wire(msg.get("lag")) or self.lag
            elif kind == "command":
                self._command(msg)
            elif kind == "done":
                if self._done is not None and not self._done.done():
                    self._done.set_result(msg["summary"])
                return
            elif kind == "welcome":
                continue
            elif kind == "error" and msg.get("code") == "backlog_full" and isinstance(msg.get("seq"), int):
                self._deferred(msg)
            elif kind == "error":
                code, seq = msg.get("code"), msg.get("seq")
                self.stats.errors.append(f"{code}: {msg.get('message')}")
                log.warning("service error: %s: %s", code, msg.get("message"))
                if code == "frame_skipped" and isinstance(seq, int):
                    self.processed_seq = max(self.processed_seq, seq)  # through the pipeline, unusable
                elif code == "bad_field" and isinstance(seq, int):
                    with self._lock:  # never accepted: resending it would not help
                        self._unacked.pop(seq, None)
                    self.stats.rejected[seq] = msg.get("message")
                    if self._done is not None and not self._done.done():
                        self._done.set_exception(ClientError(_rejected(self.stats.rejected)))
                    self._poke()
                elif code == "finished":
                    self._fail(f"refused: finished: {msg.get('message')}")
                    return


def _seconds(value, most: float = 60.0) -> float:
    """A wait the service asked for, within [0, most] s (0 when it named none)."""
    return min(most, max(0.0, float(value))) if isinstance(value, (int, float)) and value == value else 0.0


def _rejected(rejected: dict) -> str:
    seqs = sorted(rejected)
    return f"the service rejected {len(seqs)} frames (first {seqs[0]}: {rejected[seqs[0]]})"


def _restamp(data: bytes) -> bytes:
    msg = protocol.msgpack.unpackb(data, raw=False)
    msg["sent_at"] = time.time()
    return protocol.msgpack.packb(msg, use_bin_type=True)
