"""The drone's true motion along a `FlightPlan`: position, attitude and mount on a fine time grid.

Model (what a multirotor flying an autopilot waypoint mission does):

* Path: the plan's polyline. The drone comes to a stop (and hovers `dwell` seconds) at the first and
  last waypoint, at every corner sharper than `corner_deg` (ArduPilot/PX4 missions stop at sharp
  turns) and at every sub-tour boundary, where the LiDAR mount changes while hovering.
* Speed: between stops a trapezoidal profile at the sub-tour's speed, limited by `accel_max`.
* Smoothing: the position is convolved with a Gaussian (sigma `smooth_s`), the airframe's finite
  response. A unit-mass positive kernel cannot raise |acceleration| above `accel_max` on the
  trapezoid; at the gentle corners the drone flies through it rounds the turn (its sigma grows so
  the turn's velocity change also stays within `accel_max`).
* Attitude: yaw fixed at plan.yaw. Roll/pitch tilt the thrust axis onto a + g (tilt = atan(a/g)),
  plus wind gusts: per axis an Ornstein-Uhlenbeck process (sigma `gust_deg`, tau `gust_tau`)
  low-passed by the attitude loop (tau `attitude_tau`) so rates stay finite.
* Wind (`wind`, off by default): a mean wind with gusts that displaces the drone from the track
  until its position controller brings it back, the thrust tilted against the wind's drag
  (aerotraj.sim.wind).
* Mount (body <- sensor) per sub-tour: R_yaw^T @ SubTour.rotation(), so world <- sensor =
  world <- body(t) @ mount.

Velocity and acceleration are finite differences of the smoothed positions; the IMU
(aerotraj/sim/sensors.py) differentiates the same arrays, so IMU and truth agree by construction.
Hand-written because no library profiles a multirotor's waypoint mission; SciPy does the filters.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field
from scipy.ndimage import gaussian_filter1d
from scipy.signal import lfilter
from scipy.spatial.transform import Rotation

from aerotraj.plan.flightplan import FlightPlan
from aerotraj.sim.wind import WindConfig, deviation, height_profile, wind_velocity

GRAVITY = 9.80665


class KinematicsConfig(BaseModel):
    accel_max: float = Field(1.0, gt=0, description="m/s², along-track acceleration limit")
    corner_deg: float = Field(20.0, ge=0, le=180, description="stop at turns sharper than this")
    dwell: float = Field(1.0, ge=0, description="s hovering at each stop")
    smooth_s: float = Field(0.2, gt=0, description="s, Gaussian sigma of the airframe response")
    gust_deg: float = Field(1.0, ge=0, description="deg, 1-sigma roll/pitch from wind gusts")
    gust_tau: float = Field(2.0, gt=0, description="s, gust correlation time")
    attitude_tau: float = Field(0.3, gt=0, description="s, attitude loop time constant")
    wind: WindConfig = Field(default_factory=WindConfig)


def rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ar1(rng: np.random.Generator, n: int, dt: float, sigma: float, tau: float, shape=()) -> np.ndarray:
    """Stationary first-order Gauss-Markov (discrete OU) samples, (n, *shape)."""
    phi = math.exp(-dt / tau)
    noise = rng.standard_normal((n, *shape)) * sigma * math.sqrt(1 - phi * phi)
    x0 = rng.standard_normal(shape) * sigma
    out, _ = lfilter([1.0], [1.0, -phi], noise, axis=0, zi=(phi * x0)[None])
    return out


def low_pass(x: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """First-order low-pass along axis 0, starting at x[0]."""
    a = 1 - math.exp(-dt / tau)
    out, _ = lfilter([a], [1.0, a - 1], x, axis=0, zi=((1 - a) * x[0])[None])
    return out


@dataclass
class Motion:
    """Truth on a uniform grid t = k / rate: world <- body poses, derivatives, plan bookkeeping."""

    rate: float
    t: np.ndarray  # (N,)
    position: np.ndarray  # (N, 3) ENU metres
    velocity: np.ndarray  # (N, 3)
    accel: np.ndarray  # (N, 3)
    rotation: np.ndarray  # (N, 3, 3) world <- body
    leg: np.ndarray  # (N,) int, leg (segment) index being flown
    mounts: np.ndarray  # (tours, 3, 3) body <- sensor per sub-tour
    tour: np.ndarray  # (N,) int, sub-tour index in force

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def index(self, t) -> np.ndarray:
        """Grid index at or before time t."""
        return np.clip(np.floor(np.asarray(t) * self.rate + 1e-9).astype(int), 0, len(self.t) - 1)

    def pose_body(self, i: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation[i]
        T[:3, 3] = self.position[i]
        return T

    def mount(self, i: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.mounts[self.tour[i]]
        return T

    def pose_sensor(self, i: int) -> np.ndarray:
        return self.pose_body(i) @ self.mount(i)

    def sensor_poses_at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World <- sensor at arbitrary times, (rotations (n, 3, 3), positions (n, 3)): position
        linear and attitude slerped between the grid samples around each time (the grid is fine
        enough that gusts and turns are smooth across one step), the mount of the sub-tour in force."""
        x = np.clip(np.asarray(times, float) * self.rate, 0, len(self.t) - 1)
        i = np.minimum(np.floor(x + 1e-9).astype(int), len(self.t) - 2) if len(self.t) > 1 else np.zeros(len(x), int)
        j = np.minimum(i + 1, len(self.t) - 1)
        frac = np.clip(x - i, 0.0, 1.0)
        position = self.position[i] + frac[:, None] * (self.position[j] - self.position[i])
        step = Rotation.from_matrix(np.einsum("nji,njk->nik", self.rotation[i], self.rotation[j])).as_rotvec()
        body = self.rotation[i] @ Rotation.from_rotvec(step * frac[:, None]).as_matrix()
        return body @ self.mounts[self.tour[np.where(frac < 0.5, i, j)]], position


def _stops(plan: FlightPlan, corner_deg: float) -> list[int]:
    wp = plan.waypoints
    tour_id = [plan.tours.index(plan.tour_of_leg(i)) for i in range(len(wp) - 1)]
    stops = [0]
    for i in range(1, len(wp) - 1):
        a, b = wp[i] - wp[i - 1], wp[i + 1] - wp[i]
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        turn = math.degrees(math.acos(np.clip(a @ b / (na * nb), -1, 1))) if na > 1e-9 and nb > 1e-9 else 180.0
        if turn > corner_deg or tour_id[i] != tour_id[i - 1]:
            stops.append(i)
    stops.append(len(wp) - 1)
    return stops


def _arc_length_profile(plan: FlightPlan, cfg: KinematicsConfig, rate: float):
    """Arc length s(t) on the grid (trapezoids between stops, dwell at each stop) and the leg flown."""
    cum = np.concatenate([[0.0], np.cumsum(plan.leg_lengths)])
    stops = _stops(plan, cfg.corner_deg)
    a = cfg.accel_max
    # Pieces: start time, duration, start s, length, peak speed (0 = hover), first and last leg.
    # A hover's first half belongs to the leg just flown, its second half to the next one: the
    # mount changes mid-hover at the shared waypoint, where the smoothed motion has come to rest.
    pieces = []
    t0 = 0.0
    for k in range(len(stops) - 1):
        i, j = stops[k], stops[k + 1]
        pieces.append((t0, cfg.dwell / 2, cum[i], 0.0, 0.0, max(i - 1, 0), max(i - 1, 0)))
        pieces.append((t0 + cfg.dwell / 2, cfg.dwell / 2, cum[i], 0.0, 0.0, i, i))
        t0 += cfg.dwell
        length = cum[j] - cum[i]
        v = min(plan.tour_of_leg(i).speed, math.sqrt(length * a))
        T = length / v + v / a if length > 0 else 0.0
        pieces.append((t0, T, cum[i], length, v, i, j - 1))
        t0 += T
    pieces.append((t0, cfg.dwell, cum[-1], 0.0, 0.0, len(cum) - 2, len(cum) - 2))
    t_end = t0 + cfg.dwell
    t = np.arange(int(math.floor(t_end * rate + 1e-9)) + 1) / rate
    P = np.array(pieces)
    k = np.clip(np.searchsorted(P[:, 0], t, side="right") - 1, 0, len(P) - 1)
    Tm, L, v = P[k, 1], P[k, 3], P[k, 4]
    tau = np.clip(t - P[k, 0], 0, Tm)
    t_acc = v / a
    s_acc = 0.5 * a * tau**2
    s_cruise = 0.5 * a * t_acc**2 + v * (tau - t_acc)
    s_dec = L - 0.5 * a * (Tm - tau) ** 2
    ds = np.where(tau < t_acc, s_acc, np.where(tau <= Tm - t_acc, s_cruise, s_dec))
    s = P[k, 2] + np.clip(ds, 0, L)
    leg = np.clip(np.searchsorted(cum, s, side="right") - 1, P[k, 5], P[k, 6]).astype(int)
    return t, s, cum, leg, stops


def simulate_motion(plan: FlightPlan, cfg: KinematicsConfig, rng: np.random.Generator, rate: float = 200.0, duration: float | None = None,
                    rest_z: float | None = None) -> Motion:
    """The flown motion of `plan`. `rest_z`: the track's height where the drone would stand on the
    ground under its start (the wind's height profile starts there; None: the wind at full
    strength everywhere)."""
    t, s, cum, leg, stops = _arc_length_profile(plan, cfg, rate)
    dt = 1.0 / rate
    raw = np.stack([np.interp(s, cum, plan.waypoints[:, c]) for c in range(3)], axis=1)
    # Gentle corners are flown through: widen the smoothing so their velocity jump fits accel_max.
    wp = plan.waypoints
    sigma = cfg.smooth_s
    for i in range(1, len(wp) - 1):
        if i in stops:
            continue
        a_dir, b_dir = wp[i] - wp[i - 1], wp[i + 1] - wp[i]
        na, nb = np.linalg.norm(a_dir), np.linalg.norm(b_dir)
        dv = plan.tour_of_leg(i).speed * np.linalg.norm(b_dir / nb - a_dir / na)
        sigma = max(sigma, dv / (cfg.accel_max * math.sqrt(2 * math.pi)))
    pos = gaussian_filter1d(raw, sigma * rate, axis=0, mode="nearest")
    gust = low_pass(ar1(rng, len(t), dt, math.radians(cfg.gust_deg), cfg.gust_tau, (2,)), dt, cfg.attitude_tau)
    drag = np.zeros(3)
    if cfg.wind.active:  # drawn after the gusts, so a flight without wind is as it was
        wind = wind_velocity(cfg.wind, len(t), dt, rng)
        if rest_z is not None:  # by height above the ground: none on the pad
            wind *= height_profile(cfg.wind, pos[:, 2] - rest_z)[:, None]
        off = deviation(cfg.wind, wind, dt)
        pos = pos + off
        drag = cfg.wind.drag * (wind - np.gradient(off, dt, axis=0))  # the wind's drag on the drone
    vel = np.gradient(pos, dt, axis=0)
    acc = np.gradient(vel, dt, axis=0)

    # Thrust axis along a + g less the wind's drag, expressed in the yaw frame, gives roll and pitch.
    Rz = rot_z(plan.yaw)
    thrust = (acc - drag + [0.0, 0.0, GRAVITY]) @ Rz  # rows: Rz^T @ (a - drag + g)
    thrust /= np.linalg.norm(thrust, axis=1, keepdims=True)
    roll = -np.arcsin(np.clip(thrust[:, 1], -1, 1))
    pitch = np.arctan2(thrust[:, 0], thrust[:, 2])
    roll = roll + gust[:, 0]
    pitch = pitch + gust[:, 1]
    R_tilt = Rotation.from_euler("YX", np.column_stack([pitch, roll])).as_matrix()  # Ry(pitch) @ Rx(roll)
    R = Rz[None] @ R_tilt

    tour_index = {id(tr): n for n, tr in enumerate(plan.tours)}
    tour = np.array([tour_index[id(plan.tour_of_leg(i))] for i in range(len(wp) - 1)])[leg]
    mounts = np.stack([Rz.T @ tr.rotation() for tr in plan.tours])
    # A flight stopped early is the prefix of the whole one: smoothing a cut path would brake it
    # at the cut, and the IMU would read that phantom stop as a violent tilt.
    n = len(t) if duration is None else min(len(t), int(math.floor(duration * rate + 1e-9)) + 1)
    return Motion(rate, t[:n], pos[:n], vel[:n], acc[:n], R[:n], leg[:n], mounts, tour[:n])
