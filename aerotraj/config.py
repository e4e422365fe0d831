"""The root configuration of a run; the defaults every stage shares are written once in
`aerotraj.defaults` (a leaf module the section configs import too) and re-exported here.

`MissionConfig` is what `aerotraj demo` and the experiments run: the flight (LiDAR, density,
distance, speed, stride, compression), the recon flight, the cloud's positioning and drift
settings (`cloud` takes any further `aerotraj.cloud.frameloop.PipelineConfig` section, e.g.
`{"odometry": {...}}`). It is saved beside every run (config.json) and loads from JSON or YAML:

    aerotraj demo --config runs/demo/config.json
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from aerotraj.defaults import (DEFAULT_DENSITY, DEFAULT_DISTANCE, DEFAULT_LIDAR, DEFAULT_PROFILE, DEFAULT_SPEED,
                               DEFAULT_STRIDE)
from aerotraj.errors import InputError

__all__ = ["DEFAULT_DENSITY", "DEFAULT_DISTANCE", "DEFAULT_LIDAR", "DEFAULT_PROFILE", "DEFAULT_SPEED", "DEFAULT_STRIDE",
           "MissionConfig"]


class MissionConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    lidar: str = DEFAULT_LIDAR
    density: float = Field(DEFAULT_DENSITY, gt=0, description="target points/m² per frame")
    distance: float = Field(DEFAULT_DISTANCE, gt=0, description="m from the surface")
    speed: float = Field(DEFAULT_SPEED, gt=0, description="m/s")
    profile: str = DEFAULT_PROFILE
    recon_profile: str = DEFAULT_PROFILE
    frame_stride: int = Field(DEFAULT_STRIDE, ge=1, description="stream every k-th LiDAR frame of the collection flights")
    recon_stride: int = Field(5, ge=1, description="recon tolerates 1 Hz (paper); 2 Hz by default")
    recon_density: float = Field(3.0, gt=0, description="points/m² per frame on the roofs; sets the recon line spacing")
    recon: bool = Field(True, description="False: plan on buildings given to the mission (Mission(known_buildings=...))")
    recalibrate: bool = True
    positioning: str = Field("slam", description="the cloud's positioning backend (aerotraj.slam.backends)")
    refine: bool = Field(True, description="slam positioning: the cloud refines each SLAM session's poses when it ends (aerotraj.slam.refine) before assembling the model")
    max_recalibrations: int = Field(3, ge=0)
    max_cloud_lag_frames: int = Field(2, ge=1, description="the drone runs at most this many frames ahead of the cloud's pipeline")
    lte: bool = Field(False, description="emulate an LTE uplink")
    seed: int = 0
    drift_rho_m: float | None = Field(None, gt=0, description="Algorithm 1's segment RMSE threshold; None: the drift section's default")
    battery_s: float = Field(25 * 60.0, gt=0)
    rerun: str | None = Field(None, description="live view of each collection session (aerotraj.viz.view_target)")
    planner: Literal["aerotraj", "rectilinear"] = Field("aerotraj", description="rectilinear: the paper's AeroTraj-st baseline")
    workers: int = Field(1, ge=1, description="buildings planned and reconstructed at once (Ray tasks when > 1)")
    sweep: Literal["rolling", "instant"] = Field("rolling", description="simulation: LiDAR sweeps fired column by column while the drone moves (as the real sensor), or instantaneous (for comparison only)")
    copc: bool = Field(False, description="the merged model also as COPC (model.copc.laz): viewers stream a big area by region and detail")
    cloud: dict = Field(default_factory=dict, description="further PipelineConfig sections for every cloud session")
    conditions: tuple[str, ...] = Field((), description="simulation: named flight conditions (aerotraj.sim.conditions: windy, gps-multipath)")
    gnss: Literal["code", "rtk"] = Field("code", description="simulation: the drone's GNSS receiver (aerotraj.sim.sensors.RECEIVERS): single-frequency code, or RTK as survey drones carry")

    @field_validator("conditions")
    @classmethod
    def _known_conditions(cls, v):
        from aerotraj.sim.conditions import check_conditions

        return check_conditions(v)

    def pipeline_settings(self, frame) -> dict:
        """The cloud session settings (a PipelineConfig's fields) for a mission in `frame` (LocalFrame)."""
        from aerotraj.cloud.frameloop import PipelineConfig

        m = {**self.cloud, "origin": [frame.lat0, frame.lon0, frame.alt0], "density": self.density,
             "recalibrate": self.recalibrate, "positioning": self.positioning}
        if self.drift_rho_m is not None:
            m["drift"] = {**m.get("drift", {}), "rho_m": self.drift_rho_m}
        if not self.refine:
            m["refine"] = {**m.get("refine", {}), "enabled": False}
        PipelineConfig.model_validate(m)  # a bad setting is refused here, not in the cloud's worker
        return m

    def save(self, path) -> Path:
        path = Path(path)
        path.write_text(self.model_dump_json(indent=2))
        return path

    @classmethod
    def load(cls, path) -> "MissionConfig":
        """From JSON or YAML (by suffix); unknown or bad fields are refused by name."""
        path = Path(path)
        if not path.is_file():
            raise InputError("config", str(path), "file does not exist")
        text = path.read_text()
        yaml_file = path.suffix.lower() in (".yaml", ".yml")
        try:
            if yaml_file:
                import yaml

                try:
                    data = yaml.safe_load(text) or {}
                except yaml.YAMLError as exc:
                    mark = getattr(exc, "problem_mark", None)
                    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
                    raise ValueError(f"{getattr(exc, 'problem', None) or exc}{where}") from None
            else:
                data = json.loads(text)
        except ValueError as exc:
            why = " ".join(str(exc).split())  # one line
            raise InputError("config", str(path), f"is not valid {'YAML' if yaml_file else 'JSON'} ({why})") from None
        if not isinstance(data, dict):
            raise InputError("config", str(path), "must hold a mapping of MissionConfig fields")
        return cls.model_validate(data)
