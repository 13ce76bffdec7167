"""The benchmark scenarios' waveforms (../shared/bench/scenarios.toml), with tau = t - rest_s.

Open loop (input = "pressure"), the bending chamber's set point, p = 0 while tau < 0:
square: p = amplitude for the first half of each period, 0 for the second half;
sine:   p = amplitude/2 * (1 - cos(2 pi f tau)), from 0 to amplitude.

Closed loop (input = "angle"), the reference angle, q_ref = 0 while tau < 0:
sine:   q_ref = center - half_range * cos(2 pi f tau);
square: q_ref = center - half_range for the first half of each period, center + half_range
        for the second (the scenario file defines only the sine; this follows its phase).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from model.parameters import PSI_TO_PA
from schemas import ReferenceMode
from sim.scenario import Scenario

WAVEFORMS = ("square", "sine")


class CommandSchedule(NamedTuple):
    """Set points sampled in time: ``set_points_pa[k]`` (shape (n, 3), Pa) holds from
    t0_s + k dt_s to t0_s + (k + 1) dt_s; before and after the samples, the first and last."""

    t0_s: float
    dt_s: float
    set_points_pa: np.ndarray


def pressure_waveform_pa(
    t_s: float | np.ndarray, waveform: str, amplitude_pa: float, frequency_hz: float,
    rest_s: float,
) -> float | np.ndarray:
    """The bending chamber's (p3) set point at time t_s [Pa]: a float for a float, an array
    of the same shape for an array of times (the plant samples it at every substep)."""
    if waveform not in WAVEFORMS:
        raise ValueError(f"waveform must be one of {WAVEFORMS}, got {waveform!r}")
    tau = np.asarray(t_s, dtype=np.float64) - rest_s
    if waveform == "square":
        p = np.where((tau * frequency_hz) % 1.0 < 0.5, amplitude_pa, 0.0)
    else:
        p = 0.5 * amplitude_pa * (1.0 - np.cos(2.0 * math.pi * frequency_hz * tau))
    p = np.where(tau < 0.0, 0.0, p)
    return float(p) if p.ndim == 0 else p


def angle_waveform_rad(
    t_s: float, waveform: str, center_rad: float, half_range_rad: float, frequency_hz: float,
    rest_s: float,
) -> tuple[float, float]:
    """The reference (q_ref [rad], q_dot_ref [rad/s]) at time t_s."""
    tau = t_s - rest_s
    if tau < 0.0:
        return 0.0, 0.0
    if waveform == "square":
        low = (tau * frequency_hz) % 1.0 < 0.5
        return (center_rad - half_range_rad if low else center_rad + half_range_rad), 0.0
    if waveform == "sine":
        w = 2.0 * math.pi * frequency_hz
        return (center_rad - half_range_rad * math.cos(w * tau),
                half_range_rad * w * math.sin(w * tau))
    raise ValueError(f"waveform must be one of {WAVEFORMS}, got {waveform!r}")


class ScenarioReference:
    """``at(t_s)`` gives (mode, theta_ref_rad, omega_ref_rps, pressure_ref_pa) of a scenario,
    t_s counted from the experiment's start."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.mode = ReferenceMode(scenario.input)
        self.amplitude_pa = min(scenario.amplitude_psi, scenario.p_max_psi) * PSI_TO_PA

    def resting(self, t_s: float) -> bool:
        """Before rest_s: no pressure at all (the sensors calibrate on the resting robot), so a
        closed loop commands zero rather than regulate q to 0."""
        return t_s < self.scenario.rest_s

    def pressure_schedule(self, t0_s: float, t1_s: float, dt_s: float = 1e-3) -> CommandSchedule:
        """The chambers' set points [Pa] from t0_s to t1_s sampled every dt_s: the open loop's
        waveform (zero in angle mode, where the controller sets them)."""
        n = max(int(math.ceil((t1_s - t0_s) / dt_s - 1e-9)), 0) + 1
        out = np.zeros((n, 3))
        if self.mode == ReferenceMode.PRESSURE:
            s = self.scenario
            t = t0_s + dt_s * np.arange(n)
            out[:, 2] = pressure_waveform_pa(t, s.waveform, self.amplitude_pa, s.frequency_hz,
                                             s.rest_s)
        return CommandSchedule(t0_s, dt_s, out)

    def at(self, t_s: float) -> tuple[ReferenceMode, float, float, tuple[float, float, float]]:
        s = self.scenario
        if self.mode == ReferenceMode.PRESSURE:
            p3 = pressure_waveform_pa(t_s, s.waveform, self.amplitude_pa, s.frequency_hz,
                                      s.rest_s)
            return self.mode, 0.0, 0.0, (0.0, 0.0, p3)
        theta, omega = angle_waveform_rad(t_s, s.waveform, s.center_rad, s.half_range_rad,
                                          s.frequency_hz, s.rest_s)
        return self.mode, theta, omega, (0.0, 0.0, 0.0)
