"""The valve service's safety logic: the one piece of softfuse that can hurt someone.

Pure logic, no I/O: the service feeds it commands, estops and clock ticks, and writes whatever
``output_pa`` says to the DAC. Whatever arrives:

* the output is always finite and within [0, p_max] on every channel;
* an increase or decrease of a channel is limited to ``slew_pa_per_s`` (venting is not: it
  drops to zero at once, the safe direction);
* it vents (zero on every channel) when no valid command has arrived for ``watchdog_s``, on an
  EStop, on shutdown and on any internal error;
* states: ``vented`` (the start, after the watchdog, shutdown or an error; a valid command
  arms it), ``armed`` (commands pass, clamped and rate limited), ``estop`` (zero until an
  explicit re-arm, which leads to ``vented``).

A command is valid when it has three finite numbers and is newer (by its time stamp) than the
last one accepted; a non-finite, mis-sized, duplicated or out-of-order command is counted and
ignored, so it neither moves the valves nor feeds the watchdog. Negative or too large values
are clamped, not rejected: a controller asking for -5 kPa wants the chamber empty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgspec

from model.parameters import PSI_TO_PA
from schemas import ValveState

CHANNELS = 3


class ValveSafetyConfig(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Limits of the valve service.

    Attributes
    ----------
    p_max_pa : float
        Clamp for every channel (default 35 psi).
    slew_pa_per_s : float
        Largest change of a channel's output per second (default: 0 to 35 psi in 0.25 s).
    watchdog_s : float
        Vent when no valid command arrived for this long (default 100 ms).
    """

    p_max_pa: float = 35.0 * PSI_TO_PA
    slew_pa_per_s: float = 35.0 * PSI_TO_PA / 0.25
    watchdog_s: float = 0.1

    def __post_init__(self) -> None:
        for name in ("p_max_pa", "slew_pa_per_s", "watchdog_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")


@dataclass
class SafetyCounters:
    accepted: int = 0
    rejected_nonfinite: int = 0
    rejected_stale: int = 0
    ignored_in_estop: int = 0
    clamped: int = 0
    watchdog_vents: int = 0


@dataclass
class ValveSafety:
    """The state machine; times are seconds on one monotonic clock."""

    config: ValveSafetyConfig = field(default_factory=ValveSafetyConfig)
    state: ValveState = ValveState.VENTED
    reason: str = "start"
    output_pa: tuple[float, float, float] = (0.0, 0.0, 0.0)
    target_pa: tuple[float, float, float] = (0.0, 0.0, 0.0)
    counters: SafetyCounters = field(default_factory=SafetyCounters)
    last_valid_s: float = -math.inf
    last_command_stamp_ns: int = -1
    last_source_ns: int = 0
    last_tick_s: float | None = None

    def _vent(self, reason: str) -> None:
        self.state = ValveState.VENTED if self.state != ValveState.ESTOP else ValveState.ESTOP
        self.reason = reason
        self.target_pa = (0.0, 0.0, 0.0)
        self.output_pa = (0.0, 0.0, 0.0)

    def command(self, now_s: float, pressure_pa: object, stamp_ns: int, source_ns: int = 0) -> bool:
        """Offer a command; returns whether it was accepted."""
        try:
            values = tuple(float(v) for v in pressure_pa)  # type: ignore[union-attr]
        except (TypeError, ValueError):
            values = ()
        if len(values) != CHANNELS or not all(math.isfinite(v) for v in values):
            self.counters.rejected_nonfinite += 1
            return False
        if stamp_ns <= self.last_command_stamp_ns:
            self.counters.rejected_stale += 1
            return False
        if self.state == ValveState.ESTOP:
            self.counters.ignored_in_estop += 1
            return False
        p_max = self.config.p_max_pa
        clamped = tuple(min(max(v, 0.0), p_max) for v in values)
        if clamped != values:
            self.counters.clamped += 1
        self.counters.accepted += 1
        self.last_command_stamp_ns = stamp_ns
        self.last_source_ns = source_ns
        self.last_valid_s = now_s
        self.target_pa = clamped  # type: ignore[assignment]
        if self.state == ValveState.VENTED:
            self.state = ValveState.ARMED
            self.reason = "valid commands"
        return True

    def estop(self, reason: str) -> None:
        """Vent now and stay vented until ``rearm``."""
        self.state = ValveState.ESTOP
        self.reason = reason
        self.target_pa = (0.0, 0.0, 0.0)
        self.output_pa = (0.0, 0.0, 0.0)

    def rearm(self, reason: str) -> None:
        """Leave the estop state; the valves stay vented until valid commands arrive."""
        if self.state == ValveState.ESTOP:
            self.state = ValveState.VENTED
            self.reason = reason

    def shutdown(self, reason: str = "shutdown") -> None:
        self._vent(reason)

    def fault(self, reason: str) -> None:
        """Any internal error: vent."""
        self._vent(f"error: {reason}")

    def tick(self, now_s: float) -> tuple[float, float, float]:
        """Advance to now_s: watchdog, then the rate-limited move toward the target."""
        dt = 0.0 if self.last_tick_s is None else max(now_s - self.last_tick_s, 0.0)
        self.last_tick_s = now_s
        if self.state == ValveState.ARMED and now_s - self.last_valid_s > self.config.watchdog_s:
            self.counters.watchdog_vents += 1
            self._vent("watchdog: no valid command")
        if self.state != ValveState.ARMED:
            self.output_pa = (0.0, 0.0, 0.0)
            return self.output_pa
        step = self.config.slew_pa_per_s * dt
        p_max = self.config.p_max_pa
        out = []
        for current, target in zip(self.output_pa, self.target_pa, strict=True):
            moved = current + min(max(target - current, -step), step)
            out.append(min(max(moved, 0.0), p_max))
        self.output_pa = (out[0], out[1], out[2])
        return self.output_pa
