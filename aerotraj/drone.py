"""The drone side: encode each frame, wrap it in a protocol message, send it, watch for commands.

`Mission`, `aerotraj fly`, `aerotraj process` and the benches all stream through here, so what the
cloud receives (timing fields, sessions, codec) is the same whoever sends it. A frame's per-point
times (`Frame.point_time`) travel inside the payload with its points, in every codec
(aerotraj.compress), so the cloud deskews from the drone's own times. The end-to-end clock starts
when the frame is taken, before it is encoded, as the paper's latency does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

from aerotraj.errors import InputError
from aerotraj.frame import Frame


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


@dataclass
class Streamed:
    """What one streamed flight sent: frames, payload bytes per frame (frame time, bytes), the
    return_to_origin command the cloud sent (or None)."""

    frames: int = 0
    payload: list[tuple[float, int]] = field(default_factory=list)
    command: dict | None = None

    @property
    def bytes(self) -> int:
        return sum(n for _, n in self.payload)


class Streamer:
    """Streams frames through a `DroneClient`.

    `max_lag_frames`: do not run more than this many frames ahead of the cloud's pipeline, as a
    real flight at the LiDAR's rate would not outrun a cloud that keeps up (None: no pacing).
    `realtime`: send at the frames' own times on the wall clock (a replay; the drone side only).
    """

    def __init__(self, client, profile: str, max_lag_frames: int | None = None, realtime: bool = False, codec: str | None = None):
        self.client, self.profile, self.codec = client, profile, codec
        self.max_lag_frames, self.realtime = max_lag_frames, realtime
        self.last_seq = -1
        self._t_start: float | None = None

    def send(self, frame: Frame, slam_session: int = 0) -> int:
        """Encode and send one frame; its payload size."""
        msg = frame_message_of(frame, self.profile, slam_session, self.codec)
        self.client.send_frame(msg)
        self.last_seq = int(frame.seq)
        self._pace(frame)
        return len(msg["payload"])

    def _pace(self, frame: Frame) -> None:
        if self.max_lag_frames is not None:
            while self.last_seq - self.client.processed_seq > self.max_lag_frames:
                if self.client.failure:
                    raise InputError("cloud", self.client.failure, "the service refused the drone")
                time.sleep(0.002)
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
        out = Streamed()
        for frame, session in frames:
            out.payload.append((float(frame.t), self.send(frame, session)))
            out.frames += 1
            if on_frame is not None:
                on_frame(frame)
            for cmd in self.client.poll_commands():
                if on_command is not None:
                    on_command(cmd)
                if cmd.get("cmd") == "return_to_origin" and out.command is None:
                    out.command = cmd
            if stop_on_return and out.command is not None:
                break
        return out
