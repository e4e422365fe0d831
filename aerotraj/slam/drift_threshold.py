"""Algorithm 1's thresholds from the GPS error model, at the false-alarm rate asked for.

On a clean flight the SLAM trajectory's own shape error (decimetres over a session) is far below a
code receiver's metres, so after the alignment onto GPS what is left is the GPS error, less what
the alignment absorbed. For a receiver better than the odometry (RTK) it is not: the detector
stops these thresholds at floors for the odometry's own error (DriftConfig.odometry_rho_m,
odometry_kappa_m; measured by `aerotraj bench drift`, whose flights carry that error). The GPS
error model (as aerotraj.sim.sensors simulates and a receiver of that class shows): per axis a
first-order Gauss-Markov bias b (1-sigma `bias`, correlation time `tau`) plus white noise w
(1-sigma `noise`), at `rate_hz` fixes per second.

Segment test. Let e_i = b_i + w_i be the horizontal error of fix i (the vertical too with
`rmse_axes` "xyz"). The alignment of everything flown so far removes at least the mean error
m_k = mean(e_0 .. e_k) (the translation part; the rotation part absorbs a little more, so leaving
it out errs towards larger thresholds, i.e. fewer false alarms). Segment j of n fixes then has

    RMSE_jk^2 = mean_{i in j} |e_i - m_k|^2 = var_j + |mean_j(e) - m_k|^2,

a within-segment spread plus the squared distance of the segment's mean error from the flight's.
Every check k re-judges every segment so far, so a flight alarms iff M = max_{k, j} RMSE_jk > rho.

Rate test. The segment test must wait for the drift to exceed the bias's largest excursion over
a whole flight (metres); the bias's *change* over a short lag is much smaller (over 30 s with
tau = 120 s, 2 sigma^2 (1 - exp(-30/120)) per axis: about 1 m), so a drift that grows is seen
sooner as a change of the residual. D_k = |mean residual over the last `rate_window_s` - the
same `rate_lag_s` earlier|; the alignment's translation cancels in the difference, so on a clean
flight D_k is the change of the window-mean error. A flight alarms iff R = max_k D_k > kappa.

Both laws have no closed form (the checks overlap, the bias wanders over minutes), so they are
drawn by a Monte Carlo of the error model alone: `flights` seeded flights of `flight_duration_s`,
the bias sampled once per check period (its change within one, ~0.2 m per axis at 1 s, is left
out), the white noise entering by its mean square (2 noise^2 in RMSE^2, 4 noise^2 / fixes per
window in D^2; its spread about that is centimetres), segments of
`segment_length_m / speed` seconds (the path is measured in metres: slower flight means longer
segments, steadier RMSEs and a smaller M, so the fastest nominal speed is the conservative one),
the trailing segment judged from half full and no verdict before `min_align_points` fixes, as the
detector does. rho and kappa are the (1 - a/2) quantiles of M and R, so at most a share a =
`false_alarm_rate` of clean flights of that length ever alarm (the union bound: half the budget
each). They depend only on the model's parameters and are deterministic (fixed seed), so they
are cached: in the process, and on disk (`cache_dir`), because a draw takes tens of CPU seconds
and every process that builds a DriftConfig (each cloud session, each CLI call) would pay it.

Scaling: M and R are homogeneous in the error (doubling every sigma doubles both), so with the
vertical left out the thresholds are proportional to the fixes' total horizontal 1-sigma, std_h
= hypot(bias, noise); the detector rescales the model to the std_h its receiver reports.
Written here: a few vectorised NumPy lines over cumulative sums; no library draws these statistics.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.signal import lfilter

from aerotraj.atomic_file import write_text_atomically
from aerotraj.errors import require


class GpsErrorModel(BaseModel):
    """The receiver's error: 1-sigma per horizontal axis (bias, noise), vertical (bias_v, noise_v),
    metres; the bias's correlation time tau (s); fixes per second. Defaults: aerotraj.sim's GPS."""

    model_config = ConfigDict(extra="forbid", frozen=True)  # frozen: hashable, so the threshold is cached per model

    bias: float = Field(1.5, ge=0)
    noise: float = Field(0.3, ge=0)
    tau: float = Field(120.0, gt=0)
    bias_v: float = Field(3.0, ge=0)
    noise_v: float = Field(0.5, ge=0)
    rate_hz: float = Field(5.0, gt=0)

    @property
    def std_h(self) -> float:
        return math.hypot(self.bias, self.noise)

    @property
    def std_v(self) -> float:
        return math.hypot(self.bias_v, self.noise_v)

    def scaled_to(self, std_h: float, std_v: float | None = None) -> "GpsErrorModel":
        """The same model with its horizontal (vertical) sigmas scaled to a total of std_h (std_v)."""
        require(std_h > 0 and math.isfinite(std_h), "std_h", std_h, "must be a positive number of metres")
        kh = std_h / self.std_h if self.std_h > 0 else 0.0
        kv = kh if std_v is None or not (std_v > 0 and math.isfinite(std_v)) or self.std_v == 0 else std_v / self.std_v
        return self.model_copy(update=dict(bias=self.bias * kh, noise=self.noise * kh, bias_v=self.bias_v * kv, noise_v=self.noise_v * kv))


@dataclass(frozen=True)
class Schedule:
    """How the detector judges: segment duration (s), checks, the rules for a verdict."""

    segment_s: float
    check_period_s: float
    flight_duration_s: float
    min_segment_points: int
    min_align_points: int
    vertical: bool  # the RMSE over x, y and z (rmse_axes "xyz")
    rate_lag_s: float = 0.0  # 0: no rate test
    rate_window_s: float = 5.0


def _bias(model: GpsErrorModel, n: int, dt: float, flights: int, vertical: bool, rng: np.random.Generator) -> np.ndarray:
    """(flights, n, axes) stationary Gauss-Markov bias sampled every dt seconds."""
    axes = 3 if vertical else 2
    sig_b = np.array([model.bias, model.bias, model.bias_v][:axes])
    phi = math.exp(-dt / model.tau)
    drive = rng.standard_normal((flights, n, axes), dtype=np.float32) * np.float32(math.sqrt(1 - phi * phi))
    x0 = rng.standard_normal((flights, 1, axes), dtype=np.float32)
    bias, _ = lfilter([1.0], [1.0, -phi], drive, axis=1, zi=phi * x0)
    return (bias * sig_b).astype(np.float32)  # float32: half the memory traffic; sums are taken in float64


def flight_maxima(model: GpsErrorModel, schedule: Schedule, flights: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(M, R) of `flights` seeded clean flights: the largest segment RMSE and the largest residual
    change (zeros without the rate test) that any of their checks sees."""
    s = schedule
    dt = max(s.check_period_s, 1.0 / model.rate_hz)  # one bias sample per check
    per = dt * model.rate_hz  # fixes per sample
    n = int(s.flight_duration_s / dt)
    seg = max(int(round(s.segment_s / dt)), 1)
    half = max((seg + 1) // 2, math.ceil(s.min_segment_points / per))
    first = math.ceil(max(s.min_align_points, 3) / per)
    require(n >= max(first, half) and seg * per >= s.min_segment_points, "flight_duration_s", s.flight_duration_s, "too short for one verdict")
    white = np.array([model.noise, model.noise, model.noise_v][: 3 if s.vertical else 2])
    rng = np.random.default_rng(seed)
    M, R = np.empty(flights), np.zeros(flights)
    for b0 in range(0, flights, 500):  # batches keep the arrays to a few tens of MB
        b = _bias(model, n, dt, min(500, flights - b0), s.vertical, rng)
        M[b0 : b0 + len(b)] = _segment_maxima(b, float((white**2).sum()), first, seg, half)
        if s.rate_lag_s > 0:
            window = max(int(round(s.rate_window_s / dt)), 1)
            diff_white = float((white**2).sum()) * 2.0 / (window * per)  # the white noise's in a difference of two window means
            R[b0 : b0 + len(b)] = _rate_maxima(b, diff_white, first, window, max(int(round(s.rate_lag_s / dt)), 1))
    return M, R


def _segment_maxima(b: np.ndarray, white: float, first: int, seg: int, half: int) -> np.ndarray:
    """max over checks (one per sample from `first` on) and judged segments of the RMSE after the mean is removed."""
    B, n, _ = b.shape
    c1 = np.concatenate([np.zeros((B, 1, b.shape[2])), np.cumsum(b, axis=1, dtype=np.float64)], axis=1)
    c2 = np.concatenate([np.zeros((B, 1)), np.cumsum((b**2).sum(axis=2), axis=1, dtype=np.float64)], axis=1)
    ends = np.arange(first, n + 1)  # samples seen at each check
    m = c1[:, ends] / ends[None, :, None]  # (B, K, axes): the mean removed at each check
    full = n // seg
    bounds = np.arange(full + 1) * seg
    mean_j = (c1[:, bounds[1:]] - c1[:, bounds[:-1]]) / seg  # complete segments (B, J, axes)
    var_j = (c2[:, bounds[1:]] - c2[:, bounds[:-1]]) / seg - (mean_j**2).sum(axis=2)
    # A complete segment j is judged by every check from its end on: |mean_j - m_k|^2 for k >= k_j.
    # At its end exactly; after that m_k moves slowly, so on a grid of checks a segment apart
    # (a denser grid changes no quantile measurably).
    at_end = m[:, np.minimum(np.searchsorted(ends, bounds[1:]), len(ends) - 1)]
    best = np.where(ends[-1] >= bounds[1:], var_j + ((mean_j - at_end) ** 2).sum(axis=2), 0.0).max(axis=1)
    grid = np.arange(0, len(ends), seg)
    judged = ends[grid][None, :] >= bounds[1:, None]  # (J, K): check k sees segment j complete
    if judged.any():
        d2 = sum((mean_j[:, :, None, a] - m[:, None, grid, a]) ** 2 for a in range(b.shape[2]))
        best = np.maximum(best, np.where(judged[None], d2 + var_j[:, :, None], 0.0).max(axis=(1, 2)))
    # The trailing segment at each check, once it holds `half` samples.
    start = (ends // seg) * seg
    ok = ends - start >= half
    if ok.any():
        st, en = start[ok], ends[ok]
        ct = (en - st)[None, :]
        s1 = (c1[:, en] - c1[:, st]) / ct[..., None]
        trail = (c2[:, en] - c2[:, st]) / ct - (s1**2).sum(axis=2) + ((s1 - m[:, ok]) ** 2).sum(axis=2)
        best = np.maximum(best, trail.max(axis=1))
    return np.sqrt(best + white)


def _rate_maxima(b: np.ndarray, white: float, first: int, window: int, lag: int) -> np.ndarray:
    """max over checks of |mean of the last `window` samples - the same `lag` samples earlier|, with
    the white noise's mean square `white` added."""
    B, n, axes = b.shape
    c1 = np.concatenate([np.zeros((B, 1, axes)), np.cumsum(b, axis=1, dtype=np.float64)], axis=1)
    ends = np.arange(max(first, lag + window), n + 1)
    if not len(ends):
        return np.zeros(B)
    now = (c1[:, ends] - c1[:, ends - window]) / window
    then = (c1[:, ends - lag] - c1[:, ends - lag - window]) / window
    return np.sqrt(((now - then) ** 2).sum(axis=2).max(axis=1) + white)


def cache_dir() -> Path:
    """Where drawn thresholds are kept between processes: $AEROTRAJ_CACHE_DIR, else
    $XDG_CACHE_HOME/aerotraj (~/.cache/aerotraj)."""
    given = os.environ.get("AEROTRAJ_CACHE_DIR")
    return Path(given) if given else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "aerotraj"


def _cache_path(model: GpsErrorModel, schedule: Schedule, rate: float, flights: int, seed: int) -> Path:
    """The file of one draw, named by everything it depends on: its inputs, this module's code and
    the versions of the libraries that draw (NumPy's generator, SciPy's filter)."""
    import scipy

    source = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
    key = json.dumps([source, np.__version__, scipy.__version__, model.model_dump(), asdict(schedule), rate, flights, seed], sort_keys=True)
    return cache_dir() / f"drift-thresholds-{hashlib.sha256(key.encode()).hexdigest()[:32]}.json"


@lru_cache(maxsize=32)
def calibrated_thresholds(model: GpsErrorModel, schedule: Schedule, false_alarm_rate: float, flights: int = 4000, seed: int = 0) -> tuple[float, float | None]:
    """(rho, kappa) in metres such that at most `false_alarm_rate` of clean flights under `model`
    ever alarm, half the rate for each test; kappa None without the rate test. Read from the disk
    cache when an identical draw is there; an unreadable entry is drawn again and replaced."""
    require(0 < false_alarm_rate < 1, "false_alarm_rate", false_alarm_rate, "must be between 0 and 1")
    rate = false_alarm_rate / 2 if schedule.rate_lag_s > 0 else false_alarm_rate
    require(flights * rate >= 20, "flights", flights, f"too few to estimate the {rate:g} tail (need 20 / rate)")
    path = _cache_path(model, schedule, rate, flights, seed)
    try:
        rho, kappa = json.loads(path.read_text())["thresholds"]
        return float(rho), None if kappa is None else float(kappa)
    except (OSError, ValueError, KeyError, TypeError):
        pass
    M, R = flight_maxima(model, schedule, flights, seed)
    thresholds = float(np.quantile(M, 1.0 - rate)), float(np.quantile(R, 1.0 - rate)) if schedule.rate_lag_s > 0 else None
    try:  # written whole or not at all: another process may be reading or drawing the same entry
        write_text_atomically(path, json.dumps({"thresholds": thresholds}))
    except OSError:
        pass  # an unwritable cache only costs the draw next time
    return thresholds
