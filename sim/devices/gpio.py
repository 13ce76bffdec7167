"""Emulated GPIO lines between a host and an emulated chip.

An ``EmulatedLine`` is what ``drivers.gpio.OutputLine``/``InputLine`` describe: the host drives
it with ``set_value`` (CS, RESET) and the emulated chip hears every change through
``on_change``; or the chip drives it (DRDY: ``drive(source)``, the level then computed from the
chip's state and clock at each read) and the host reads it with ``get_value``/``wait_low``.
A chip that knows when its level will next fall (an ADC's next conversion) says so
(``drive(source, next_low)``), and ``wait_low`` sleeps until then, as the real line blocks on
its falling edge, instead of polling every ``poll_s`` (a 20 kHz Python loop in every valve
and wire service: 2-3 % of a core each, measured).
The last ``TRANSITIONS_KEPT`` levels the host drove are kept in ``transitions`` as (time,
level) for traces (all of them were, without bound: a valve service's monitor scan toggles CS
about 1200 times a second, some hundreds of megabytes an hour by estimate).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

#: how many of the levels the host drove a line keeps (``EmulatedLine.transitions``)
TRANSITIONS_KEPT = 1000


class EmulatedLine:
    """One GPIO line.

    Parameters
    ----------
    name : str
        Named in traces and errors ("BCM22 CS").
    value : int
        The level before anyone drives it (a pull-up: 1; the Pi's default pull-down: 0).
    clock, sleep : callable
        The emulation's clock and sleep (seconds): ``wait_low`` polls a chip-driven level.
    poll_s : float
        ``wait_low``'s polling period while the chip cannot say when its level falls.
    """

    #: the longest ``wait_low`` sleeps on a chip's ``next_low`` before it looks again (another
    #: thread may act on the chip meanwhile) [s]
    MAX_SLEEP_S = 1e-3

    def __init__(self, name: str, value: int = 1, *,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, poll_s: float = 50e-6) -> None:
        self.name = name
        self.clock = clock
        self.sleep = sleep
        self.poll_s = poll_s
        self._value = 1 if value else 0
        self._source: Callable[[], int] | None = None
        self._next_low: Callable[[], float | None] | None = None
        self._listeners: list[Callable[[int, int], None]] = []
        self.transitions: deque[tuple[float, int]] = deque(maxlen=TRANSITIONS_KEPT)

    # --- the chip's side --------------------------------------------------------------------

    def drive(self, source: Callable[[], int],
              next_low: Callable[[], float | None] | None = None) -> None:
        """The chip drives the line from now on: its level is ``source()``; ``next_low()``,
        if given, is the clock's time at which the level will be low if the host does nothing
        (None: not without the host)."""
        self._source = source
        self._next_low = next_low

    def on_change(self, listener: Callable[[int, int], None]) -> None:
        """Call ``listener(old, new)`` on every level the host drives."""
        self._listeners.append(listener)

    # --- the host's side (drivers.gpio.OutputLine / InputLine) -------------------------------

    def set_value(self, value: int) -> None:
        if self._source is not None:
            raise ValueError(f"{self.name} is an output of the chip: the host cannot drive it")
        old, self._value = self._value, 1 if value else 0
        self.transitions.append((self.clock(), self._value))
        for listener in self._listeners:
            listener(old, self._value)

    def get_value(self) -> int:
        return (1 if self._source() else 0) if self._source is not None else self._value

    def wait_low(self, timeout_s: float) -> bool:
        deadline = self.clock() + timeout_s
        while self.get_value() != 0:
            now = self.clock()
            remaining = deadline - now
            if remaining <= 0:
                return False
            low_t = self._next_low() if self._next_low is not None else None
            step = self.poll_s if low_t is None else min(max(low_t - now, self.poll_s),
                                                         self.MAX_SLEEP_S)
            self.sleep(min(step, remaining))
        return True

    def close(self) -> None:
        """Nothing to release (the symmetry of drivers.gpio's lines)."""

    def __repr__(self) -> str:
        return f"EmulatedLine({self.name!r}, value={self.get_value()})"
