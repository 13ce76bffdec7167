"""Rig files: how a robot's sensors are mounted and which estimator fuses them.

A rig file is TOML with two tables, both optional:

* ``[imu]``: ``model.imu_angles.ImuAngleSettings`` (calibration_s, zero_accel, base_mount,
  tip_mount): what ``softfuse calibrate`` writes;
* ``[fusion]``: ``services.fusion.core.FusionSettings`` (estimator, tuning, sensors, ...). A
  sensor named under ``[fusion.sensors.NAME]`` changes only the fields given; the other
  sensors keep their defaults.

``softfuse import csv``, ``softfuse replay`` and ``softfuse calibrate`` take one with
``--rig FILE``; ``analysis/rigs/`` ships presets (``imu_hinge.toml``: two IMUs across a
hinge, no dynamic model, wires or pressures).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import msgspec

from model.imu_angles import ImuAngleSettings
from schemas.config_files import convert_config, read_toml, toml_text
from services.fusion.core import FusionSettings


class RigConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    imu: ImuAngleSettings = msgspec.field(default_factory=ImuAngleSettings)
    fusion: FusionSettings = msgspec.field(default_factory=FusionSettings)

    def __post_init__(self) -> None:
        # the kinematic estimator models the accelerometer angle's error as slow exactly as
        # long as the IMU angles low-pass it: one number in two tables, which must agree
        tau_imu, tau_fusion = self.imu.accel_tau_s, self.fusion.kinematic.accel_error_tau_s
        if tau_imu != tau_fusion:
            raise ValueError(
                f"must agree with imu.accel_tau_s ({tau_imu!r}): the accelerometer angle is "
                f"low-passed over that long, so its error is correlated over it; got "
                f"{tau_fusion!r} - at `$.fusion.kinematic.accel_error_tau_s`")


def preset_path(name: str) -> Path:
    """A rig preset shipped in analysis/rigs/ (``imu_hinge``)."""
    return Path(str(resources.files("analysis").joinpath("rigs", f"{name}.toml")))


def load_rig(path: str | Path | None) -> RigConfig:
    """Read a rig file (None: every default). Errors name the file and the field."""
    if path is None:
        return RigConfig()
    source = str(path)
    data: dict[str, Any] = read_toml(path)
    fusion = data.get("fusion")
    if isinstance(fusion, dict) and isinstance(fusion.get("sensors"), dict):
        defaults = msgspec.to_builtins(FusionSettings().sensors)
        merged = {name: dict(values) for name, values in defaults.items()}
        for name, values in fusion["sensors"].items():
            if isinstance(values, dict):
                merged.setdefault(name, {}).update(values)
            else:
                merged[name] = values
        data = dict(data, fusion=dict(fusion, sensors=merged))
    return convert_config(data, RigConfig, source)


def rig_toml(rig: RigConfig, header: str = "") -> str:
    """A rig file that ``load_rig`` reads back to ``rig`` (every value written out)."""
    return toml_text({"imu": msgspec.to_builtins(rig.imu),
                      "fusion": msgspec.to_builtins(rig.fusion)}, header)
