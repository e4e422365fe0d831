"""The LiDAR mount of each sub-tour as gimbal angles, and the MAVLink mission items that set it.

The drone flies the whole plan at one yaw; between sub-tours, at the tour boundary, the LiDAR turns
(paper: rotated at the origin between sub-graphs). A real drone does that through its mount, so
every autopilot export carries, at each tour's first waypoint: the mount command, a hover while the
mount turns (`MAV_CMD_NAV_LOITER_TIME` at that waypoint, yaw kept), then the tour's speed.

Mount geometry: the LiDAR sits in a yaw-pitch-roll gimbal with its azimuth-zero direction (sensor
x) along the gimbal's pointing axis and its spin axis (sensor z) along the gimbal's up axis, so at
the gimbal's neutral (all angles 0) the spin axis is vertical and azimuth zero points forward. The
angles are the body <- sensor rotation R_yaw^T @ SubTour.rotation() (what the simulator mounts)
decomposed as yaw, then pitch, then roll, in MAVLink's sense: pitch positive up, yaw positive to
the right, roll positive right side down, all relative to the body (FOLLOW, not earth-locked). So
the sides tour (spin axis vertical, azimuth zero along the heading) needs the neutral, pitch 0
and yaw 0, and a roof tour (spin axis horizontal, azimuth zero down) pitch -90 with the yaw that
turns the spin axis across the roof's dominant direction (-90: to the body's left). With the
pointing axis straight down the yaw and roll axes coincide; the angles put the whole turn in yaw
(roll 0), which is what a pitch-yaw gimbal does.

Commands (`MountConfig.kind`), parameters as the MAVLink common message set defines them:

* ``gimbal-manager``: MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW (1000), the gimbal protocol v2 that PX4
  and ArduPilot use today: pitch, yaw (deg), pitch and yaw rates NaN (unset: go to the angle),
  flags GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME, gimbal device 0 (all). It has no roll.
* ``mount-control``: MAV_CMD_DO_MOUNT_CONTROL (205), the older mount protocol: pitch, roll, yaw
  (deg), mode MAV_MOUNT_MODE_MAVLINK_TARGETING.
* ``servo``: MAV_CMD_DO_SET_SERVO (183): one servo tilts the LiDAR between its two positions,
  spin axis vertical (`servo_pwm_vertical`) and horizontal (`servo_pwm_horizontal`); where the
  horizontal axis lies in the body (the yaw angle) is fixed by how the servo is built in.
* ``manual``: MAV_CMD_DO_PAUSE_CONTINUE (193) with param1 0 (pause, hold position): the operator
  turns the mount to the angles the plan picture and the GeoJSON give, and continues the mission.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from aerotraj.errors import require
from aerotraj.plan.flightplan import SubTour

MAV_CMD_NAV_LOITER_TIME = 19
MAV_CMD_DO_SET_SERVO = 183
MAV_CMD_DO_PAUSE_CONTINUE = 193
MAV_CMD_DO_MOUNT_CONTROL = 205
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_MOUNT_MODE_MAVLINK_TARGETING = 2
GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME = 32
COMMAND_NAMES = {MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW: "MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW", MAV_CMD_DO_MOUNT_CONTROL: "MAV_CMD_DO_MOUNT_CONTROL",
                 MAV_CMD_DO_SET_SERVO: "MAV_CMD_DO_SET_SERVO", MAV_CMD_DO_PAUSE_CONTINUE: "MAV_CMD_DO_PAUSE_CONTINUE"}
MOUNT_KINDS = ("gimbal-manager", "mount-control", "servo", "manual")
ANGLE_TOL_DEG = 1.0  # a servo's two positions and a pitch-yaw gimbal's missing roll, within this


@dataclass(frozen=True)
class MountAngles:
    """Degrees relative to the body, MAVLink's sense (pitch up, roll right side down, yaw right positive)."""

    pitch: float
    roll: float
    yaw: float


@dataclass
class MountConfig:
    """Which mount command the autopilot exports carry, and how long the drone hovers while it turns."""

    kind: str = "gimbal-manager"
    hover_s: float = 4.0  # a gimbal turns 90° in a few seconds; one more to settle
    servo_channel: int = 9  # the servo output (ArduPilot SERVOn; 9 is AUX1 on a Pixhawk)
    servo_pwm_vertical: int = 1100  # µs: spin axis vertical (sides)
    servo_pwm_horizontal: int = 1900  # µs: spin axis horizontal (roof)

    def __post_init__(self):
        require(self.kind in MOUNT_KINDS, "mount", self.kind, f"one of {', '.join(MOUNT_KINDS)}")
        require(math.isfinite(self.hover_s) and 0 < self.hover_s <= 600, "hover_s", self.hover_s, "seconds in (0, 600]")
        require(1 <= self.servo_channel <= 32, "servo_channel", self.servo_channel, "a servo output 1..32")
        for name in ("servo_pwm_vertical", "servo_pwm_horizontal"):
            require(500 <= getattr(self, name) <= 2500, name, getattr(self, name), "a servo pulse of 500..2500 µs")

    def to_dict(self) -> dict:
        return asdict(self)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mount_angles(tour: SubTour, plan_yaw: float) -> MountAngles:
    """The gimbal angles that give `tour`'s mount on a drone at `plan_yaw` (rad, ENU)."""
    body = _rot_z(plan_yaw).T @ tour.rotation()  # body (forward, left, up) <- sensor
    with warnings.catch_warnings():  # pointing straight down: scipy's gimbal-lock note; it sets roll 0, as a pitch-yaw gimbal does
        warnings.simplefilter("ignore", UserWarning)
        yaw_left, pitch_down, roll = Rotation.from_matrix(body).as_euler("ZYX", degrees=True)
    clean = lambda a: round(float((a + 180.0) % 360.0 - 180.0), 6) + 0.0  # noqa: E731  (-180..180, no -0.0)
    return MountAngles(pitch=clean(-pitch_down), roll=clean(roll), yaw=clean(-yaw_left))


def mount_command(tour: SubTour, plan_yaw: float, cfg: MountConfig) -> dict:
    """The mission item (command, frame, params[7]) that turns the mount to `tour`'s angles."""
    a = mount_angles(tour, plan_yaw)
    if cfg.kind == "gimbal-manager":
        require(abs(a.roll) <= ANGLE_TOL_DEG, f"tours[{tour.name}]", f"roll {a.roll:g}°",
                "the gimbal manager sets pitch and yaw only; use --mount mount-control for a mount that needs roll")
        params = [a.pitch, a.yaw, math.nan, math.nan, GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME, 0, 0]
        command = MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW
    elif cfg.kind == "mount-control":
        params, command = [a.pitch, a.roll, a.yaw, 0, 0, 0, MAV_MOUNT_MODE_MAVLINK_TARGETING], MAV_CMD_DO_MOUNT_CONTROL
    elif cfg.kind == "servo":
        params, command = [cfg.servo_channel, _servo_pwm(tour, a, cfg), 0, 0, 0, 0, 0], MAV_CMD_DO_SET_SERVO
    else:
        params, command = [0, 0, 0, 0, 0, 0, 0], MAV_CMD_DO_PAUSE_CONTINUE
    return {"command": command, "frame": MAV_FRAME_MISSION, "params": [float(p) for p in params]}


def _servo_pwm(tour: SubTour, a: MountAngles, cfg: MountConfig) -> int:
    if abs(a.pitch) <= ANGLE_TOL_DEG:
        return cfg.servo_pwm_vertical
    require(abs(abs(a.pitch) - 90) <= ANGLE_TOL_DEG, f"tours[{tour.name}]", f"pitch {a.pitch:g}°",
            "a servo mount has two positions, spin axis vertical (pitch 0°) or horizontal (pitch ±90°)")
    return cfg.servo_pwm_horizontal


def hover_item(cfg: MountConfig, lat: float, lon: float, alt_rel: float, heading: float) -> dict:
    """Hold at the tour boundary for `cfg.hover_s` while the mount turns, at the plan's compass heading."""
    return {"command": MAV_CMD_NAV_LOITER_TIME, "frame": MAV_FRAME_GLOBAL_RELATIVE_ALT,
            "params": [float(cfg.hover_s), 0.0, 0.0, float(heading), float(lat), float(lon), float(alt_rel)]}
