"""Camera-velocity law of image-based visual servoing over a stacked feature set (ViSP's vpServo).

e = s − s* for the set's features (`vservo.vision.visual_features`), and on the set's controlled twist
axes (all six, or the paper's [v_x, v_y, v_z, ω_z] with ω_x = ω_y = 0):

    v = −K · L̂⁻¹ e   (a square L̂: a linear solve),   v = −K · L̂⁺ e   (more rows: least squares),

with L̂ the interaction matrix at the desired pose (constant, the paper's choice), at the
current pose, or their mean ½(L + L*) (ViSP's three options).  K is a scalar, four gains
[v_x, v_y, v_z, ω_z] (ω_x, ω_y then take ω_z's), or six, one per twist axis (1/s).
Saturation scales the whole twist by min(1, max_linear/‖v‖, max_angular/‖ω‖), keeping its
direction.  A lost target (invalid features, or no corners for a set that needs them) gives
zero velocity, valid=False and the reason.  `reset()` starts a new run (α branch, corner matching).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vservo.settings import DEFAULTS
from vservo.vision.features import Features
from vservo.vision.visual_features import INTERACTIONS, make_feature_set

__all__ = ["INTERACTIONS", "ControlOutput", "ServoLaw", "VisualServoLaw", "check_limits", "gains", "saturate"]


@dataclass(frozen=True)
class ControlOutput:
    """v_c: camera body twist [v_x, v_y, v_z, ω_x, ω_y, ω_z]; error: the set's e = s − s*, and
    moment_error: [Δx_g, Δy_g, Δa, Δα] (both NaN when lost)."""

    v_c: np.ndarray
    error: np.ndarray
    valid: bool
    reason: str = ""
    saturated: bool = False
    moment_error: np.ndarray | None = None


def gains(gain) -> np.ndarray:
    """K as 6 gains, one per twist axis [v_x, v_y, v_z, ω_x, ω_y, ω_z] (1/s): a scalar for all six, 4 gains
    [v_x, v_y, v_z, ω_z] (ω_x, ω_y take ω_z's) or 6; ValueError unless all are finite and positive."""
    g = np.asarray(gain, float)
    if g.ndim == 0:
        g = np.full(6, float(g))
    elif g.shape == (4,):
        g = np.array([g[0], g[1], g[2], g[3], g[3], g[3]])
    if g.shape != (6,) or not np.all(np.isfinite(g)) or np.any(g <= 0):
        raise ValueError(f"gain must be a positive scalar, 4 positive gains [vx, vy, vz, wz] or 6 (one per "
                         f"twist axis), got {gain}")
    return g


def check_limits(max_linear: float, max_angular: float) -> None:
    """ValueError unless both speed limits are > 0 (math.inf: no limit)."""
    for name, limit in (("max_linear", max_linear), ("max_angular", max_angular)):
        if not limit > 0:
            raise ValueError(f"{name} must be > 0 (use math.inf for no limit), got {limit}")


def saturate(v_c: np.ndarray, max_linear: float, max_angular: float) -> tuple[np.ndarray, bool]:
    """(v_c · s, s < 1) with s = min(1, max_linear/‖v‖, max_angular/‖ω‖): the whole twist [v; ω] scaled,
    keeping its direction, so that neither limit is exceeded."""
    scale = min(1.0, max_linear / max(float(np.linalg.norm(v_c[:3])), 1e-300),
                max_angular / max(float(np.linalg.norm(v_c[3:])), 1e-300))
    return v_c * scale, scale < 1.0


class ServoLaw:
    """What every law shares (the interface `vservo.loop.pipeline.ServoPipeline` takes): its feature set
    `features` (names, error, missing, moment_error, converged, order, weights, tilt_hold, reset), the
    gains `gain` (6,) and the speed limits; `compute` gives v_c = `_velocity(current, e)` saturated
    (`saturate`), or zero velocity, valid=False and the reason when the target is lost."""

    gain: np.ndarray
    max_linear: float
    max_angular: float

    @property
    def order(self) -> int:
        """The moment order the law needs from the front end."""
        return self.features.order

    @property
    def weights(self) -> str:
        """The moment weights the law's features are extracted with ("binary" or "coverage")."""
        return self.features.weights

    @property
    def tilt_hold(self) -> bool:
        """True when ω_x, ω_y are not controlled (the paper's set): the pipeline holds the tilt."""
        return self.features.tilt_hold

    def reset(self) -> None:
        self.features.reset()

    def converged(self, out: ControlOutput, tolerances, intrinsics) -> bool:
        """`out` valid and within `tolerances` (centroid_px, area, alpha_deg) by the set's own criterion."""
        return out.valid and self.features.converged(out.moment_error, out.error, tolerances, intrinsics)

    def _velocity(self, current: Features, e: np.ndarray) -> np.ndarray:
        """v_c (6,) before saturation for the error e of the valid features `current`."""
        raise NotImplementedError

    def compute(self, current: Features) -> ControlOutput:
        """One step of the law for the current features."""
        reason = current.reason if not current.valid else self.features.missing(current)
        if reason:
            return ControlOutput(np.zeros(6), np.full(len(self.features.names), np.nan), False,
                                 f"target lost: {reason}", moment_error=np.full(4, np.nan))
        e = self.features.error(current)
        v_c, saturated = saturate(self._velocity(current, e), self.max_linear, self.max_angular)
        return ControlOutput(v_c, e, True, "", saturated, self.features.moment_error(current))


class VisualServoLaw(ServoLaw):
    """v_c = −K L̂⁻¹ (s − s*) for the feature set `feature_set` (module docstring)."""

    def __init__(self, desired: Features, depth: float, *, gain=DEFAULTS.gain, interaction: str = DEFAULTS.interaction,
                 max_linear: float = DEFAULTS.max_linear, max_angular: float = DEFAULTS.max_angular,
                 feature_set: str = DEFAULTS.features):
        """The law for `feature_set` with s* = `desired` at depth Z* = `depth` (m); the keyword defaults are
        the servo's (`vservo.settings.DEFAULTS`)."""
        if not desired.valid:
            raise ValueError(f"desired features are invalid: {desired.reason}")
        if not (math.isfinite(depth) and depth > 0):
            raise ValueError(f"desired depth must be a finite positive number of metres, got {depth}")
        if interaction not in INTERACTIONS:
            raise ValueError(f"interaction must be one of {INTERACTIONS}, got {interaction!r}")
        check_limits(max_linear, max_angular)
        self.features = make_feature_set(feature_set, desired, depth)
        self.desired, self.depth, self.gain = desired, float(depth), gains(gain)
        self.interaction, self.feature_set = interaction, feature_set
        self.max_linear, self.max_angular = float(max_linear), float(max_angular)
        self.columns = list(self.features.columns)
        L_star = self.features.interaction(desired, "desired")
        if not np.all(np.isfinite(L_star)):
            raise ValueError(f"feature set {feature_set!r}: the desired interaction matrix is not finite")
        sv = np.linalg.svd(L_star, compute_uv=False)
        self.condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
        if not self.condition < 1e8:
            raise ValueError(f"feature set {feature_set!r}: the desired interaction matrix is singular "
                             f"(condition {self.condition:.3g}); the desired view cannot fix all controlled axes")

    def _velocity(self, current: Features, e: np.ndarray) -> np.ndarray:
        """v_c = −K L̂⁻¹ e on the controlled axes (least squares for more rows than axes), 0 on the others."""
        L = self.features.interaction(current, self.interaction)
        g = self.gain[self.columns]
        v = -g * (np.linalg.solve(L, e) if L.shape[0] == L.shape[1] else np.linalg.lstsq(L, e, rcond=None)[0])
        v_c = np.zeros(6)
        v_c[self.columns] = v
        return v_c
