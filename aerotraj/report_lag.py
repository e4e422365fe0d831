"""The report's cloud lag: per cloud session (recon and each building), how far its pipeline was
behind the frames it had logged over the flight, from the (frame t, frames waiting, age of the
oldest s) samples the service keeps as each frame arrives (summary "lag_samples",
aerotraj.cloud.session). `lag_rows` gives report.json's figures, `lag_png` the plot."""

from __future__ import annotations

import numpy as np


def _sessions(result) -> list[tuple[str, dict]]:
    """(name, lag samples) of each session that has them, recon first; times on the mission clock."""
    out = [("recon", (result.recon_summary or {}).get("lag_samples"))]
    for r in result.results:
        s = r.summary.get("lag_samples")
        out.append((r.name, None if s is None else {**s, "t": [t + r.time_shift_s for t in s["t"]]}))
    return [(name, s) for name, s in out if s and s.get("t")]


def lag_rows(result) -> list[dict]:
    """Per session: its frames, the oldest frame's wait (max, mean, at the end) and the most frames waiting."""
    rows = []
    for name, s in _sessions(result):
        age, frames = np.asarray(s["age_s"], float), np.asarray(s["frames"], int)
        rows.append({"session": name, "frames": len(age), "max_age_s": round(float(age.max()), 3),
                     "mean_age_s": round(float(age.mean()), 3), "end_age_s": round(float(age[-1]), 3),
                     "max_frames_waiting": int(frames.max())})
    return rows


def lag_png(result, png) -> str:
    """Each session's lag (the oldest unprocessed frame's wait) over the mission clock; `png(fig)`
    makes the figure's data URI (report._png)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3))
    for name, s in _sessions(result):
        ax.plot(s["t"], s["age_s"], lw=0.8, label=name)
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("cloud lag (s)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return png(fig)
