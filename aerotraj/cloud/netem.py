"""In-process network emulation for the drone's uplink: a rate cap and a one-way delay.

A message of B bytes occupies the link for 8B/rate seconds after the previous one leaves, then
arrives `delay_s` later; messages keep their order and the delay does not throttle throughput.
LTE preset: 3.8 Mbps up, 50 ms. Done in-process rather than with `tc netem` because tests run on
loopback and must not touch the machine's interfaces.
"""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass
class LinkConfig:
    rate_bps: float | None = None  # None: unlimited
    delay_s: float = 0.0


LTE = LinkConfig(rate_bps=3.8e6, delay_s=0.05)


class Link:
    def __init__(self, config: LinkConfig | None = None):
        self.config = config or LinkConfig()
        self._free_at = 0.0

    def arrival(self, nbytes: int) -> float:
        """time.monotonic() at which a message of `nbytes` handed over now reaches the far end."""
        c = self.config
        now = time.monotonic()
        if c.rate_bps:
            self._free_at = max(now, self._free_at) + nbytes * 8 / c.rate_bps
            return self._free_at + c.delay_s
        return now + c.delay_s
