"""Joint units (rad, rad/s, rad/s²) ↔ drive units (increments, increments/s, increments/s²).

CiA 402 factor group: the position encoder resolution 0x608F gives encoder increments
per motor revolution (sub 1 / sub 2), the gear ratio 0x6091 motor revolutions per shaft
revolution (sub 1 / sub 2), so

    counts per radian = (increments / motor revolutions) · (motor revolutions / shaft revolutions) / 2π

and velocities and accelerations use the same factor per second and per second².
Positions are INTEGER32 on the bus: a position is rounded to the nearest increment, and
one outside ±2³¹ is refused.
"""
from __future__ import annotations

import math

import numpy as np

INT32_MIN, INT32_MAX = -(2 ** 31), 2 ** 31 - 1


def counts_per_radian(encoder_increments: int, motor_revolutions: int, gear_motor_revolutions: int,
                      gear_shaft_revolutions: int) -> float:
    """Increments per joint radian from 0x608F:1, 0x608F:2, 0x6091:1, 0x6091:2 (all > 0)."""
    values = (encoder_increments, motor_revolutions, gear_motor_revolutions, gear_shaft_revolutions)
    if not all(v > 0 for v in values):
        raise ValueError(f"factor group 0x608F/0x6091 must be positive, got {values}")
    return encoder_increments / motor_revolutions * gear_motor_revolutions / gear_shaft_revolutions / (2 * math.pi)


class DriveUnits:
    """Per-joint conversion with `counts_per_radian` (n,) (positive)."""

    def __init__(self, counts_per_radian):
        cpr = np.atleast_1d(np.asarray(counts_per_radian, dtype=float))
        if cpr.ndim != 1 or not np.all(np.isfinite(cpr) & (cpr > 0)):
            raise ValueError(f"counts per radian must be positive finite numbers, got {counts_per_radian!r}")
        self.counts_per_radian = cpr

    def to_counts(self, q) -> np.ndarray:
        """Positions (n,) rad → increments (int64 holding INTEGER32 values)."""
        counts = np.rint(np.asarray(q, dtype=float) * self.counts_per_radian)
        bad = np.flatnonzero((counts < INT32_MIN) | (counts > INT32_MAX))
        if bad.size:
            raise ValueError(f"joint {bad[0] + 1}: {float(np.asarray(q)[bad[0]]):.6g} rad is outside the "
                             "drive's INTEGER32 position range")
        return counts.astype(np.int64)

    def to_radians(self, counts) -> np.ndarray:
        """Increments (n,) → rad (also increments/s → rad/s, increments/s² → rad/s²)."""
        return np.asarray(counts, dtype=float) / self.counts_per_radian

    def rate_to_counts(self, rate) -> np.ndarray:
        """rad/s or rad/s² (n,) → increments/s or increments/s², rounded (int64)."""
        return np.rint(np.asarray(rate, dtype=float) * self.counts_per_radian).astype(np.int64)
