"""The simulated drone: flies plans through the simulated world on the mission clock and streams
each frame to the cloud through the drone side's `Streamer` (aerotraj.drone), as a real drone
would. It is part of the simulator: what it knows of the world (the ground where it is put
down, its true positions for the report's pictures) is the simulator's; what it sends is only
what a real drone's sensors give.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from aerotraj.defaults import DEFAULT_PROFILE
from aerotraj.drone import Streamer, frame_message_of


@dataclass(frozen=True)
class FlownSegment:
    """One flight of the drone on the mission clock, for the report: its kind (recon | collection
    | return | recalibration), building, start and end times, true positions (decimated, for
    pictures; the simulator's), frames and payload bytes streamed."""

    kind: str
    building: str
    t0: float
    t1: float
    positions: np.ndarray
    frames: int = 0
    bytes: int = 0

    def shifted(self, dt: float) -> "FlownSegment":
        return replace(self, t0=self.t0 + dt, t1=self.t1 + dt)


@dataclass(frozen=True)
class Flown:
    """What one `SimulatedDrone.fly` did: the command that cut it short (None: flown to the end),
    the local time flown, the SLAM session of its last frame, and the simulated flight."""

    command: dict | None
    t_flown: float
    last_session: int
    flight: object  # aerotraj.sim.flight.Flight


class SimulatedDrone:
    """The one drone of a mission, simulated: flies plans through the world, streams each
    frame to the cloud, and keeps the mission clock (flights follow one another).

    `on_flight(plan, flight) -> flight` sees each simulated flight before it streams (the
    experiments keep them, or cut one short)."""

    def __init__(self, scene, spec, seed: int, max_lag_frames: int, progress=None, on_flight=None, lte: bool = False,
                 sim=None):
        from aerotraj.sim.flight import SimConfig

        self.scene, self.spec, self.seed = scene, spec, seed
        self.sim = sim or SimConfig()  # the simulated sensors of every flight
        self.max_lag_frames, self.lte = max_lag_frames, lte
        self.progress = progress or (lambda phase, done, total: None)
        self.on_flight = on_flight
        self.clock = 0.0  # mission time (s) at the start of the next flight
        self.flight_index = 0
        self.seq = 0  # next frame's sequence number in the current cloud session
        self.segments: list[FlownSegment] = []
        self.bandwidth: list[tuple[float, int]] = []  # (mission t, payload bytes)

    def pad(self, xy) -> np.ndarray:
        """The surveyed take-off pad at `xy`: where the LiDAR stands when the drone is put down there."""
        from aerotraj.sim.flight import pad_height

        return np.array([float(xy[0]), float(xy[1]), pad_height(self.scene, float(xy[0]), float(xy[1]))])

    def connect(self, endpoint, session: str, kind: str, settings: dict):
        """A started DroneClient for a new cloud session (sequence numbers count per session)."""
        from aerotraj.cloud.client import DroneClient
        from aerotraj.cloud.netem import LTE

        self.seq = 0
        return DroneClient(endpoint.url, "aerotraj-drone", endpoint.token, session, link=LTE if self.lte else None,
                           kind=kind, mission=settings).start()

    def fly(self, client, plan, kind: str, building: str, stride: int, profile: str, slam_session: int, watch: bool) -> Flown:
        """Fly `plan`, stream every `stride`-th frame; stop early on a return_to_origin command
        when `watch`. Each sub-tour of the plan is its own SLAM session (`slam_session` + its index):
        sub-tours start and end at the origin, where the LiDAR mount changes and SLAM closes the
        loop (paper, "Graph Generation")."""
        from aerotraj.sim.flight import fly

        self.flight_index += 1
        flight = fly(self.scene, plan, self.spec, seed=self.seed * 1000 + self.flight_index, config=self.sim)
        if self.on_flight is not None:
            flight = self.on_flight(plan, flight)
        n = len(flight)
        positions = []
        last = {"t": 0.0, "session": slam_session}  # local time and session of the latest frame sent

        def frames():
            for k, frame in flight.strided(stride):
                last["t"] = float(frame.t)
                last["session"] = slam_session + int(flight.motion.tour[int(flight.motion.index(last["t"]))])
                frame.shift_time(self.clock)
                frame.seq = self.seq
                self.seq += 1
                positions.append(frame.pose_true[:3, 3])
                self.progress(f"{kind} {building}", k + 1, n)
                yield frame, last["session"]

        streamed = Streamer(client, profile, max_lag_frames=self.max_lag_frames).stream(frames(), stop_on_return=watch)
        self.bandwidth += streamed.payload
        self.segments.append(FlownSegment(kind, building, self.clock, self.clock + last["t"],
                                          np.array(positions)[:: max(1, 10 // stride)], streamed.frames, streamed.bytes))
        self.clock += last["t"] + 1.0 / self.spec.rate_hz
        return Flown(streamed.command if watch else None, last["t"], last["session"], flight)


def flight_messages(flight, stride: int = 1, profile: str = DEFAULT_PROFILE, session: int = 0, t_offset: float = 0.0,
                    seq0: int = 0, start: int = 0, stop: int | None = None) -> list[dict]:
    """Protocol frame messages of frames start, start + stride, ... of a simulated flight, as
    `SimulatedDrone` streams them (for feeding a pipeline directly): every IMU sample since the previous streamed frame, times moved by
    `t_offset` (a later flight of the same mission), seq from `seq0`."""
    out = []
    for n, (_, frame) in enumerate(flight.strided(stride, start, stop)):
        frame.shift_time(t_offset)
        frame.seq = seq0 + n
        out.append(frame_message_of(frame, profile, slam_session=session))
    return out
