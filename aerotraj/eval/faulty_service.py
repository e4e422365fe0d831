"""The processes of `aerotraj bench faults` (aerotraj.eval.bench_faults): the service with faults
injected into its log writes, the client, the sessions' stand-in pipeline and the frames sent.

Each runs in a Python process of its own (`python -c` calling `serve` or `fly`; not `-m`, which
would make this module the session workers' __main__ as well as their fork server's preload),
takes JSON lines on stdin and reports JSON lines on stdout. The log faults are injected by
replacing the log's write (aerotraj.cloud.log._write_all) in the service process with
`FaultyDisk.write`; nothing in the service itself knows of them.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

MODULE = "aerotraj.eval.faulty_service"
DRONE, SESSION = "faulty-drone", "faults"
RATE_HZ = 50.0  # frames the client offers per second
IN_FLIGHT = 8  # frames the client has unacked before it waits
FINISH_TIMEOUT_S = 60.0


def sent_frame(seq: int):
    """(Frame, encoded payload) the client sends as `seq`: the same bytes every time, so the log
    can be checked against them; 500-2000 points, so records differ in size."""
    from aerotraj.compress.codec import encode
    from aerotraj.frame import Frame

    rng = np.random.default_rng(seq)
    frame = Frame(seq=seq, t=0.1 * seq, points=rng.uniform(-30.0, 30.0, (int(rng.integers(500, 2000)), 3)), leg=0)
    return frame, encode(frame, "high", "zstd-float")


class EchoPipeline:
    """The sessions' pipeline here: decodes each payload (an undecodable one raises, as the real
    pipeline does) and keeps the seqs it processed; `finish` returns them."""

    def __init__(self, session_dir, config):
        self.seqs: list[int] = []

    def process(self, msg: dict) -> dict:
        from aerotraj.compress.codec import decode

        decode(msg["payload"])
        self.seqs.append(msg["seq"])
        return {"seq": msg["seq"]}

    def finish(self) -> dict:
        return {"seqs": self.seqs}


_say_lock = threading.Lock()


def _say(event: dict) -> None:
    """An event for the bench: one JSON line on stdout."""
    with _say_lock:
        sys.stdout.write(json.dumps(event) + "\n")
        sys.stdout.flush()


def _commands(handle, on_eof) -> None:
    """Each JSON line the bench writes to stdin, to `handle`; `on_eof` when the bench is gone."""
    for line in sys.stdin:
        handle(json.loads(line))
    on_eof()


class FaultyDisk:
    """The service's log writes, with the fault the bench armed: {"kind": "torn_write" or
    "disk_full", "after": k, "cut": u, "zero_fill": bool, "repeats": m}. The k-th record write
    from then on (and the m - 1 after it) writes int(u * size) of the record's bytes; then a torn
    write zero-fills the rest if asked and kills the service's process group (SIGKILL), a full disk
    raises ENOSPC. A segment's magic is not a record and never fails."""

    def __init__(self):
        from aerotraj.cloud import log

        self._real, self._head, self._magic = log._write_all, log._HEAD, log.MAGIC
        self._lock = threading.Lock()
        self._fault: dict | None = None
        self._seen = 0

    def arm(self, fault: dict) -> None:
        with self._lock:
            self._fault, self._seen = dict(fault), 0

    def _due(self, data: bytes) -> dict | None:
        if len(data) <= len(self._magic):
            return None
        with self._lock:
            if self._fault is None:
                return None
            self._seen += 1
            if self._seen < self._fault["after"]:
                return None
            fault = dict(self._fault)
            self._fault["repeats"] -= 1
            if self._fault["repeats"] <= 0:
                self._fault = None
            return fault

    def write(self, fd: int, data: bytes) -> None:
        fault = self._due(data)
        if fault is None:
            return self._real(fd, data)
        cut = int(fault["cut"] * len(data))
        os.write(fd, data[:cut])
        _say({"fault": fault["kind"], "seq": self._head.unpack_from(data)[1], "cut": cut, "size": len(data)})
        if fault["kind"] == "torn_write":
            if fault["zero_fill"]:
                os.write(fd, bytes(len(data) - cut))
            os.killpg(0, signal.SIGKILL)
        raise OSError(errno.ENOSPC, "No space left on device (injected by the bench)")


def serve(data: str, port: str) -> None:
    """The service process: the real CloudService on 127.0.0.1:`port` over `data`, its log writes
    through a FaultyDisk; says {"up": port}, then takes faults on stdin until it closes."""
    import asyncio
    import logging

    from aerotraj.cloud import log
    from aerotraj.cloud.server import CloudService, ServiceConfig

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s service %(levelname)s %(name)s: %(message)s")
    disk = FaultyDisk()
    log._write_all = disk.write

    async def main() -> None:
        loop, stop = asyncio.get_running_loop(), asyncio.Event()
        service = CloudService(Path(data), ServiceConfig(pipelines={"collection": f"{MODULE}:EchoPipeline"}, worker_preload=MODULE))
        await service.start("127.0.0.1", int(port))
        threading.Thread(target=_commands, args=(disk.arm, lambda: loop.call_soon_threadsafe(stop.set)), daemon=True).start()
        _say({"up": int(port)})
        try:
            await stop.wait()
        finally:
            await service.stop()

    asyncio.run(main())


def fly(url: str, work: str, index: str) -> None:
    """A client process: resumes the session from the first frame no earlier client has an ack
    for, sends frames at RATE_HZ (at most IN_FLIGHT unacked) and writes each seq the service holds
    durably to acks-<index>.txt; on {"finish": ...} finishes the session into summary.json."""
    import logging

    from aerotraj.cloud.client import DroneClient
    from aerotraj.cloud.protocol import frame_message

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s client %(levelname)s %(name)s: %(message)s")
    work_dir = Path(work)
    acked = Acks(work_dir).seqs
    seq = next(s for s in range(len(acked) + 1) if s not in acked)
    fd = os.open(work_dir / f"acks-{int(index):04d}.txt", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    token = (work_dir / "token").read_text().strip()
    client = DroneClient(url, DRONE, token, SESSION, on_durable=lambda s: os.write(fd, b"%d\n" % s)).start()
    finish = threading.Event()
    threading.Thread(target=_commands, args=(lambda _: finish.set(), lambda: os._exit(1)), daemon=True).start()
    tick = time.monotonic()
    while not finish.is_set():
        if client.failure:
            raise SystemExit(f"the client was refused: {client.failure}")
        if client.backlog < IN_FLIGHT:
            frame, payload = sent_frame(seq)
            now = time.time()
            client.send_frame(frame_message(frame, payload, 0.0, now, now))
            seq += 1
        tick = max(tick + 1.0 / RATE_HZ, time.monotonic())
        time.sleep(max(0.0, tick - time.monotonic()))
    summary = client.finish(seq - 1, timeout=FINISH_TIMEOUT_S)
    client.close()
    (work_dir / "summary.json").write_text(json.dumps(summary))
    _say({"done": seq})


class Acks:
    """The seqs every client wrote to its acks-*.txt, read on as the files grow (a line is
    counted once its newline is there)."""

    def __init__(self, work: Path):
        self.work, self.seqs, self._read = work, set(), {}
        self.update()

    def update(self) -> "Acks":
        for path in sorted(self.work.glob("acks-*.txt")):
            with open(path, "rb") as f:
                f.seek(self._read.get(path, 0))
                chunk = f.read()
            whole = chunk[: chunk.rfind(b"\n") + 1]
            self._read[path] = self._read.get(path, 0) + len(whole)
            self.seqs.update(int(x) for x in whole.split())
        return self

    def head(self) -> int:
        return max(self.update().seqs, default=-1)
