"""Rest calibrations kept across a service's restarts.

The imu and wire services measure their offsets while the robot rests at start. A service the
supervisor restarts mid-run (a crash, a SIGKILL) must not measure them again: the robot may be
bent and moving by then, and re-zeroing there would bias every later estimate. So each keeps
its offsets in a small JSON file once measured, and a restarted process (the supervisor sets
``SOFTFUSE_RESTARTS`` > 0 in its environment) takes them from there instead. A first start
always measures afresh.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from pathlib import Path

log = logging.getLogger("softfuse")
RESTARTS_ENV = "SOFTFUSE_RESTARTS"


def restarted() -> bool:
    """Whether the supervisor started this process again after it died."""
    try:
        return int(os.environ.get(RESTARTS_ENV, "0")) > 0
    except ValueError:
        return False


class CalibrationStore:
    """``{directory}/{robot}/{service}.json``; directory "" = the system's temp dir/softfuse."""

    def __init__(self, robot: str, service: str, directory: str = "") -> None:
        base = Path(directory) if directory else Path(tempfile.gettempdir()) / "softfuse"
        self.path = base / robot / f"{service}.json"

    def save(self, values: dict[str, float]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        partial = self.path.with_suffix(".partial")
        partial.write_text(json.dumps(dict(values, saved_epoch_s=time.time())))
        partial.replace(self.path)

    def load(self) -> dict[str, float] | None:
        try:
            values = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None
        return values if isinstance(values, dict) else None

    def for_restart(self) -> dict[str, float] | None:
        """The saved calibration if this process is a restart, else None (calibrate anew)."""
        if not restarted():
            return None
        values = self.load()
        if values is not None:
            age = time.time() - float(values.get("saved_epoch_s", 0.0))
            log.warning("restarted: using the rest calibration saved %.0f s ago in %s", age,
                        self.path)
        return values


class KeptCalibration:
    """A tracker's rest calibration kept across restarts: restored at start when this process
    is a restart, saved once the tracker has measured it. The tracker has ``calibrated``,
    ``offsets()`` and ``restore(offsets)`` (the imu and wire angle trackers)."""

    def __init__(self, tracker, robot: str, service: str, directory: str = "") -> None:  # noqa: ANN001
        self.tracker = tracker
        self.store = CalibrationStore(robot, service, directory)
        saved = self.store.for_restart()
        if saved is not None:
            tracker.restore(saved)
        self.saved = saved is not None or tracker.calibrated

    def after_update(self) -> None:
        """Call after each sample: saves the offsets the first time they are measured."""
        if self.tracker.calibrated and not self.saved:
            self.store.save(self.tracker.offsets())
            self.saved = True
