"""Deskewing: every point of a rolling sweep moved into the sensor frame at the sweep's stamp.

A spinning LiDAR measures each column from where the sensor was at that column's firing time;
placing the whole sweep at one pose smears every wall by the motion during the sweep (10 cm at
1 m/s, and more from turns: 0.1 rad over 100 ms moves a point at 30 m by 30 cm). As FAST-LIO2's
back-propagation does, the sensor's motion across the sweep is integrated from the IMU samples at
IMU rate (gyro for the rotation, the accelerometer with gravity removed on top of the velocity for
the translation), relative to the state at the stamp, and each point is moved by the motion at
its own time:

    x_ref = R(tau) x + p(tau),  with (R, p) = sensor(t) <- sensor(t + tau)

Between IMU samples a sample's rate holds over the interval that ends at its stamp (the odometry's
convention); beyond the last sample (a source whose frames carry IMU only up to their stamp) the
last rate holds. Without any IMU sample the rotation follows `SweepState.rate` (e.g. the last
frame-to-frame turn) and the translation the velocity.

Written here because no library offers deskewing as a function of NumPy arrays: small_gicp and
KISS-ICP take no IMU, and KISS-ICP's own deskew (a constant velocity between its last two poses) is
what its baseline keeps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.spatial.transform import Rotation


GRAVITY = np.array([0.0, 0.0, -9.80665])  # m/s², world ENU

# Motion nodes across a sweep: 3 ms apart over 100 ms, where linear interpolation of the rotation
# is exact to 1e-6 rad at 1 rad/s.
GRID_NODES = 33


@dataclass(frozen=True)
class SweepState:
    """The motion state at the sweep's stamp that the IMU does not give: the velocity and gravity
    in the sensor frame at the stamp, and the IMU biases (body frame)."""

    velocity: np.ndarray  # (3,) m/s, sensor frame at the stamp
    gravity: np.ndarray  # (3,) m/s², sensor frame at the stamp
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rate: np.ndarray = field(default_factory=lambda: np.zeros(3))  # rad/s, sensor frame, when no IMU covers the sweep


def _rates(imu: np.ndarray, times: np.ndarray, mount_R: np.ndarray, state: SweepState) -> tuple[np.ndarray, np.ndarray]:
    """Angular rate and specific force (sensor frame) holding over [times[i], times[i+1])."""
    if not len(imu):
        n = len(times) - 1
        return np.tile(state.rate, (n, 1)), np.tile(-state.gravity, (n, 1))
    mid = 0.5 * (times[:-1] + times[1:])
    k = np.minimum(np.searchsorted(imu[:, 0], mid, side="left"), len(imu) - 1)
    omega = (imu[k, 4:7] - state.gyro_bias) @ mount_R  # rows: mount^T @ (w - b)
    force = (imu[k, 1:4] - state.accel_bias) @ mount_R
    return omega, force


@numba.njit(cache=True, nogil=True)
def _exp(w):  # pragma: no cover - compiled
    """Rotation matrix of the rotation vector w (Rodrigues)."""
    theta = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / (theta * theta)) * (K @ K)


@numba.njit(cache=True, nogil=True)
def _integrate(nodes, omega, force, velocity, gravity):  # pragma: no cover - compiled
    """Rotation, velocity and position at each node, integrated outwards from the node at tau = 0
    (nodes sorted, one of them 0): piecewise-constant rate and force between nodes. Compiled: a
    Python loop over the sweep's IMU intervals cost as much as moving all of its points."""
    n = len(nodes)
    R = np.empty((n, 3, 3))
    v = np.empty((n, 3))
    p = np.empty((n, 3))
    zero = 0
    while nodes[zero] != 0.0:
        zero += 1
    R[zero], v[zero], p[zero] = np.eye(3), velocity, 0.0
    for i in range(zero + 1, n):  # forwards over [nodes[i-1], nodes[i])
        dt = nodes[i] - nodes[i - 1]
        a = R[i - 1] @ force[i - 1] + gravity
        R[i] = R[i - 1] @ _exp(omega[i - 1] * dt)
        p[i] = p[i - 1] + v[i - 1] * dt + 0.5 * a * dt * dt
        v[i] = v[i - 1] + a * dt
    for i in range(zero - 1, -1, -1):  # backwards over [nodes[i], nodes[i+1])
        dt = nodes[i + 1] - nodes[i]
        R[i] = R[i + 1] @ _exp(-omega[i] * dt)
        a = R[i] @ force[i] + gravity
        v[i] = v[i + 1] - a * dt
        p[i] = p[i + 1] - v[i + 1] * dt + 0.5 * a * dt * dt
    return R, v, p


def sweep_motion(tau: np.ndarray, imu: np.ndarray, t_ref: float, mount_R: np.ndarray, state: SweepState) -> tuple[np.ndarray, np.ndarray]:
    """sensor(t_ref) <- sensor(t_ref + tau) for each of the sorted times `tau`: (R (n, 3, 3), p (n, 3)).

    `imu`: (M, 7) rows (t, specific force, angular rate; body frame); `mount_R`: body <- sensor."""
    tau = np.asarray(tau, float)
    imu = np.asarray(imu, float).reshape(-1, 7)
    lo, hi = min(float(tau[0]), 0.0), max(float(tau[-1]), 0.0)
    inside = imu[(imu[:, 0] > t_ref + lo) & (imu[:, 0] < t_ref + hi), 0] - t_ref if len(imu) else np.zeros(0)
    nodes = np.unique(np.concatenate([[lo, 0.0, hi], inside]))
    omega, force = _rates(imu, nodes + t_ref, mount_R, state)
    if len(nodes) == 1:
        return np.broadcast_to(np.eye(3), (len(tau), 3, 3)).copy(), np.zeros((len(tau), 3))
    R, v, p = _integrate(nodes, np.ascontiguousarray(omega, float), np.ascontiguousarray(force, float),
                         np.asarray(state.velocity, float), np.asarray(state.gravity, float))
    # Each time from its node below (the last node: from the one before it, so tau == hi is exact).
    k = np.clip(np.searchsorted(nodes, tau, side="right") - 1, 0, len(nodes) - 2)
    dt = tau - nodes[k]
    a = np.einsum("nij,nj->ni", R[k], force[k]) + state.gravity
    R_tau = R[k] @ Rotation.from_rotvec(omega[k] * dt[:, None]).as_matrix()
    p_tau = p[k] + v[k] * dt[:, None] + 0.5 * a * (dt * dt)[:, None]
    return R_tau, p_tau


@numba.njit(cache=True, nogil=True)
def _apply(points, tau, lo, scale, table):  # pragma: no cover - compiled
    """Each point through the motion interpolated between its two grid nodes (see `deskew`)."""
    n, last = len(points), len(table) - 2
    out = np.empty_like(points)
    for i in range(n):
        x = (tau[i] - lo) * scale
        k = min(max(int(x), 0), last)
        f = x - k
        a, b = table[k], table[k + 1]
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        for r in range(3):
            m0 = a[3 * r] + f * (b[3 * r] - a[3 * r])
            m1 = a[3 * r + 1] + f * (b[3 * r + 1] - a[3 * r + 1])
            m2 = a[3 * r + 2] + f * (b[3 * r + 2] - a[3 * r + 2])
            t = a[9 + r] + f * (b[9 + r] - a[9 + r])
            out[i, r] = m0 * px + m1 * py + m2 * pz + t
    return out


def deskew(points: np.ndarray, point_time: np.ndarray, imu: np.ndarray, t_ref: float, mount_R: np.ndarray,
           state: SweepState) -> np.ndarray:
    """The points (sensor frame at each point's own time) in the sensor frame at `t_ref`, float32.

    The motion is computed on GRID_NODES times across the sweep and interpolated linearly to each
    point (its rotation matrix entries and translation) in one compiled pass over the points:
    NumPy's gathers and broadcasts over a (N, 12) table cost several times the whole odometry
    budget for deskewing (docs/measurements.md, "Deskewing")."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    tau = np.asarray(point_time, float).reshape(-1)
    if not len(points):
        return points
    lo, hi = float(tau.min()), float(tau.max())
    grid = np.linspace(lo, hi, GRID_NODES) if hi > lo else np.array([lo, lo + 1.0])
    R, p = sweep_motion(grid, imu, t_ref, np.asarray(mount_R, float), state)
    table = np.hstack([R.reshape(-1, 9), p])  # (nodes, 12): row-major R, then p
    return _apply(points, tau, lo, (GRID_NODES - 1) / (hi - lo) if hi > lo else 0.0, table)


def deskew_placed(frame, pose: np.ndarray, velocity: np.ndarray, imu: np.ndarray) -> None:
    """Deskew `frame` in place for a backend that placed it at `pose` (world <- sensor at its stamp)
    moving at `velocity` (world, m/s) with no IMU state of its own: biases taken as zero, the
    rotation from the gyro in `imu` (none: no rotation). Its point times are cleared."""
    R = np.asarray(pose, float)[:3, :3]
    state = SweepState(R.T @ np.asarray(velocity, float), R.T @ GRAVITY)
    frame.points = deskew(frame.points, frame.point_time, imu, float(frame.t), np.asarray(frame.mount, float)[:3, :3], state)
    frame.point_time = None
