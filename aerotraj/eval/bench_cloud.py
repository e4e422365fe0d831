"""`aerotraj bench service [--drones N] [--seconds S] [--keep-up BOOL]`: the cloud offload on
loopback at 10 Hz per drone.

Without `--drones`: per-stage latency of one drone (paper, Table "fast 3D reconstruction over
LTE"), with no added delay and over an emulated LTE uplink, then the load runs for LOAD_DRONES.
With `--drones N`: only the load run of N drones at once, each replaying `--seconds` of flight:
end-to-end latency (mean, p50, p99 over every drone's frames), memory, throughput (frames through
the pipelines per second, from the first frame sent to the last session done), and the lag each
drone was told (protocol.Lag) and the frames it skipped to keep up (aerotraj.drone.KeepUp;
`--keep-up false` sends every frame however far behind the cloud is).

Memory, peaks while flying: the service runs in a process of its own, so its figures are its own:
the service process, its helpers (the workers' fork server, multiprocessing's resource tracker)
and its session workers (with any process a worker starts), each by RSS and by PSS
(/proc/PID/smaps_rollup: a page shared by n processes counts 1/n in each, so the PSS of processes
summed is the memory they hold together; RSS counts a shared page in every process that maps it);
the sum over all of them, sampled at once, is the service's total, the figure held to the goal.
This process (the drones' threads and their prepared frames) is reported apart.

The frames (simulated OS1-64 over the small-rect scene, stand-in loop) are simulated and encoded
(`high` profile) up front, so the drone side costs nothing while streaming; each frame's measured
encoding time is reported as its compression stage and counted in its end-to-end latency
(captured_at = send time - encoding time). Drones are threads of this process pacing frames in
real time.
"""

from __future__ import annotations

import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from aerotraj.cloud.latency import STAGES

RATE_HZ = 10.0
DURATION_S = 30.0
LOAD_DRONES = (1, 2, 4)
SUSTAINED_BACKLOG_FRAMES = 10  # behind by more than 1 s of frames when the flight ends: not sustained
MEMORY_EVERY_S = 0.2
LAG_WINDOW_S = 10.0  # the lag timeline's window: a stall of a few seconds stands out in a 15-minute flight
SERVICE_START_TIMEOUT_S = 120.0
GOAL_SERVICE_MIB = 2048  # issue 24: 4 drones at 10 Hz in at most 2 GiB (the service's total PSS)
PAPER_MS = {  # Table "fast 3D reconstruction over LTE": mean, p99
    "compression": (88.2, 109.45),
    "network": (104.0, 409.9),
    "decompression": (8.9, 11.7),
    "reconstruction": (33.3, 87.8),
    "end_to_end": (234.0, 552.1),
}
GOAL_E2E_MS = {"mean": 50.0, "p99": 120.0}


def _prepare(duration: float) -> list[tuple[object, bytes, float]]:
    """(frame, payload, encoding ms) for `duration` seconds of simulated OS1-64 frames: the stand-in
    loop, flown as many laps as that takes. Each frame keeps only what its message carries besides
    the payload (a 15-minute flight's points would not fit in memory; the payload holds them)."""
    import math

    from aerotraj.compress.codec import encode
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from rich.console import Console
    from rich.progress import Progress

    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    lap = standin_plan(world)
    plan = standin_plan(world, laps=max(1, math.ceil(duration / lap.duration)))
    flight = fly(world, plan, preset("ouster-os1-64"), config=SimConfig(duration=duration))
    out = []
    with Progress(console=Console(stderr=True), transient=True) as bar:  # stdout carries the --json
        task = bar.add_task("simulating and encoding frames", total=len(flight))
        for frame in flight.frames():
            t0 = time.perf_counter()
            payload = encode(frame, "high")
            enc_ms = (time.perf_counter() - t0) * 1e3
            frame.subset(np.zeros(0, dtype=int))  # a copy: an empty slice would be a view holding the points
            frame.pose_true = None
            out.append((frame, payload, enc_ms))
            bar.advance(task)
    return out


def _memory_mib(pid: int) -> dict[str, float] | None:
    """Rss, Pss, Pss_Anon, ... of process `pid` (/proc/PID/smaps_rollup) in MiB; None when it is gone."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            rows = [line.split() for line in f]
    except OSError:
        return None
    return {r[0][:-1]: int(r[1]) / 1024 for r in rows if len(r) == 3 and r[2] == "kB"}


def _descendants(pid: int) -> list[int]:
    """The processes under `pid`, at any depth."""
    out = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for task in tasks:
        try:
            with open(f"/proc/{pid}/task/{task}/children") as f:
                children = [int(c) for c in f.read().split()]
        except OSError:
            continue
        for c in children:
            out += [c, *_descendants(c)]
    return out


def _serve(data_dir: str, drones: int, conn) -> None:
    """The service's own process: a LocalService with drones d0..d{drones-1} registered; sends
    (port, tokens), then answers each "state" with {session: (backlog frames, worker pid)} until
    "stop"."""
    from aerotraj.cloud.local import LocalService

    async def state() -> dict[str, tuple[int, int]]:  # on the service's loop, which owns the sessions
        return {sid: (len(s.backlog), s.worker.pid) for sid, s in svc.service.sessions.items()}

    svc = LocalService(Path(data_dir), {"write_model": False}).start()
    try:
        conn.send((svc.port, [svc.add(f"d{i}") for i in range(drones)]))
        while conn.recv() == "state":
            conn.send(svc.call(state()))
    finally:
        svc.stop()


class _Service:
    """The service in a process of its own (`_serve`) and the bench's questions to it."""

    def __init__(self, data_dir: Path, drones: int):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, theirs = ctx.Pipe()
        self._lock = threading.Lock()
        self.process = ctx.Process(target=_serve, args=(str(data_dir), drones, theirs))
        self.process.start()
        theirs.close()
        try:
            if not self._conn.poll(SERVICE_START_TIMEOUT_S):
                raise TimeoutError(f"no answer within {SERVICE_START_TIMEOUT_S:g} s")
            self.port, self.tokens = self._conn.recv()
        except (TimeoutError, EOFError) as exc:
            self.stop()
            raise RuntimeError(f"the service process did not start ({type(exc).__name__}: {exc}; exit code {self.process.exitcode})") from None

    def state(self) -> dict[str, tuple[int, int]]:
        """Each running session's backlog (frames logged, not yet through its pipeline) and worker pid."""
        with self._lock:
            self._conn.send("state")
            return self._conn.recv()

    def backlog(self, session: str) -> int:
        return self.state().get(session, (0, 0))[0]

    def stop(self) -> None:
        with self._lock:
            try:
                self._conn.send("stop")
            except OSError:
                pass
        self.process.join(60)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(10)


class _Memory(threading.Thread):
    """Peak memory while it runs, sampled every MEMORY_EVERY_S: the service process, its helpers
    and its session workers (with any process a worker starts; each apart and summed, RSS and
    PSS), the whole service (their sum at one sample) and this process (the drones and their frames)."""

    def __init__(self, svc: _Service):
        super().__init__(daemon=True)
        self.svc, self.stop = svc, threading.Event()
        self.peak: dict[str, float] = {}
        self.each: dict[int, dict[str, float]] = {}  # worker pid -> its peaks
        self.workers = 0

    def _up(self, key: str, value: float) -> None:
        self.peak[key] = max(self.peak.get(key, 0.0), value)

    def run(self) -> None:
        known: set[int] = set()  # every worker pid seen: a finished session's worker outlives its entry a moment
        while not self.stop.wait(MEMORY_EVERY_S):
            main = self.svc.process.pid
            seen = {pid: m for pid in [main, *_descendants(main)] if (m := _memory_mib(pid)) is not None}
            try:  # asked after the listing: a worker listed has its session entered already
                running = {pid for _, pid in self.svc.state().values()}
            except (OSError, EOFError):
                return
            known |= running
            # A session's figures are its worker's and those of any process the worker started.
            sessions = {pid: [pid, *(c for c in _descendants(pid) if c in seen)] for pid in known & seen.keys()}
            theirs = {c for pids in sessions.values() for c in pids}
            groups = {"service": [seen[main]] if main in seen else [],
                      "helpers": [m for pid, m in seen.items() if pid != main and pid not in theirs],
                      "workers": [seen[c] for c in theirs]}
            for group, ms in groups.items():
                for field in ("Rss", "Pss", "Pss_Anon"):
                    self._up(f"{group}_{field.lower()}", sum(m.get(field, 0.0) for m in ms))
            for field in ("Rss", "Pss", "Pss_Anon"):
                self._up(f"total_{field.lower()}", sum(m.get(field, 0.0) for m in seen.values()))
            for pid, pids in sessions.items():
                mine = self.each.setdefault(pid, {})
                for field in ("Rss", "Pss"):
                    mine[field] = max(mine.get(field, 0.0), sum(seen[c].get(field, 0.0) for c in pids))
            self.workers = max(self.workers, len(running))
            bench = _memory_mib(os.getpid()) or {}
            self._up("bench_rss", bench.get("Rss", 0.0))
            self._up("bench_pss", bench.get("Pss", 0.0))

    def report(self) -> dict:
        r = {k: round(v) for k, v in self.peak.items()}
        rss, pss = [round(m["Rss"]) for m in self.each.values()], [round(m["Pss"]) for m in self.each.values()]
        return {
            "service_total_pss_peak": r.get("total_pss", 0), "service_total_rss_peak": r.get("total_rss", 0),
            "service_total_pss_anon_peak": r.get("total_pss_anon", 0),
            "service_process": {"rss_peak": r.get("service_rss", 0), "pss_peak": r.get("service_pss", 0)},
            "helpers": {"rss_peak": r.get("helpers_rss", 0), "pss_peak": r.get("helpers_pss", 0)},
            "workers": {"rss_peak": r.get("workers_rss", 0), "pss_peak": r.get("workers_pss", 0),
                        "pss_anon_peak": r.get("workers_pss_anon", 0), "count": self.workers,
                        "rss_peak_each": [min(rss, default=0), max(rss, default=0)],
                        "pss_peak_each": [min(pss, default=0), max(pss, default=0)]},
            "drones_bench_process": {"rss_peak": r.get("bench_rss", 0), "pss_peak": r.get("bench_pss", 0)},
            "goal_mib": GOAL_SERVICE_MIB, "goal_met": r.get("total_pss", 0) <= GOAL_SERVICE_MIB,
        }


def _stream(client, frames, keep, svc, drone: str, start_at: float) -> tuple[list, int]:
    """Send `frames` at RATE_HZ from `start_at` (every one, or what `keep` admits); per frame
    offered (s since start, lag age s, lag frames, service backlog) and the last seq sent."""
    from aerotraj.cloud.protocol import frame_message

    samples, last = [], -1
    for k, (frame, payload, enc_ms) in enumerate(frames):
        wait = start_at + k / RATE_HZ - time.time()
        if wait > 0:
            time.sleep(wait)
        sent = frame if keep is None else keep.admit(frame, client.lag)
        now = time.time()
        if sent is not None:
            client.send_frame(frame_message(sent, payload, enc_ms, now - enc_ms / 1e3, now))
            last = int(sent.seq)
        lag = client.lag
        samples.append((now - start_at, lag.age_s if lag else 0.0, lag.frames if lag else 0, svc.backlog(drone)))
    return samples, last


def _lag_told(t: np.ndarray, window_s: float = LAG_WINDOW_S) -> dict:
    """What the service told the drone of its lag (`_stream`'s samples): the largest, mean and last
    age, when the largest was, and per `window_s` of the flight its largest age and frames behind
    (where in a long flight a stall came, to be looked for in the session's own times)."""
    at = int(t[:, 1].argmax())
    window = (t[:, 0] // window_s).astype(int)
    timeline = [[round(float(w * window_s), 1), round(float(t[window == w, 1].max()), 2), int(t[window == w, 2].max())] for w in np.unique(window)]
    return {"max_age_s": round(float(t[at, 1]), 2), "max_age_at_s": round(float(t[at, 0]), 1), "mean_age_s": round(float(t[:, 1].mean()), 2),
            "end_age_s": round(float(t[-1, 1]), 2), "max_frames": int(t[:, 2].max()),
            "timeline": {"window_s": window_s, "columns": ["from_s", "max_age_s", "max_frames"], "rows": timeline}}


def _fly(svc, token: str, drone: str, frames, link, keep_up: bool, result: dict, barrier: threading.Barrier, phase_s: float) -> None:
    """One drone: once every drone is connected, stream `frames` at RATE_HZ (offset by `phase_s`:
    independent drones are not in step), then finish; fills `result`."""
    from aerotraj.cloud.client import DroneClient
    from aerotraj.drone import KeepUp

    client = DroneClient(f"ws://127.0.0.1:{svc.port}", drone, token, drone, link=link).start()
    try:
        if not client.wait_connected(300):
            result["error"] = client.failure or "not connected"
            barrier.abort()
            return
        try:
            barrier.wait(300)
        except threading.BrokenBarrierError:
            result["error"] = "another drone could not connect"
            return
        start_at = time.time() + 0.5 + phase_s
        keep = KeepUp() if keep_up else None
        samples, last_seq = _stream(client, frames, keep, svc, drone, start_at)
        t = np.array(samples)
        result["backlog_at_end"] = int(t[-1, 3])
        result["backlog_growth_frames_per_s"] = float(np.polyfit(t[:, 0], t[:, 3], 1)[0]) if len(t) > 2 else 0.0
        result["lag_told"] = _lag_told(t)
        summary = client.finish(last_seq, timeout=600)
        result["start_at"], result["done_at"] = start_at, time.time()
        result["drain_s"] = result["done_at"] - start_at - (len(frames) - 1) / RATE_HZ
        result["latency_ms"] = summary["latency_ms"]
        result["end_to_end_ms"] = summary["latency_samples_ms"]["end_to_end"]
        result["processed"] = summary["odometry"].get("frames", 0)
        result["sent"] = last_seq + 1
        result["skipped"] = 0 if keep is None else keep.skipped
        result["lost"] = result["sent"] - result["processed"] + client.stats.dropped
        result["deferred"] = client.stats.deferred
        result["bytes_per_frame"] = client.stats.bytes_sent / max(client.stats.sent, 1)
    finally:
        client.close()


def _scenario(frames, drones: int, link, keep_up: bool = True) -> tuple[list[dict], dict]:
    """Every drone's result, and the memory peaks and wall times of the run."""
    with tempfile.TemporaryDirectory(prefix="aerotraj-bench-service-") as tmp:
        svc = _Service(Path(tmp), drones)
        memory = _Memory(svc)
        try:
            results = [{} for _ in range(drones)]
            barrier = threading.Barrier(drones)
            threads = [threading.Thread(target=_fly, args=(svc, svc.tokens[i], f"d{i}", frames, link, keep_up,
                                                           results[i], barrier, i / (RATE_HZ * drones)))
                       for i in range(drones)]
            t0 = time.time()
            memory.start()
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        finally:
            memory.stop.set()
            memory.join(10)
            svc.stop()
    return results, {"wall_s": time.time() - t0, "memory": memory.report()}


def _table(latency: dict) -> dict:
    return {stage: {"mean_ms": round(latency[stage]["mean"], 1), "p99_ms": round(latency[stage]["p99"], 1),
                    "paper_mean_ms": PAPER_MS[stage][0], "paper_p99_ms": PAPER_MS[stage][1]} for stage in STAGES}


def load_run(frames, drones: int, keep_up: bool = True) -> dict:
    """N drones at once: latency, memory, throughput, lag told and frames skipped."""
    rs, run = _scenario(frames, drones, None, keep_up)
    ok = [r for r in rs if "error" not in r]
    e2e = np.concatenate([r["end_to_end_ms"] for r in ok]) if ok else np.zeros(0)
    processed = sum(r["processed"] for r in ok)
    span = max((r["done_at"] for r in ok), default=0.0) - min((r["start_at"] for r in ok), default=0.0)
    return {
        "drones": drones, "seconds": round(len(frames) / RATE_HZ, 1), "keep_up": keep_up,
        "sustained": len(ok) == drones and all(r["backlog_at_end"] <= SUSTAINED_BACKLOG_FRAMES and r["lost"] == 0 and not r["skipped"] for r in ok),
        "end_to_end_ms": {"mean": round(float(e2e.mean()), 1), "p50": round(float(np.percentile(e2e, 50)), 1),
                          "p99": round(float(np.percentile(e2e, 99)), 1)} if len(e2e) else None,
        "end_to_end_mean_ms_per_drone": [round(float(np.mean(r["end_to_end_ms"])), 1) for r in ok],
        "reconstruction_mean_ms": [round(r["latency_ms"]["reconstruction"]["mean"], 1) for r in ok],
        "memory_mib": run["memory"],
        "throughput_frames_per_s": round(processed / max(span, 1e-9), 2),
        "offered_frames_per_s": drones * RATE_HZ,
        "sent": [r.get("sent") for r in rs], "skipped": [r.get("skipped") for r in rs], "processed": [r.get("processed") for r in rs],
        "lost": [r.get("lost") for r in rs], "deferred": [r.get("deferred") for r in rs],
        "lag_told": [r.get("lag_told") for r in rs],
        "backlog_at_end_frames": [r.get("backlog_at_end") for r in rs],
        "model_ready_after_last_frame_s": [round(r["drain_s"], 2) for r in ok],
        "wall_s": round(run["wall_s"], 1),
        "errors": [r["error"] for r in rs if "error" in r],
    }


def _latency_table(frames) -> dict:
    """One drone, every frame sent, over loopback and over emulated LTE: the paper's table."""
    from aerotraj.cloud.netem import LTE

    out = {}
    for name, link in (("loopback", None), ("lte_3.8mbps_50ms", LTE)):
        r = _scenario(frames, 1, link, keep_up=False)[0][0]
        if "error" in r:
            out[name] = {"error": r["error"]}
            continue
        lat = r["latency_ms"]
        out[name] = {"stages": _table(lat), "lost": r["lost"],
                     # End to end minus the stages: waiting behind the previous frame, process hand-offs, the log's fsync.
                     "queueing_and_handoff_mean_ms": round(lat["end_to_end"]["mean"] - sum(lat[s]["mean"] for s in STAGES[:-1]), 1),
                     "bytes_per_frame": round(r["bytes_per_frame"]), "backlog_at_end": r["backlog_at_end"],
                     "model_ready_after_last_frame_s": round(r["drain_s"], 2)}
    e2e = out["loopback"].get("stages", {}).get("end_to_end", {})
    out["goal_loopback_end_to_end_ms"] = GOAL_E2E_MS
    out["goal_met"] = bool(e2e) and e2e["mean_ms"] <= GOAL_E2E_MS["mean"] and e2e["p99_ms"] <= GOAL_E2E_MS["p99"] and out["loopback"]["lost"] == 0
    return out


def run(drones: int = 0, seconds: float = DURATION_S, keep_up: bool = True) -> dict:
    """`drones` 0: the latency table and the load runs for LOAD_DRONES; else the load run of that many drones."""
    from aerotraj.errors import require

    require(0 <= drones <= 32, "drones", drones, "must be in [0, 32] (0: the latency table and 1, 2, 4 drones)")
    require(1 <= seconds <= 900, "seconds", seconds, "must be in [1, 900]")
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # the workers inherit it
    t0 = time.time()
    frames = _prepare(seconds)
    out: dict = {"frames": len(frames), "rate_hz": RATE_HZ, "sensor": "ouster-os1-64", "profile": "high",
                 "cpu_count": os.cpu_count(), "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
                 "prepare_s": round(time.time() - t0, 1)}
    if drones:
        out["load"] = [load_run(frames, drones, keep_up)]
    else:
        out.update(_latency_table(frames))
        out["load"] = [load_run(frames, n, keep_up) for n in LOAD_DRONES]
        out["max_sustained_drones"] = max([x["drones"] for x in out["load"] if x["sustained"]], default=0)
    out["sustained_rule"] = (f"every drone's service backlog <= {SUSTAINED_BACKLOG_FRAMES} frames when its flight ends, "
                             "no frame lost, none skipped")
    out["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()]
    return out
