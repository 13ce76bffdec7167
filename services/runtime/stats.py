"""Per-key message counters of one service, shared by its publishers and subscribers."""

from __future__ import annotations

import threading
import time
from collections import defaultdict


class MessageStats:
    """Thread-safe counts of published, received, dropped and undecodable messages per key.

    Subscriber callbacks run on Zenoh's threads, so every update takes the lock.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.published: dict[str, int] = defaultdict(int)
        self.received: dict[str, int] = defaultdict(int)
        self.dropped: dict[str, int] = defaultdict(int)
        self.decode_errors: dict[str, int] = defaultdict(int)
        self.handler_errors = 0
        self.overruns = 0
        self.last_error = ""
        self._last_seq: dict[str, int] = {}
        self._rate_base: dict[str, int] = {}
        self._rate_time = time.monotonic()
        self._rates: dict[str, float] = {}

    def count_published(self, key: str) -> None:
        with self._lock:
            self.published[key] += 1

    def count_received(self, key: str, seq: int) -> None:
        """Count a valid message; a gap in ``seq`` counts the missing ones as dropped."""
        with self._lock:
            self.received[key] += 1
            last = self._last_seq.get(key)
            if last is not None and seq > last + 1:
                self.dropped[key] += seq - last - 1
            if last is None or seq > last:
                self._last_seq[key] = seq
            elif seq < last - 1000:  # the publisher restarted: start counting anew
                self._last_seq[key] = seq

    def count_decode_error(self, key: str, error: str) -> None:
        with self._lock:
            self.decode_errors[key] += 1
            self.last_error = error

    def record_error(self, error: str) -> None:
        with self._lock:
            self.handler_errors += 1
            self.last_error = error

    def count_overrun(self, n: int = 1) -> None:
        with self._lock:
            self.overruns += n

    def rates(self) -> dict[str, float]:
        """Messages per second per key over the last completed rate window (``roll_rates``)."""
        with self._lock:
            return dict(self._rates)

    def roll_rates(self) -> dict[str, float]:
        """Close the rate window: per-key rates (published plus received) since the last roll.

        Only the health loop rolls (once a second), so every reader sees the same window.
        """
        with self._lock:
            now = time.monotonic()
            elapsed = max(now - self._rate_time, 1e-9)
            totals: dict[str, int] = defaultdict(int)
            for table in (self.published, self.received):
                for key, n in table.items():
                    totals[key] += n
            rates = {k: (n - self._rate_base.get(k, 0)) / elapsed for k, n in totals.items()}
            self._rate_base = dict(totals)
            self._rate_time = now
            self._rates = rates
            return dict(rates)

    def snapshot(self) -> dict[str, dict[str, int]]:
        """Copies of the counters, taken under the lock."""
        with self._lock:
            return {
                "published": dict(self.published),
                "received": dict(self.received),
                "dropped": dict(self.dropped),
                "decode_errors": dict(self.decode_errors),
            }
