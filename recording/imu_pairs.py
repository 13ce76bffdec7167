"""The base and tip IMUs' raw samples of one instant, paired by acquisition time."""

from __future__ import annotations

from schemas import ImuRaw


class ImuPairs:
    """Feed ``imu/*/raw`` messages; ``add`` returns (base, tip) once both of an instant came."""

    def __init__(self) -> None:
        self._pending: dict[int, dict[str, ImuRaw]] = {}

    def add(self, message: ImuRaw) -> tuple[ImuRaw, ImuRaw] | None:
        pair = self._pending.setdefault(message.t_ns, {})
        pair[message.device] = message
        if "base" in pair and "tip" in pair:
            del self._pending[message.t_ns]
            return pair["base"], pair["tip"]
        return None
