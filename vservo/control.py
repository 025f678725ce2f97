"""Camera-velocity law of image-based visual servoing (the paper's section V; ViSP conventions).

e = s − s* (the α component wrapped into (−π/2, π/2]), and on the columns
[v_x, v_y, v_z, ω_z] (ω_x = ω_y = 0, as the paper):  v = −K·L̂⁻¹ e, computed by a linear solve,
with L̂ the 4×4 interaction matrix at the desired pose (the paper's choice, constant), at the
current pose, or their mean ½(L + L*) (ViSP's three options).  The depth for the current pose
is estimated from the area, Z = Z*·sqrt(a*/a) (exact for a target parallel to the image).
K is a scalar or one gain per axis [v_x, v_y, v_z, ω_z] (1/s).  Saturation scales the whole
twist by min(1, max_linear/‖v‖, max_angular/|ω_z|), keeping its direction.
A lost target (invalid features) gives zero velocity, valid=False and the reason.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vservo.features import Features, normalized_features, wrap_half_pi
from vservo.interaction import FEATURE_SETS, SERVO_COLUMNS, servo_interaction

INTERACTIONS = ("desired", "current", "mean")


@dataclass(frozen=True)
class ControlOutput:
    """v_c: camera body twist [v_x, v_y, v_z, ω_x, ω_y, ω_z] (ω_x = ω_y = 0); error: e = s − s* (NaN if lost)."""

    v_c: np.ndarray
    error: np.ndarray
    valid: bool
    reason: str = ""
    saturated: bool = False


class VisualServoLaw:
    """v_c = −K L̂⁻¹ (s − s*) for the moment features (see the module docstring)."""

    def __init__(self, desired: Features, depth: float, *, gain=0.5, interaction: str = "desired",
                 max_linear: float = 0.1, max_angular: float = math.pi / 4, feature_set: str = "moments"):
        if not desired.valid:
            raise ValueError(f"desired features are invalid: {desired.reason}")
        if not (math.isfinite(depth) and depth > 0):
            raise ValueError(f"desired depth must be a finite positive number of metres, got {depth}")
        if interaction not in INTERACTIONS:
            raise ValueError(f"interaction must be one of {INTERACTIONS}, got {interaction!r}")
        if feature_set not in FEATURE_SETS:
            raise ValueError(f"feature_set must be one of {FEATURE_SETS}, got {feature_set!r}")
        gain = np.broadcast_to(np.asarray(gain, float), (4,)) if np.ndim(gain) == 0 else np.asarray(gain, float)
        if gain.shape != (4,) or not np.all(np.isfinite(gain)) or np.any(gain <= 0):
            raise ValueError(f"gain must be a positive scalar or 4 positive gains [vx, vy, vz, wz], got {gain}")
        for name, limit in (("max_linear", max_linear), ("max_angular", max_angular)):
            if not limit > 0:
                raise ValueError(f"{name} must be > 0 (use math.inf for no limit), got {limit}")
        self.desired, self.depth, self.gain = desired, float(depth), gain.copy()
        self.interaction, self.feature_set = interaction, feature_set
        self.max_linear, self.max_angular = float(max_linear), float(max_angular)
        self.s_star = self.feature_vector(desired)
        self.L_star = self._interaction_at(desired, self.depth)

    def feature_vector(self, f: Features) -> np.ndarray:
        """s for the selected feature set: [x_g, y_g, a, α] or [x_n, y_n, a_n, α]."""
        if self.feature_set == "moments":
            return f.vector
        return normalized_features(f, self.desired.a, self.depth)

    def _interaction_at(self, f: Features, depth: float) -> np.ndarray:
        return servo_interaction(f, depth, self.feature_set, desired_area=self.desired.a, desired_depth=self.depth)

    def compute(self, current: Features) -> ControlOutput:
        """One step of the law for the current features."""
        if not current.valid:
            return ControlOutput(np.zeros(6), np.full(4, np.nan), False, f"target lost: {current.reason}")
        e = self.feature_vector(current) - self.s_star
        e[3] = wrap_half_pi(e[3])
        if self.interaction == "desired":
            L = self.L_star
        else:
            L = self._interaction_at(current, self.depth * math.sqrt(self.desired.a / current.a))
            if self.interaction == "mean":
                L = 0.5 * (L + self.L_star)
        v = -self.gain * np.linalg.solve(L, e)
        scale = min(1.0, self.max_linear / max(float(np.linalg.norm(v[:3])), 1e-300),
                    self.max_angular / max(abs(float(v[3])), 1e-300))
        v_c = np.zeros(6)
        v_c[list(SERVO_COLUMNS)] = v * scale
        return ControlOutput(v_c, e, True, "", scale < 1.0)
