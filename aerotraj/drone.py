"""The drone side: encode each frame, wrap it in a protocol message, send it, watch for commands.

`Mission`, `aerotraj fly`, `aerotraj process` and the benches all stream through here, so what the
cloud receives (timing fields, sessions, codec) is the same whoever sends it. A frame's per-point
times (`Frame.point_time`) travel inside the payload with its points, in every codec
(aerotraj.compress), so the cloud deskews from the drone's own times. The end-to-end clock starts
when the frame is taken, before it is encoded, as the paper's latency does.

When the cloud reports it is behind (protocol.Lag), a drone that cannot wait (a real flight, a
replay at the LiDAR's rate) sends fewer frames (`KeepUp`); the simulated mission instead waits
for the cloud (`Streamer.max_lag_frames`), as its clock can stop.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Iterable

import numpy as np

from aerotraj.errors import InputError
from aerotraj.frame import Frame

log = logging.getLogger("aerotraj.drone")


def stream_codec(frame: Frame) -> str:
    """The codec a drone would use: the range image for organised frames of a known LiDAR preset,
    exact float32 + zstd otherwise (a real bag's frame_id names no preset unless --lidar does)."""
    return "rangeimage" if frame.sensor and frame.ring is not None and frame.column is not None else "zstd-float"


def frame_message_of(frame: Frame, profile: str, slam_session: int = 0, codec: str | None = None) -> dict:
    """The frame message the drone sends: encoded, timed, wrapped (aerotraj.cloud.protocol).
    `codec` None: `stream_codec(frame)`."""
    from aerotraj.cloud.protocol import frame_message
    from aerotraj.compress.codec import encode

    captured = time.time()
    t0 = time.perf_counter()
    payload = encode(frame, profile, codec=codec or stream_codec(frame))
    enc_ms = (time.perf_counter() - t0) * 1e3
    return frame_message(frame, payload, enc_ms, captured, time.time(), slam_session=slam_session)


class KeepUp:
    """Which frames to send once the cloud is behind: every k-th, k from the frame rate the cloud
    can take now (90 % of the rate it says it sustains, less what works off the frames waiting
    within DRAIN_S), and at least a frame every MAX_GAP_S (a gap the cloud's odometry bridges on
    the IMU), until that takes every frame again. A cloud that keeps up gets every frame, whatever
    rate it reports. Never silent: `skipped` counts the frames left out, and starting and stopping
    to skip are logged. A skipped frame's IMU samples (and take-off, if it had one) travel with
    the next frame sent, so the cloud's odometry still sees every sample; sent frames are numbered
    on without gaps from the first frame's seq (the service wants consecutive seqs)."""

    STEADY, DRAIN_S, MAX_GAP_S = 0.9, 2.0, 1.0

    def __init__(self):
        self.skipped, self.stride = 0, 1
        self.seq: int | None = None  # the next sent frame's seq
        self._held: list[tuple[np.ndarray, object]] = []  # (imu, take_off) of the frames skipped since the last one sent
        self._last_t: float | None = None
        self._period: float | None = None  # s between the frames offered, smoothed

    def admit(self, frame: Frame, lag) -> Frame | None:
        """The frame to send for `frame` (renumbered, carrying the skipped frames' IMU), or None to skip it."""
        if self._last_t is not None and frame.t > self._last_t:
            dt = frame.t - self._last_t
            self._period = dt if self._period is None else 0.8 * self._period + 0.2 * dt
        self._last_t = frame.t
        self._set_stride(lag)
        if self.seq is not None and len(self._held) + 1 < self.stride:
            self._held.append((frame.imu, frame.take_off))
            self.skipped += 1
            return None
        held, self._held = self._held, []
        seq = int(frame.seq) if self.seq is None else self.seq
        self.seq = seq + 1
        if not held:
            return replace(frame, seq=seq) if seq != frame.seq else frame
        take_off = frame.take_off or next((t for _, t in held if t is not None), None)
        return replace(frame, seq=seq, imu=np.vstack([imu for imu, _ in held] + [frame.imu]), take_off=take_off)

    def _set_stride(self, lag) -> None:
        if lag is None or not lag.rate_hz or self._period is None or (self.stride == 1 and not lag.behind):
            return
        can_take = self.STEADY * lag.rate_hz - lag.frames / self.DRAIN_S  # frames per second
        most = max(1, int(self.MAX_GAP_S / self._period + 1e-9))
        stride = most if can_take <= 0 else min(most, max(1, math.ceil(1.0 / (self._period * can_take) - 1e-9)))
        if (stride == 1) != (self.stride == 1):
            log.warning("cloud %s (%.1f s, %d frames waiting, it sustains %.1f Hz): sending %s (%d skipped so far)",
                        "behind" if lag.behind else "keeping up", lag.age_s, lag.frames, lag.rate_hz,
                        "every frame" if stride == 1 else f"1 frame in {stride}", self.skipped)
        self.stride = stride


@dataclass
class Streamed:
    """What one streamed flight sent: frames, payload bytes per frame (frame time, bytes), the
    return_to_origin command the cloud sent (or None), frames skipped to keep up with the cloud."""

    frames: int = 0
    payload: list[tuple[float, int]] = field(default_factory=list)
    command: dict | None = None
    skipped: int = 0

    @property
    def bytes(self) -> int:
        return sum(n for _, n in self.payload)


class Streamer:
    """Streams frames through a `DroneClient`.

    `max_lag_frames`: do not run more than this many frames ahead of the cloud's pipeline, as a
    real flight at the LiDAR's rate would not outrun a cloud that keeps up (None: no pacing).
    `realtime`: send at the frames' own times on the wall clock (a replay; the drone side only).
    `keep_up`: skip frames while the cloud is behind (`KeepUp`; the sent frames are renumbered).
    """

    def __init__(self, client, profile: str, max_lag_frames: int | None = None, realtime: bool = False, codec: str | None = None,
                 keep_up: bool = False):
        self.client, self.profile, self.codec = client, profile, codec
        self.max_lag_frames, self.realtime = max_lag_frames, realtime
        self.keep_up = KeepUp() if keep_up else None
        self.last_seq = -1
        self._t_start: float | None = None

    @property
    def skipped(self) -> int:
        return 0 if self.keep_up is None else self.keep_up.skipped

    def send(self, frame: Frame, slam_session: int = 0) -> int | None:
        """Encode and send one frame; its payload size (None: skipped to keep up)."""
        sent = frame if self.keep_up is None else self.keep_up.admit(frame, self.client.lag)
        size = None
        if sent is not None:
            msg = frame_message_of(sent, self.profile, slam_session, self.codec)
            self.client.send_frame(msg)
            self.last_seq, size = int(sent.seq), len(msg["payload"])
        self._pace(frame)
        return size

    def _wait_processed(self, seq: int) -> None:
        """Until frame `seq` went through the cloud's pipeline (or was refused, so never will)."""
        rejected = getattr(getattr(self.client, "stats", None), "rejected", {})
        while self.client.processed_seq < seq and seq not in rejected:
            if self.client.failure:
                raise InputError("cloud", self.client.failure, "the service refused the drone")
            time.sleep(0.002)

    def _pace(self, frame: Frame) -> None:
        if self.max_lag_frames is not None:
            self._wait_processed(self.last_seq - self.max_lag_frames)
        if self.realtime:
            if self._t_start is None:
                self._t_start = time.monotonic() - frame.t
            wait = self._t_start + frame.t - time.monotonic()
            if wait > 0:
                time.sleep(wait)

    def stream(self, frames: Iterable[tuple[Frame, int]], stop_on_return: bool = False,
               on_command: Callable[[dict], None] | None = None, on_frame: Callable[[Frame], None] | None = None) -> Streamed:
        """Send every (frame, SLAM session); commands go to `on_command` as they arrive; with
        `stop_on_return` a return_to_origin command ends the flight there."""
        out, pending = Streamed(), []
        for frame, session in frames:
            size = self.send(frame, session)
            if size is not None:
                out.payload.append((float(frame.t), size))
                out.frames += 1
            out.skipped = self.skipped
            if on_frame is not None:
                on_frame(frame)
            pending = self._take_commands(pending + self.client.poll_commands(), out, on_command)
            if stop_on_return and out.command is not None:
                break
        else:
            if self.max_lag_frames is not None:  # paced: every frame's result (and command) before the flight ends
                self._wait_processed(self.last_seq)
                self._take_commands(pending + self.client.poll_commands(), out, on_command, every=True)
        return out

    def _take_commands(self, pending: list[dict], out: Streamed, on_command, every: bool = False) -> list[dict]:
        """Act on the commands that are due; the rest stay pending. Paced (`max_lag_frames`), a
        command is due once the drone has sent `max_lag_frames` frames after the frame it came
        with, whenever it arrived: the drone then turns at the same frame however loaded the
        machine is (the cloud sends a frame's command before its "processed", which the pacing
        waits for)."""
        due = lambda c: every or self.max_lag_frames is None or c.get("seq", -1) <= self.last_seq - self.max_lag_frames  # noqa: E731
        for cmd in [c for c in pending if due(c)]:
            if on_command is not None:
                on_command(cmd)
            if cmd.get("cmd") == "return_to_origin" and out.command is None:
                out.command = cmd
        return [c for c in pending if not due(c)]
