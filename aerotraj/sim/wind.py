"""Wind: a mean wind with Dryden-scaled gusts that pushes the drone off its track, and the
position controller that pulls it back with a lag (off by default: `speed` 0).

* Wind velocity (ENU, m/s): the mean `speed` blowing from `from_deg` (clockwise from north, as
  weather reports give it) plus gusts, per axis a first-order Gauss-Markov process (the Dryden
  spectrum's first-order form) with the low-altitude scales of MIL-F-8785C at `height`: sigma_w =
  0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4, L_w = h, L_u = L_v =
  h / (0.177 + 0.000823 h)^1.2 (h in feet; W20 the wind at 20 ft, from `speed` by the standard's
  logarithmic profile, z0 = 0.15 ft), correlation time L / speed (frozen turbulence carried past a
  drone that holds its position by the mean wind). `gust_sigma` / `gust_length` override the
  horizontal scales.
* Height: the wind (mean and gusts) at the drone's height above the ground (where it stands on
  its landing gear, when the simulation knows the ground) follows the standard's logarithmic
  profile (z0 = 0.15 ft), `speed` at `height`, so none acts on the pad:
  resting on its landing gear the drone is not pushed, and its AHRS takes roll and pitch from an
  accelerometer at rest (aerotraj.sim.sensors.simulate_take_off), not from one shaken by gusts.
* The drone: linear rotor drag, the wind's acceleration drag * (wind - deviation velocity), with
  `drag` (1/s) such that a survey drone of the DJI Matrice 300 class holds its rated 15 m/s wind at
  a 30 deg tilt (g tan 30 / 15); rotor drag is linear in airspeed (Faessler, Franchi and
  Scaramuzza, "Differential flatness of quadrotor dynamics subject to rotor drag", RA-L 2018).
* The controller: PX4's cascaded multicopter position loop at its default gains (position P ->
  velocity setpoint, velocity PID -> acceleration; MPC_XY_P 0.95, MPC_XY_VEL_P/I/D_ACC 1.8 / 0.4 /
  0.2, MPC_Z_P 1.0, MPC_Z_VEL_P/I_ACC 4.0 / 2.0), without its tilt or speed limits. Per axis the
  deviation e from the commanded track then follows E/W = drag s / ((1 + Kd) s³ + (drag + Kd Kp +
  Kv) s² + (Kv Kp + Ki) s + Ki Kp): a gust displaces the drone, the integrator removes a steady
  wind's offset. The thrust also tilts into the wind (aerotraj.sim.kinematics), so the IMU feels it.

Hand-written (a few lines on SciPy's filters); the filter starts settled in the first wind sample.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, Field
from scipy.signal import cont2discrete, lfilter, lfilter_zi

FT = 0.3048  # m


class WindConfig(BaseModel):
    speed: float = Field(0.0, ge=0, le=20, description="m/s, mean wind at the flight's height (0: no wind)")
    from_deg: float = Field(270.0, description="deg clockwise from north the wind blows from")
    height: float = Field(20.0, gt=0, le=300, description="m above ground the turbulence scales are taken at")
    gust_sigma: float | None = Field(None, ge=0, description="m/s, horizontal gust 1-sigma; None: MIL-F-8785C")
    gust_length: float | None = Field(None, gt=0, description="m, horizontal gust scale length; None: MIL-F-8785C")
    drag: float = Field(0.38, gt=0, description="1/s, linear rotor drag per unit mass")
    xy_gains: tuple[float, float, float, float] = Field((0.95, 1.8, 0.4, 0.2), description="position P, velocity P, I, D")
    z_gains: tuple[float, float, float, float] = Field((1.0, 4.0, 2.0, 0.0), description="position P, velocity P, I, D")

    @property
    def active(self) -> bool:
        return self.speed > 0 or bool(self.gust_sigma)


def turbulence(cfg: WindConfig) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma (m/s) and scale length (m) of the gusts per ENU axis (MIL-F-8785C, low altitude)."""
    h = max(cfg.height / FT, 10.0)  # feet
    w20 = cfg.speed * math.log(20.0 / 0.15) / math.log(h / 0.15)
    sigma_w = 0.1 * w20
    sigma_u = sigma_w / (0.177 + 0.000823 * h) ** 0.4 if cfg.gust_sigma is None else cfg.gust_sigma
    length_u = h * FT / (0.177 + 0.000823 * h) ** 1.2 if cfg.gust_length is None else cfg.gust_length
    return np.array([sigma_u, sigma_u, sigma_w]), np.array([length_u, length_u, h * FT])


def wind_velocity(cfg: WindConfig, n: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) ENU wind on a grid of step dt: the mean plus the gusts."""
    from aerotraj.sim.kinematics import ar1

    to = math.radians(cfg.from_deg + 180.0)  # the direction it blows to, clockwise from north
    mean = cfg.speed * np.array([math.sin(to), math.cos(to), 0.0])
    sigma, length = turbulence(cfg)
    airspeed = max(cfg.speed, 1.0)
    gusts = np.column_stack([ar1(rng, n, dt, 1.0, length[i] / airspeed) * sigma[i] for i in range(3)])
    return mean + gusts


def height_profile(cfg: WindConfig, above_ground: np.ndarray) -> np.ndarray:
    """The wind's share of `speed` at each height (m) above where the drone stands on the ground:
    the logarithmic profile, 1 at `height`, 0 within the roughness length."""
    z0 = 0.15 * FT
    h = np.maximum(np.asarray(above_ground, float), z0)
    return np.log(h / z0) / math.log(max(cfg.height, 2 * z0) / z0)


def deviation(cfg: WindConfig, wind: np.ndarray, dt: float) -> np.ndarray:
    """(n, 3) position deviation from the commanded track under `wind` (the closed loop above)."""
    out = np.empty_like(wind)
    for i, (kp, kv, ki, kd) in enumerate((cfg.xy_gains, cfg.xy_gains, cfg.z_gains)):
        k = cfg.drag
        num, den = [k, 0.0], [1.0 + kd, k + kd * kp + kv, kv * kp + ki, ki * kp]
        b, a, _ = cont2discrete((num, den), dt, method="bilinear")
        b = np.ravel(b)
        out[:, i], _ = lfilter(b, a, wind[:, i], zi=lfilter_zi(b, a) * wind[0, i])
    return out
