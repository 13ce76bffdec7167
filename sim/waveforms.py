"""Open-loop pressure waveforms of the benchmark scenarios (../shared/bench/scenarios.toml).

With tau = t - rest_s (and p = 0 while tau < 0):
square: p = amplitude for the first half of each period, 0 for the second half;
sine:   p = amplitude/2 * (1 - cos(2 pi f tau)), from 0 to amplitude.
"""

from __future__ import annotations

import math

WAVEFORMS = ("square", "sine")


def pressure_waveform_pa(
    t_s: float, waveform: str, amplitude_pa: float, frequency_hz: float, rest_s: float
) -> float:
    """The bending chamber's (p3) set point at time t_s [Pa]."""
    tau = t_s - rest_s
    if tau < 0.0:
        return 0.0
    if waveform == "square":
        return amplitude_pa if (tau * frequency_hz) % 1.0 < 0.5 else 0.0
    if waveform == "sine":
        return 0.5 * amplitude_pa * (1.0 - math.cos(2.0 * math.pi * frequency_hz * tau))
    raise ValueError(f"waveform must be one of {WAVEFORMS}, got {waveform!r}")
