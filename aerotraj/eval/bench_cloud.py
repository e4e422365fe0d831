"""`aerotraj bench service [--drones N] [--seconds S] [--keep-up BOOL]`: the cloud offload on
loopback at 10 Hz per drone.

Without `--drones`: per-stage latency of one drone (paper, Table "fast 3D reconstruction over
LTE"), with no added delay and over an emulated LTE uplink, then the load runs for LOAD_DRONES.
With `--drones N`: only the load run of N drones at once, each replaying `--seconds` of flight:
end-to-end latency (mean, p50, p99 over every drone's frames), memory (RSS of this process, which
hosts the service and the drones' threads, and of the session workers; peaks while flying),
throughput (frames through the pipelines per second, from the first frame sent to the last
session done), and the lag each drone was told (protocol.Lag) and the frames it skipped to keep
up (aerotraj.drone.KeepUp; `--keep-up false` sends every frame however far behind the cloud is).

The frames (simulated OS1-64 over the small-rect scene, stand-in loop) are simulated and encoded
(`high` profile) up front, so the drone side costs nothing while streaming; each frame's measured
encoding time is reported as its compression stage and counted in its end-to-end latency
(captured_at = send time - encoding time). Drones are threads pacing frames in real time; the
service runs in this process on its own event loop, its pipelines in worker processes.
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
MEMORY_EVERY_S = 0.5
PAPER_MS = {  # Table "fast 3D reconstruction over LTE": mean, p99
    "compression": (88.2, 109.45),
    "network": (104.0, 409.9),
    "decompression": (8.9, 11.7),
    "reconstruction": (33.3, 87.8),
    "end_to_end": (234.0, 552.1),
}
GOAL_E2E_MS = {"mean": 50.0, "p99": 120.0}


def _prepare(duration: float) -> list[tuple[object, bytes, float]]:
    """(frame, payload, encoding ms) for `duration` seconds of simulated OS1-64 frames."""
    from aerotraj.compress.codec import encode
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    flight = fly(world, standin_plan(world), preset("ouster-os1-64"), config=SimConfig(duration=duration))
    out = []
    for frame in flight.frames():
        t0 = time.perf_counter()
        payload = encode(frame, "high")
        out.append((frame, payload, (time.perf_counter() - t0) * 1e3))
    return out


def _rss_mib(pid: int) -> float:
    """Resident memory of process `pid` (0 when it is gone)."""
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / (1 << 20)
    except (OSError, IndexError, ValueError):
        return 0.0


class _Memory(threading.Thread):
    """Peaks of this process's RSS and of the session workers' RSS together, sampled while it runs."""

    def __init__(self, svc):
        super().__init__(daemon=True)
        self.svc, self.stop, self.process_mib, self.workers_mib, self.workers = svc, threading.Event(), 0.0, 0.0, 0

    def run(self) -> None:
        while not self.stop.wait(MEMORY_EVERY_S):
            try:
                pids = [s.worker.pid for s in list(self.svc.service.sessions.values())]
            except RuntimeError:  # the service's loop changed the sessions meanwhile
                continue
            self.process_mib = max(self.process_mib, _rss_mib(os.getpid()))
            self.workers_mib = max(self.workers_mib, sum(_rss_mib(p) for p in pids))
            self.workers = max(self.workers, len(pids))


def _backlog(svc, session: str) -> int:
    """Frames durably logged but not yet through the pipeline."""
    s = svc.service.sessions.get(session)
    return 0 if s is None else len(s.backlog)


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
        samples.append((now - start_at, lag.age_s if lag else 0.0, lag.frames if lag else 0, _backlog(svc, drone)))
    return samples, last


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
        result["lag_told"] = {"max_age_s": round(float(t[:, 1].max()), 2), "mean_age_s": round(float(t[:, 1].mean()), 2),
                              "end_age_s": round(float(t[-1, 1]), 2), "max_frames": int(t[:, 2].max())}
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
    from aerotraj.cloud.local import LocalService

    with tempfile.TemporaryDirectory(prefix="aerotraj-bench-service-") as tmp:
        svc = LocalService(Path(tmp), {"write_model": False}).start()
        memory = _Memory(svc)
        try:
            results = [{} for _ in range(drones)]
            barrier = threading.Barrier(drones)
            threads = [threading.Thread(target=_fly, args=(svc, svc.service.registry.add(f"d{i}"), f"d{i}", frames, link, keep_up,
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
            svc.stop()
    run = {"wall_s": time.time() - t0, "process_rss_peak_mib": round(memory.process_mib), "workers_rss_peak_mib": round(memory.workers_mib),
           "workers": memory.workers}
    return results, run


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
        "memory_mib": {"process_rss_peak": run["process_rss_peak_mib"], "workers_rss_peak": run["workers_rss_peak_mib"],
                       "total_peak": run["process_rss_peak_mib"] + run["workers_rss_peak_mib"], "workers": run["workers"]},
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
