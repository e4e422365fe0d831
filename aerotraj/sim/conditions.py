"""Named flight conditions where SLAM and GNSS have a hard time, as `SimConfig` overrides that a
mission (`MissionConfig.conditions`) or an experiments row turns on by name:

* windy: a strong, gusty wind, 11 m/s at 20 m from the west (Beaufort 6, a strong breeze), gusts
  of the MIL-F-8785C low-altitude scales (aerotraj.sim.wind), which push the drone off its track;
* gps-multipath: the GNSS fix degrades beside tall walls, the sky they hide and their
  reflections (aerotraj.sim.multipath).

The defaults (no condition) are the calm, open-sky flight every other figure was made in.
"""

from __future__ import annotations

from aerotraj.errors import require
from aerotraj.sim.flight import SimConfig
from aerotraj.sim.sensors import RECEIVERS

CONDITIONS: dict[str, dict] = {
    "windy": {"kinematics": {"wind": {"speed": 11.0, "from_deg": 270.0}}},
    "gps-multipath": {"gps": {"multipath": {"enabled": True}}},
}


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def check_conditions(names) -> tuple[str, ...]:
    names = tuple(names)
    for n in names:
        require(n in CONDITIONS, "conditions", n, f"unknown flight condition; one or more of {list(CONDITIONS)}")
    return names


def sim_config(conditions=(), gnss: str = "code", **fields) -> SimConfig:
    """The simulated flight's settings with the `gnss` receiver (aerotraj.sim.sensors.RECEIVERS)
    under the named `conditions`, plus SimConfig `fields`."""
    require(gnss in RECEIVERS, "gnss", gnss, f"unknown GNSS receiver; one of {list(RECEIVERS)}")
    merged: dict = {"gps": dict(RECEIVERS[gnss])}
    for n in check_conditions(conditions):
        merged = _merge(merged, CONDITIONS[n])
    return SimConfig.model_validate({**merged, **fields})
