"""Per-stage latency accounting (paper, Table "fast 3D reconstruction over LTE")."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

STAGES = ("compression", "network", "decompression", "reconstruction", "end_to_end")


class LatencyStats:
    def __init__(self):
        self._ms: dict[str, list[float]] = defaultdict(list)

    def add(self, stage: str, ms: float) -> None:
        self._ms[stage].append(float(ms))

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for stage in STAGES:
            v = np.asarray(self._ms.get(stage, []))
            out[stage] = {"mean": float(v.mean()) if len(v) else 0.0, "p99": float(np.percentile(v, 99)) if len(v) else 0.0, "n": int(len(v))}
        return out

    def samples(self) -> dict[str, list[float]]:
        return {stage: list(self._ms.get(stage, [])) for stage in STAGES}
