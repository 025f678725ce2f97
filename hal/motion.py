"""Analytic single-axis motion profiles of the emulated modules: position as a function of time.

Each profile starts at time t0 from position p0, ends at `t_end` (inf if open-ended)
and gives (position, velocity) at any time t ≥ t0, so the emulator needs no
simulation tick.

- `Hold(p)`: standing still.
- `Linear(t0, p0, p1, T)`: step motion, p(t) = p0 + (p1 − p0)·s with s = (t − t0)/T
  clamped to [0, 1]; constant velocity (p1 − p0)/T while it runs.
- `Trapezoid(t0, p0, p1, v, a)`: rest-to-rest ramp bounded by |v| and |a|.  With
  distance d = |p1 − p0|: if d ≥ v²/a the profile accelerates for t_a = v/a, cruises
  for (d − v²/a)/v and decelerates for t_a; otherwise it is a triangle with
  t_a = √(d/a) and peak velocity a·t_a.
- `Velocity(t0, p0, v, lo, hi)`: p(t) = p0 + v·(t − t0) until it reaches lo or hi at
  t_end = t0 + (limit − p0)/v, where it stops (the emulator then flags BEYOND_SOFT).
"""
from __future__ import annotations

import math

INF = math.inf


class Hold:
    kind = "hold"
    t_end = INF

    def __init__(self, p: float):
        self.target = p

    def at(self, t: float) -> tuple[float, float]:
        return self.target, 0.0


class Linear:
    """`kind` is "step" (FSTEP/ISTEP) or "home" (the emulated homing run)."""

    def __init__(self, t0: float, p0: float, p1: float, duration: float, kind: str = "step"):
        if not duration > 0:
            raise ValueError(f"step duration must be positive, got {duration}")
        self.kind = kind
        self.t0, self.p0, self.target, self.t_end = t0, p0, p1, t0 + duration
        self.velocity = (p1 - p0) / duration

    def at(self, t: float) -> tuple[float, float]:
        if t >= self.t_end:
            return self.target, 0.0
        if t < self.t0:
            return self.p0, 0.0
        return self.p0 + self.velocity * (t - self.t0), self.velocity


class Trapezoid:
    kind = "ramp"

    def __init__(self, t0: float, p0: float, p1: float, max_vel: float, max_acc: float):
        if not (max_vel > 0 and max_acc > 0):
            raise ValueError(f"ramp needs positive velocity and acceleration, got {max_vel}, {max_acc}")
        self.t0, self.p0, self.target = t0, p0, p1
        d = abs(p1 - p0)
        self.sign = 1.0 if p1 >= p0 else -1.0
        self.acc = max_acc
        if d >= max_vel * max_vel / max_acc:
            self.t_acc = max_vel / max_acc
            self.v_peak = max_vel
            self.t_flat = (d - max_vel * max_vel / max_acc) / max_vel
        else:
            self.t_acc = math.sqrt(d / max_acc)
            self.v_peak = max_acc * self.t_acc
            self.t_flat = 0.0
        self.d_acc = 0.5 * max_acc * self.t_acc ** 2
        self.t_end = t0 + 2 * self.t_acc + self.t_flat

    def phase(self, t: float) -> str:
        """'acc', 'steady', 'dec' or 'end'."""
        u = t - self.t0
        if u >= 2 * self.t_acc + self.t_flat:
            return "end"
        if u < self.t_acc:
            return "acc"
        return "steady" if u < self.t_acc + self.t_flat else "dec"

    def at(self, t: float) -> tuple[float, float]:
        u = t - self.t0
        a, ta, tf = self.acc, self.t_acc, self.t_flat
        if u <= 0:
            s, v = 0.0, 0.0
        elif u < ta:
            s, v = 0.5 * a * u * u, a * u
        elif u < ta + tf:
            s, v = self.d_acc + self.v_peak * (u - ta), self.v_peak
        elif u < 2 * ta + tf:
            r = 2 * ta + tf - u
            s, v = abs(self.target - self.p0) - 0.5 * a * r * r, a * r
        else:
            return self.target, 0.0
        return self.p0 + self.sign * s, self.sign * v


class Velocity:
    kind = "vel"

    def __init__(self, t0: float, p0: float, v: float, lower: float, upper: float):
        self.t0, self.p0, self.velocity = t0, p0, v
        if v:
            self.target = upper if v > 0 else lower
            self.t_end = t0 + max((self.target - p0) / v, 0.0)
        else:
            self.target, self.t_end = p0, INF

    def at(self, t: float) -> tuple[float, float]:
        if t >= self.t_end:
            return self.target, 0.0
        return self.p0 + self.velocity * (max(t, self.t0) - self.t0), self.velocity
