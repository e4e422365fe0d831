"""The mission orchestrator: recon -> rooftops -> collection plans -> streamed flights with drift
detection and recalibration -> the model and the report. It wires the modules and holds no
algorithm of its own.

The drone side (simulator + compression + client) runs here; the cloud side runs in the cloud
service (aerotraj.cloud), started on loopback unless a URL is given, each session's pipeline in its
own process. The flight loop is paced on the cloud: it does not run more than
`max_cloud_lag_frames` ahead of the pipeline, as a real flight at the LiDAR's rate would not, so
return-to-origin commands arrive with a realistic delay in flight time.

`frame_stride` streams every k-th LiDAR frame. At 1 m/s a spot stays in view for tens of frames,
so coverage at the target density (a per-frame figure) holds for any stride up to the overlap; it
is the knob that keeps a three-building demo inside minutes of compute on two cores.
"""

from __future__ import annotations

import asyncio
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, Field

from aerotraj.errors import InputError


class MissionConfig(BaseModel):
    lidar: str = "ouster-os1-64"
    density: float = Field(7.5, gt=0, description="target points/m² per frame")
    distance: float = Field(20.0, gt=0)
    speed: float = Field(1.0, gt=0)
    profile: str = "high"
    recon_profile: str = "high"
    frame_stride: int = Field(1, ge=1)
    recon_stride: int = Field(5, ge=1)  # recon tolerates 1 Hz (paper); 2 Hz by default
    recon_density: float = Field(3.0, gt=0, description="points/m² per frame on the roofs; sets the recon line spacing")
    recon: bool = True  # False: plan on the scene's true buildings
    recalibrate: bool = True
    positioning: Literal["slam", "gps", "fused"] = "slam"
    refine: bool = Field(True, description="slam positioning: the cloud refines each SLAM session's poses when it ends (keyframe pose graph with loop edges, aerotraj.slam.refine) before assembling the model")
    max_recalibrations: int = Field(3, ge=0)
    max_cloud_lag_frames: int = Field(2, ge=1)
    lte: bool = False
    seed: int = 0
    drift_rho_m: float | None = None
    battery_s: float = Field(25 * 60.0, gt=0)
    rerun: str | None = None  # live view of each collection session (aerotraj.viz.view_target)
    planner: Literal["aerotraj", "rectilinear"] = "aerotraj"  # rectilinear: the paper's AeroTraj-st baseline
    workers: int = Field(1, ge=1, description="buildings planned and reconstructed at once (Ray tasks when > 1)")


@dataclass
class FlownSegment:
    kind: str  # recon | collection | return | recalibration
    building: str
    t0: float
    t1: float
    positions: np.ndarray  # true positions, decimated, for pictures
    frames: int = 0
    bytes: int = 0


@dataclass
class BuildingResult:
    name: str
    truth_name: str | None
    plans: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    recalibrations: list = field(default_factory=list)
    flight_time_s: float = 0.0
    frames: int = 0
    bytes: int = 0
    # Added to the times this building's flights carried (they all start at recon's end, see
    # Mission.run) to place them on the one drone's mission clock.
    time_shift_s: float = 0.0


class LocalService:
    """The cloud service on loopback in a background thread (its sessions in worker processes)."""

    def __init__(self, data_dir: Path, pipeline_config: dict | None = None):
        from aerotraj.cloud.server import CloudService, ServiceConfig

        self.service = CloudService(data_dir, ServiceConfig(pipeline_config=pipeline_config or {}))
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        port = asyncio.run_coroutine_threadsafe(self.service.start("127.0.0.1", 0), self.loop).result(30)
        self.url = f"ws://127.0.0.1:{port}"
        self.token = self.service.registry.add("aerotraj-drone")
        return self

    def __exit__(self, *exc):
        asyncio.run_coroutine_threadsafe(self.service.stop(), self.loop).result(60)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=10)


class Mission:
    def __init__(self, scene, config: MissionConfig, work_dir: Path, progress: Callable[[str, float, float], None] | None = None):
        from aerotraj.lidar import preset

        self.scene, self.config, self.dir = scene, config, Path(work_dir)
        self.spec = preset(config.lidar)
        self.progress = progress or (lambda phase, done, total: None)
        self.segments: list[FlownSegment] = []
        self.clock = 0.0  # mission time (s) at the start of the next flight
        self.seq = 0  # next frame's sequence number in the current cloud session
        self.flight_index = 0
        self.bandwidth: list[tuple[float, int]] = []  # (mission t, payload bytes)
        self.recon_summary: dict = {}
        self.buildings: list = []

    # ------------------------------------------------------------------ streaming one flight
    def _stream(self, client, flight, kind: str, building: str, stride: int, profile: str, slam_session: int, watch: bool):
        """Fly `flight`, stream every `stride`-th frame; stop early on a return_to_origin command
        when `watch`. Each sub-tour of the plan is its own SLAM session (`slam_session` + its index):
        sub-tours start and end at the origin, where the LiDAR mount changes and SLAM closes the
        loop (paper, "Graph Generation"). Returns (command or None, local time flown, last session)."""
        from aerotraj.cloud.protocol import frame_message
        from aerotraj.compress.codec import encode

        n = len(flight)
        t_local = 0.0
        positions, nbytes, sent = [], 0, 0
        command = None
        for k, frame in flight.strided(stride):
            t_local = float(frame.t)
            frame.shift_time(self.clock)
            frame.seq = self.seq
            session = slam_session + int(flight.motion.tour[int(flight.motion.index(t_local))])
            c0 = time.perf_counter()
            payload = encode(frame, profile)
            enc_ms = (time.perf_counter() - c0) * 1e3
            now = time.time()
            client.send_frame(frame_message(frame, payload, enc_ms, now, now, slam_session=session))
            self.bandwidth.append((frame.t, len(payload)))
            positions.append(frame.pose_true[:3, 3])
            nbytes += len(payload)
            sent += 1
            self.seq += 1
            while self.seq - 1 - client.processed_seq > self.config.max_cloud_lag_frames:
                if client.failure:
                    raise InputError("cloud", client.failure, "the service refused the drone")
                time.sleep(0.002)
            self.progress(f"{kind} {building}", k + 1, n)
            if watch:
                for cmd in client.poll_commands():
                    if cmd.get("cmd") == "return_to_origin":
                        command = cmd
                if command is not None:
                    break
        self.segments.append(FlownSegment(kind, building, self.clock, self.clock + t_local, np.array(positions)[:: max(1, 10 // stride)], sent, nbytes))
        self.clock += t_local + 1.0 / self.spec.rate_hz
        return command, t_local, session

    def _fly(self, plan):
        from aerotraj.sim.flight import fly

        self.flight_index += 1
        return fly(self.scene, plan, self.spec, seed=self.config.seed * 1000 + self.flight_index)

    def _client(self, service, session: str, kind: str, mission: dict):
        from aerotraj.cloud.client import DroneClient
        from aerotraj.cloud.netem import LTE

        self.seq = 0  # sequence numbers count per cloud session

        return DroneClient(service.url, "aerotraj-drone", service.token, session, link=LTE if self.config.lte else None,
                           kind=kind, mission=mission).start()

    def _mission_settings(self) -> dict:
        f = self.scene.frame
        m = {"origin": [f.lat0, f.lon0, f.alt0], "density": self.config.density, "recalibrate": self.config.recalibrate,
             "positioning": self.config.positioning}
        if self.config.drift_rho_m is not None:
            m["drift"] = {"rho_m": self.config.drift_rho_m}
        if not self.config.refine:
            m["refine"] = {"enabled": False}
        return m

    def _service_settings(self) -> dict:
        """Settings of the loopback service itself (the drone's hello may not set these)."""
        return {} if self.config.rerun is None else {"rerun": self.config.rerun}

    # ------------------------------------------------------------------ phases
    def recon(self, service) -> list:
        from aerotraj.plan.recon import plan_recon
        from aerotraj.world.building import load_buildings

        nominal = max(b.top - b.base for b in self.scene.buildings)
        ground = float(np.median([b.base for b in self.scene.buildings]))
        plan = plan_recon(self.scene.buildings, self.spec, nominal_roof_height=nominal, ground=ground, density=self.config.recon_density,
                          origin=self.scene.origin + np.array([0, 0, 0.5]), max_duration=self.config.battery_s)
        self.recon_plan = plan
        client = self._client(service, "recon", "recon", self._mission_settings())
        try:
            self._stream(client, self._fly(plan), "recon", "area", self.config.recon_stride, self.config.recon_profile, 0, False)
            self.recon_summary = client.finish(self.seq - 1)
        finally:
            client.close()
        if "error" in self.recon_summary:
            raise RuntimeError(f"recon pipeline failed: {self.recon_summary['error']}")
        return load_buildings(Path(self.recon_summary["buildings_geojson"]), self.scene.frame) if self.recon_summary.get("buildings") else []

    def collect(self, service, building, index: int) -> BuildingResult:
        from aerotraj.plan.collection import (
            Clearance, PlannerConfig, SafeConnector, cell_nodes_visited, default_origin, plan_remaining, run_collection)
        from aerotraj.sim.flight import SENSOR_HEIGHT_ON_GROUND
        from aerotraj.plan.baseline import plan_rectilinear
        from aerotraj.plan.flightplan import FlightPlan, Segment, SubTour

        cfg = PlannerConfig(density=self.config.density, distance=self.config.distance, speed=self.config.speed,
                            battery_s=self.config.battery_s)
        # The take-off pad is where the drone stands: on the terrain there, not at the building's
        # base height from recon (the demo's house pad was 0.36 m under the ground, so the LiDAR saw
        # only the terrain's underside for the first seconds of each tour and SLAM started 0.4 m off).
        pad = default_origin(building, cfg.distance)
        pad[2] = float(self.scene.ground_height(pad[:1], pad[1:2])[0]) + SENSOR_HEIGHT_ON_GROUND
        run = run_collection(building, self.spec, cfg, origin=pad)
        result = BuildingResult(building.name, self._truth_match(building))
        # AeroTraj-st flies the rectilinear plan first; recalibration re-plans its remaining cells like AeroTraj.
        first = run.plan if self.config.planner == "aerotraj" else plan_rectilinear(building, self.spec, cfg.density, cfg.distance, cfg.speed, origin=pad)
        result.plans.append(first)
        remaining = {g.surface: list(range(1, g.n_nodes)) for g in run.graphs}
        session = f"building-{index}"
        client = self._client(service, session, "collection", self._mission_settings())
        connector = SafeConnector(building, Clearance(building), cfg.distance, cfg.margin)
        plan, slam_session, start_clock = first, 0, self.clock
        try:
            while plan is not None:
                flight = self._fly(plan)
                flight_start = self.clock
                kind = "collection" if slam_session == 0 else "recalibration"
                watch = self.config.recalibrate and len(result.recalibrations) < self.config.max_recalibrations
                command, t_flown, last_session = self._stream(client, flight, kind, building.name, self.config.frame_stride,
                                                              self.config.profile, slam_session, watch)
                # Cells whose waypoints the drone passed before the drift began are done.
                good_until = t_flown if command is None else float(command["last_good_t"]) - flight_start
                times = flight.motion.t
                flown = flight.motion.position[(times <= good_until)]
                for surface, done in cell_nodes_visited(run, flown).items():
                    remaining[surface] = [n for n in remaining[surface] if n not in done]
                if command is None:
                    break
                here = flight.motion.position[int(np.searchsorted(times, t_flown))]
                tour = plan.tour_of_leg(int(flight.motion.leg[int(np.searchsorted(times, t_flown))]))
                back = np.vstack([here, connector.via(here, plan.origin), plan.origin])
                back = back[np.r_[True, np.linalg.norm(np.diff(back, axis=0), axis=1) > 1e-6]]
                if len(back) >= 2:
                    ret = FlightPlan(back, [Segment("transit", "transit")] * (len(back) - 1),
                                     [SubTour("return", "transit", 0, len(back) - 1, tour.spin_axis, tour.azimuth_zero, cfg.speed)],
                                     speed=cfg.speed, origin=plan.origin)
                    self._stream(client, self._fly(ret), "return", building.name, self.config.frame_stride, self.config.profile, last_session, False)
                    result.plans.append(ret)
                slam_session = last_session + 1
                result.recalibrations.append({"t": self.clock, "reason": command.get("reason", ""), "position": here.round(2).tolist(),
                                              "remaining_cells": {k: len(v) for k, v in remaining.items()}})
                plan = plan_remaining(run, remaining, cfg)
                if plan is not None:
                    result.plans.append(plan)
            # The cloud refines each SLAM session and assembles the model now: a minute at full size.
            self.progress(f"refine + model {building.name}", 0, 1)
            result.summary = client.finish(self.seq - 1, timeout=1800)
            self.progress(f"refine + model {building.name}", 1, 1)
        finally:
            client.close()
        if "error" in result.summary:
            raise RuntimeError(f"collection pipeline for {building.name} failed: {result.summary['error']}")
        result.flight_time_s = self.clock - start_clock
        segs = [s for s in self.segments if s.building == building.name]
        result.frames, result.bytes = sum(s.frames for s in segs), sum(s.bytes for s in segs)
        return result

    def _truth_match(self, building) -> str | None:
        """The true building whose footprint overlaps the discovered one most."""
        best, name = 0.0, None
        for b in self.scene.buildings:
            a = b.polygon.intersection(building.polygon).area
            if a > best:
                best, name = a, b.name
        return name

    def run(self) -> None:
        """Recon (or the scene's buildings), then collection per building; results on `self`.

        One drone flies the buildings one after the other, but each building's planning, flights
        and cloud session depend only on the mission state after recon: building i flies from the
        recon's end clock with flight seeds from `flight_index + 100 i` (building 0 exactly as a
        lone building would). So with `config.workers` > 1 the buildings run as Ray tasks at once
        (the same Ray runtime when one is up, else a local one with `workers` CPUs), each task a
        drone client of this mission's cloud service, whose sessions run in their own processes;
        the results are then laid end to end on the mission clock (segments, bandwidth and
        recalibration times shifted by the flight time of the buildings before), identical to
        workers = 1 for the same seed."""
        import copy
        from types import SimpleNamespace

        self.dir.mkdir(parents=True, exist_ok=True)
        with LocalService(self.dir / "cloud", self._service_settings()) as service:
            t0 = time.time()
            self.buildings = self.recon(service) if self.config.recon else list(self.scene.buildings)
            self.recon_wall_s = time.time() - t0
            endpoint = SimpleNamespace(url=service.url, token=service.token)  # what collect's client needs
            clock0, index0 = self.clock, self.flight_index

            def collect_alone(mission, building, index):
                m = copy.copy(mission)
                m.segments, m.bandwidth, m.clock, m.flight_index = [], [], clock0, index0 + 100 * index
                result = m.collect(endpoint, building, index)
                return result, m.segments, m.bandwidth, m.clock - clock0

            if self.config.workers == 1 or len(self.buildings) < 2:
                outs = [collect_alone(self, b, i) for i, b in enumerate(self.buildings)]
            else:
                import ray

                started = not ray.is_initialized()
                if started:
                    ray.init(num_cpus=self.config.workers, include_dashboard=False, log_to_driver=False,
                             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
                try:
                    quiet = copy.copy(self)
                    quiet.progress = lambda phase, done, total: None  # the driver's progress bar stays here
                    task = ray.remote(num_cpus=1, max_retries=0)(collect_alone)
                    outs = ray.get([task.remote(quiet, b, i) for i, b in enumerate(self.buildings)])
                finally:
                    if started:
                        ray.shutdown()
            self.results = []
            for result, segments, bandwidth, flown in outs:
                shift = self.clock - clock0
                for seg in segments:
                    seg.t0, seg.t1 = seg.t0 + shift, seg.t1 + shift
                for r in result.recalibrations:
                    r["t"] += shift
                result.time_shift_s = shift
                self.segments += segments
                self.bandwidth += [(t + shift, n) for t, n in bandwidth]
                self.clock += flown
                self.results.append(result)
            self.flight_index = index0 + 100 * len(self.buildings)


def run_demo(scene, config: MissionConfig, out: Path, progress=None) -> dict:
    """Run a mission and write everything into `out`. Work happens in out/.work; the products are
    moved up only when the mission succeeded, report.json last, so a failed run leaves no file
    that looks complete."""
    from aerotraj.report import write_products

    out = Path(out)
    work = out / ".work"
    if work.exists():
        shutil.rmtree(work)
    for stale in ("report.json", "report.html"):
        (out / stale).unlink(missing_ok=True)
    t0 = time.time()
    mission = Mission(scene, config, work, progress)
    mission.run()
    report = write_products(mission, work, time.time() - t0)
    for p in sorted(work.iterdir()):
        if p.name in ("cloud", "report.json"):
            continue
        target = out / p.name
        if target.exists():
            shutil.rmtree(target) if target.is_dir() else target.unlink()
        p.replace(target)
    (work / "report.json").replace(out / "report.json")
    shutil.rmtree(work, ignore_errors=True)
    return report
