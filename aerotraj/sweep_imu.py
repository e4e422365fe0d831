"""IMU samples attached to sweeps while a recording streams in (MCAP recordings, ROS bags).

A frame carries the IMU samples after the previous frame's last point up to its own sweep's last
point (`Frame.imu`), so the sweep's own motion is in it. A reader meets a cloud before the samples
of its later part (a sweep stamped at its start is logged once it has ended), so a frame waits
here until a sample past its last point, the next cloud or the end of the recording shows that no
more of its samples can come.
"""

from __future__ import annotations

import numpy as np

from aerotraj.frame import IMU_COLUMNS, Frame


def sweep_end(frame: Frame) -> float:
    """Time (s) of the frame's last point: its stamp plus its latest point time (the stamp when it
    has no point times)."""
    pt = frame.point_time
    return frame.t + float(pt.max()) if pt is not None and len(pt) else frame.t


class SweepImu:
    """Frames in, each with its IMU samples out, in order (see the module docstring)."""

    def __init__(self):
        self._rows: list[list[float]] = []
        self._waiting: tuple[Frame, float] | None = None

    def sample(self, row) -> list[Frame]:
        """Take one IMU row (IMU_COLUMNS); returns the frame whose sweep ended before it, if any."""
        self._rows.append([float(v) for v in row])
        return self.finish() if self._waiting is not None and self._waiting[1] < row[0] else []

    def sweep(self, frame: Frame, end: float | None = None) -> list[Frame]:
        """Queue `frame`, whose last point is at `end` (default `sweep_end(frame)`); returns the
        frame before it, whose sweep is over now."""
        ready = self.finish()
        self._waiting = (frame, sweep_end(frame) if end is None else float(end))
        return ready

    def finish(self) -> list[Frame]:
        """The waiting frame with the samples up to its last point (at the end of the recording)."""
        if self._waiting is None:
            return []
        frame, end = self._waiting
        self._waiting = None
        frame.imu = np.array([r for r in self._rows if r[0] <= end], float).reshape(-1, len(IMU_COLUMNS))
        self._rows = [r for r in self._rows if r[0] > end]
        return [frame]
