"""A moving target's path: a smooth closed motion in the table plane, the target turning about its normal.

In the target's start frame (x, y in the table plane, z its normal), with Ω = v/R:

    p(t) = R · (sin Ωt, 1 − cos Ωt, 0)        a circle of radius R through the start, centred R along +y
    θ(t) = Θ · sin Ωt,   Θ = ω_max / Ω         the heading about the normal, swinging ±Θ

    T_base_target(t) = T_base_target(0) · [Rz(θ(t))  p(t); 0  1]

so the speed is |ṗ| = RΩ = v (`speed`) at every instant, the turn rate θ̇ = ω_max cos Ωt peaks at ω_max
(`turn_deg`), and the path is closed: T(P) = T(0) after one lap, P = 2πR/v.  The heading swings rather
than turning on: a camera that follows a target turning at a constant rate would wind its tool joint
past its limit within a minute (the PowerCube's last joint spans ±160°).  The swing is at most
`MAX_SWING_DEG` (a lap slow against the turn rate is refused, naming both).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The largest speed (m/s) and peak turn rate (°/s) of a path: the servo's default camera limits
#: (`vservo.settings.ServoSettings.max_linear`, `max_angular`), beyond which no camera keeps up.
MAX_SPEED, MAX_TURN_DEG = 0.2, 45.0
#: The largest heading swing ±Θ (degrees).
MAX_SWING_DEG = 90.0
DEFAULT_RADIUS = 0.05  # m: a 10 cm wide lap


@dataclass(frozen=True)
class TargetPath:
    """The path of the module docstring: `speed` v (m/s), peak `turn_deg` ω_max (°/s), `radius` R (m)."""

    speed: float = 0.02
    turn_deg: float = 5.0
    radius: float = DEFAULT_RADIUS

    def __post_init__(self):
        if not (math.isfinite(self.speed) and 0 < self.speed <= MAX_SPEED):
            raise ValueError(f"target speed must be in (0, {MAX_SPEED:g}] m/s, got {self.speed}")
        if not (math.isfinite(self.turn_deg) and 0 <= self.turn_deg <= MAX_TURN_DEG):
            raise ValueError(f"target turn rate must be in [0, {MAX_TURN_DEG:g}] °/s, got {self.turn_deg}")
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"path radius must be a positive number of metres, got {self.radius}")
        swing = math.degrees(self.swing)
        if swing > MAX_SWING_DEG:
            raise ValueError(f"a target turning at up to {self.turn_deg:g} °/s on a {self.period:.3g} s lap (speed "
                             f"{self.speed:g} m/s) swings ±{swing:.0f}°: at most ±{MAX_SWING_DEG:g}° (a higher speed "
                             f"or a lower turn rate)")

    @property
    def omega(self) -> float:
        """Ω = v/R (rad/s), the lap's angular rate."""
        return self.speed / self.radius

    @property
    def period(self) -> float:
        """P = 2πR/v (s), one lap."""
        return 2 * math.pi / self.omega

    @property
    def swing(self) -> float:
        """Θ = ω_max/Ω (rad), the heading's amplitude."""
        return math.radians(self.turn_deg) / self.omega

    def offset(self, t: float) -> np.ndarray:
        """The target's pose at time t (s) in its start frame, T(0)⁻¹·T(t) (4×4)."""
        phase = self.omega * t
        theta = self.swing * math.sin(phase)
        c, s = math.cos(theta), math.sin(theta)
        M = np.eye(4)
        M[:2, :2] = [[c, -s], [s, c]]
        M[:2, 3] = self.radius * math.sin(phase), self.radius * (1.0 - math.cos(phase))
        return M

    def pose(self, start, t: float) -> np.ndarray:
        """T_base_target(t) = `start` · offset(t), `start` = T_base_target(0)."""
        return np.asarray(start, float) @ self.offset(t)
