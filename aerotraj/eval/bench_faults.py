"""`aerotraj bench faults`: no acked frame lost and none processed twice under faults (issue 24).

A seeded schedule of fault injections on the real service (aerotraj.cloud.server, in a process
group of its own on loopback: the service, its workers' fork server, the session's worker) while a
real client (aerotraj.cloud.client, a process of its own) streams encoded frames to one session;
the processes are aerotraj.eval.faulty_service's. The kinds, each a quarter of the schedule:

- service_kill: SIGKILL of the service's process group at a random moment of the stream, then a
  restart on the same data folder;
- torn_write: the service killed (SIGKILL) inside a log write after a random number of the
  record's bytes, the rest unwritten or zero-filled (as a crash can leave a file), then a restart;
- disk_full: log writes failing with ENOSPC after a random number of bytes, on 1-3 writes in a row
  (the client's resends included); the service rolls the write back and goes on;
- client_kill: SIGKILL of the client, then a new client resumes the session from the first frame
  it holds no ack for (the acks are the drone's record, as a drone keeps its recording).

After each injection the bench waits for the stream to come back (a frame after it acked), then a
random number of frames more. At the end the client finishes the session and the bench counts,
over every client's acks: acked frames missing from the log or from the pipeline's frames (lost),
frames the pipeline processed more than once, frames processed but never acked, and log records
that are not the frame sent; each such frame is put down to the last injection before it was first
acked. The pipeline is a stand-in (faulty_service.EchoPipeline), so that a restart costs a second
rather than a SLAM pipeline's start-up.
"""

from __future__ import annotations

import bisect
import collections
import json
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from aerotraj.eval.faulty_service import DRONE, MODULE, RATE_HZ, SESSION, Acks, sent_frame

KINDS = ("service_kill", "torn_write", "disk_full", "client_kill")
GOAL_INJECTIONS = 200
MAX_GAP = 12  # frames acked after one injection's recovery before the next fires: 1..MAX_GAP
STEP_TIMEOUT_S = 60.0  # a fault to fire, a restart, the stream to resume
PIPELINE = (f"EchoPipeline ({MODULE}): a stand-in that decodes each frame and keeps the seqs it processed; "
            "not the SLAM pipeline")


class _Proc:
    """`role(*args)` (faulty_service.serve or .fly) in a Python process and a process group of its
    own: JSON lines to its stdin, its stdout's JSON lines as events, its stderr appended to `log`."""

    def __init__(self, what: str, role: str, args: list, log: Path):
        self.what, self.log = what, log
        code = f"import sys; from {MODULE} import {role}; {role}(*sys.argv[1:])"
        with open(log, "ab") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=err, start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
        self.events: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.events.put(json.loads(line))
        self.events.put(None)

    def send(self, obj: dict) -> None:
        self.proc.stdin.write((json.dumps(obj) + "\n").encode())
        self.proc.stdin.flush()

    def expect(self, key: str, why: str, timeout: float = STEP_TIMEOUT_S) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            try:
                event = self.events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"{why}: the {self.what} did not report {key!r} within {timeout:g} s{self.tail()}") from None
            if event is None:
                raise RuntimeError(f"{why}: the {self.what} exited (code {self.proc.wait()}) before reporting {key!r}{self.tail()}")
            if key in event:
                return event

    def wait(self, why: str) -> None:
        try:
            self.proc.wait(STEP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.kill()
            raise RuntimeError(f"{why}: the {self.what} did not exit within {STEP_TIMEOUT_S:g} s{self.tail()}") from None

    def kill(self) -> None:
        """SIGKILL to its whole process group (a service's fork server and workers with it)."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.proc.wait()

    def tail(self, lines: int = 15) -> str:
        text = self.log.read_text(errors="replace").splitlines()[-lines:] if self.log.exists() else []
        return f"\n--- last lines of {self.log.name}:\n" + "\n".join(text) if text else ""


@dataclass(frozen=True)
class Injection:
    kind: str
    gap: int  # frames acked after the previous injection's recovery before this one fires
    delay_s: float  # kills: then this long, a random moment between frames
    after: int  # log faults: the record write it hits, counted from when it is armed (1: the next)
    cut: float  # log faults: the share of the record's bytes written before the fault
    zero_fill: bool  # torn_write: the rest of the record zero-filled
    repeats: int  # disk_full: record writes in a row that fail


def schedule(n: int, seed: int) -> list[Injection]:
    """`n` injections, the kinds in turn then shuffled (each kind n/4 times), their parameters drawn
    from `seed`: the same schedule on every run."""
    rng = random.Random(seed)
    kinds = [KINDS[i % len(KINDS)] for i in range(n)]
    rng.shuffle(kinds)
    return [Injection(kind, rng.randint(1, MAX_GAP), rng.uniform(0.0, 2.0 / RATE_HZ), rng.randint(1, 3), rng.random(),
                      rng.random() < 0.3, rng.randint(1, 3)) for kind in kinds]


class _Flight:
    """The service and the client of one bench run, and what the injections did."""

    def __init__(self, work: Path):
        from aerotraj.cloud.auth import DroneRegistry

        self.work, self.data = work, work / "data"
        (work / "token").write_text(DroneRegistry(self.data / "drones.json").add(DRONE))
        with socket.socket() as s:  # the port every service run binds, so the client finds it again
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.acks = Acks(work)
        self.service = self.client = None
        self.service_runs = self.client_runs = 0
        self.recovered = -1  # the newest frame acked when the last injection's recovery was seen
        self.start_s: list[float] = []

    def start_service(self, why: str) -> None:
        t0 = time.monotonic()
        self.service_runs += 1
        self.service = _Proc("service", "serve", [self.data, self.port], self.work / "service.log")
        self.service.expect("up", f"{why}: service run {self.service_runs}")
        self.start_s.append(time.monotonic() - t0)

    def wait_acked(self, seq: int, why: str) -> None:
        """Until frame `seq` is acked; a clear error if the service or the client exits first or it
        takes longer than STEP_TIMEOUT_S."""
        deadline = time.monotonic() + STEP_TIMEOUT_S
        while self.acks.head() < seq:
            for p in (self.service, self.client):
                if p.proc.poll() is not None:
                    raise RuntimeError(f"{why}: the {p.what} exited (code {p.proc.returncode}) before frame {seq} was acked{p.tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{why}: frame {seq} not acked within {STEP_TIMEOUT_S:g} s (acked up to {self.acks.head()})"
                                   + self.service.tail() + self.client.tail())
            time.sleep(0.01)

    def start_client(self) -> None:
        self.client_runs += 1
        self.client = _Proc("client", "fly", [f"ws://127.0.0.1:{self.port}", self.work, self.client_runs], self.work / "client.log")

    def inject(self, index: int, inj: Injection) -> tuple[int, list[dict]]:
        """Fire one injection once `inj.gap` more frames are acked, wait until the stream is back
        (a frame after it acked); the newest frame acked before it fired and the faults it caused."""
        why = f"injection {index} ({inj.kind})"
        self.wait_acked(self.recovered + inj.gap, f"{why}: the stream before it")
        faults = []
        if inj.kind in ("service_kill", "client_kill"):
            time.sleep(inj.delay_s)
            before = self.acks.head()
            if inj.kind == "service_kill":
                self.service.kill()
                self.start_service(why)
            else:
                self.client.kill()
                self.start_client()
            upto = before + 1
        else:
            repeats = inj.repeats if inj.kind == "disk_full" else 1
            self.service.send({"kind": inj.kind, "after": inj.after, "cut": inj.cut, "zero_fill": inj.zero_fill, "repeats": repeats})
            faults = [self.service.expect("fault", why) for _ in range(repeats)]
            upto = faults[0]["seq"]  # the frame whose write failed: its resend is acked
            before = upto - 1
            if inj.kind == "torn_write":
                self.service.wait(why)
                self.start_service(why)
        self.wait_acked(upto, f"{why}: the stream after it")
        self.recovered = self.acks.head()
        return before, faults

    def finish(self) -> dict:
        self.client.send({"finish": True})
        self.client.expect("done", "finishing the session")
        self.client.wait("finishing the session")
        self.service.proc.stdin.close()  # the service stops cleanly
        self.service.wait("stopping the service")
        return json.loads((self.work / "summary.json").read_text())

    def close(self) -> None:
        for p in (self.client, self.service):
            if p is not None and p.proc.poll() is None:
                p.kill()


def _count(folder: Path, acked: set[int], processed: list[int]) -> dict[str, set[int]]:
    """The frames each check finds wrong, by seq."""
    import msgpack

    from aerotraj.cloud.log import SUFFIX, scan

    records = [r for seg in sorted(folder.glob(f"frames-*{SUFFIX}")) for r in scan(seg.read_bytes(), str(seg))[0]]
    logged = collections.Counter(seq for seq, _ in records)
    ran = collections.Counter(processed)

    def not_sent(seq: int, raw: bytes) -> bool:
        msg = msgpack.unpackb(raw, raw=False)
        return msg.get("seq") != seq or msg.get("payload") != sent_frame(seq)[1]

    lost = {"lost_from_log": acked - logged.keys(), "lost_from_pipeline": acked - ran.keys()}
    return {"lost": lost["lost_from_log"] | lost["lost_from_pipeline"], **lost,
            "processed_twice": {s for s, c in ran.items() if c > 1}, "processed_not_acked": ran.keys() - acked,
            "logged_twice": {s for s, c in logged.items() if c > 1}, "not_the_frame_sent": {s for s, raw in records if not_sent(s, raw)}}


def _report(plan: list[Injection], befores: list[int], faults: list[list[dict]], wrong: dict[str, set[int]]) -> dict:
    """Per kind and in all: injections and the frames each check found wrong, each put down to the
    last injection before the frame was first acked."""
    kinds = {k: {"injections": sum(i.kind == k for i in plan), **{name: 0 for name in wrong}} for k in KINDS}
    for name, seqs in wrong.items():
        for seq in seqs:
            at = bisect.bisect_left(befores, seq) - 1
            kind = plan[at].kind if at >= 0 else "before_any_injection"
            kinds.setdefault(kind, {"injections": 0, **{n: 0 for n in wrong}})[name] += 1
    for k in ("torn_write", "disk_full"):
        hit = [f for i, fs in zip(plan, faults) if i.kind == k for f in fs]
        kinds[k]["failed_writes"] = len(hit)
        kinds[k]["bytes_written_of_record"] = {"min_share": round(min((f["cut"] / f["size"] for f in hit), default=0.0), 3),
                                               "max_share": round(max((f["cut"] / f["size"] for f in hit), default=0.0), 3),
                                               "at_byte_0": sum(f["cut"] == 0 for f in hit)}
    kinds["torn_write"]["zero_filled"] = sum(i.zero_fill for i in plan if i.kind == "torn_write")
    return {"kinds": kinds, "total": {"injections": len(plan), **{name: len(seqs) for name, seqs in wrong.items()}}}


def run(injections: int = GOAL_INJECTIONS, seed: int = 0) -> dict:
    """Run `injections` faults of the seeded schedule on one session; the counts of the frames
    lost, processed twice and the others, per kind and in all."""
    from aerotraj.errors import require

    require(1 <= injections <= 10_000, "injections", injections, "must be in [1, 10000]")
    require(seed >= 0, "seed", seed, "must be >= 0")
    plan = schedule(injections, seed)
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="aerotraj-bench-faults-") as tmp:
        flight = _Flight(Path(tmp))
        try:
            flight.start_service("the first service run")
            flight.start_client()
            done = [flight.inject(i, inj) for i, inj in enumerate(plan)]
            summary = flight.finish()
        finally:
            flight.close()
        wrong = _count(flight.data / "sessions" / SESSION, flight.acks.update().seqs, summary["seqs"])
        segments = len(list((flight.data / "sessions" / SESSION).glob("frames-*")))
    out = _report(plan, [b for b, _ in done], [f for _, f in done], wrong)
    t = out["total"]
    return {
        "goal": f"0 acked frames lost and 0 processed twice over >= {GOAL_INJECTIONS} fault injections",
        "meets_goal": injections >= GOAL_INJECTIONS and t["lost"] == 0 and t["processed_twice"] == 0,
        "injections": injections, "seed": seed, **out,
        "frames": {"acked": len(flight.acks.seqs), "processed": len(summary["seqs"]), "skipped_by_pipeline": summary.get("skipped", 0),
                   "log_segments": segments},
        "service_runs": flight.service_runs, "client_runs": flight.client_runs,
        "service_start_s": {"mean": round(float(np.mean(flight.start_s)), 2), "max": round(max(flight.start_s), 2)},
        "pipeline": PIPELINE,
        "wall_s": round(time.monotonic() - t0, 1),
    }

