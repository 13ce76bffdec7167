"""Rig files: how a robot's sensors are mounted and which estimator fuses them.

A rig file is TOML with two tables, both optional:

* ``[imu]``: ``services.imu.angles.ImuAngleSettings`` (calibration_s, zero_accel, base_mount,
  tip_mount): what ``softfuse calibrate`` writes;
* ``[fusion]``: ``services.fusion.core.FusionSettings`` (estimator, tuning, sensors, ...). A
  sensor named under ``[fusion.sensors.NAME]`` changes only the fields given; the other
  sensors keep their defaults.

``softfuse import csv``, ``softfuse replay`` and ``softfuse calibrate`` take one with
``--rig FILE``; ``orchestration/rigs/`` ships presets (``imu_hinge.toml``: two IMUs across a
hinge, no dynamic model, wires or pressures).
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any

import msgspec

from services.fusion.core import FusionSettings
from services.imu.angles import ImuAngleSettings
from services.runtime.config import ConfigError, convert_config


class RigConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    imu: ImuAngleSettings = msgspec.field(default_factory=ImuAngleSettings)
    fusion: FusionSettings = msgspec.field(default_factory=FusionSettings)


def preset_path(name: str) -> Path:
    """A rig preset shipped in orchestration/rigs/ (``imu_hinge``)."""
    return Path(str(resources.files("orchestration").joinpath("rigs", f"{name}.toml")))


def load_rig(path: str | Path | None) -> RigConfig:
    """Read a rig file (None: every default). Errors name the file and the field."""
    if path is None:
        return RigConfig()
    source = str(path)
    try:
        data: dict[str, Any] = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(source, "<file>", "no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(source, "<file>", f"not valid TOML: {exc}") from None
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


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {value!r} as TOML")


def rig_toml(rig: RigConfig, header: str = "") -> str:
    """A rig file that ``load_rig`` reads back to ``rig`` (every value written out)."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    for table, settings in (("imu", rig.imu), ("fusion", rig.fusion)):
        lines += ["", f"[{table}]"]
        for key, value in msgspec.to_builtins(settings).items():
            lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines).lstrip("\n") + "\n"
