"""Offsets measured while the robot rests (the thesis aligned its IMUs at the origin)."""

from __future__ import annotations

import math


def trimmed_mean(values: list[float], trim: float = 0.1) -> float:
    """Mean of ``values`` without the lowest and highest ``trim`` fraction.

    As efficient as the mean for Gaussian noise, and not moved by the rare wild sample (one
    accelerometer spike in a 2 s window shifts a plain mean by tenths of a degree).
    """
    if not values:
        raise ValueError("no values")
    ordered = sorted(values)
    cut = int(math.floor(len(ordered) * trim))
    kept = ordered[cut: len(ordered) - cut] or ordered
    return sum(kept) / len(kept)
