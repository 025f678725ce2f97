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

Feed-forward of the target's own motion (`FeedForward`, ViSP's ∂e/∂t term; optional, off by default).
With a moving target the error evolves as

    ė = L v_c + ∂e/∂t,

and the proportional law alone lags it: at a constant ∂e/∂t = ė_t the discrete loop
e_{k+1} = (1 − K dt) e_k + dt ė_t settles at e = ė_t/K.  Each iteration k estimates

    r_k = (e_k − e_{k−1})/dt − L̂₆ ξ_{k−1}                  (the error's rate not due to the camera)
    d_k = d_{k−1} + β (r_k − d_{k−1}),  β = 1 − exp(−dt/τ)   (first-order low-pass, time constant τ)

ξ_{k−1} the camera twist executed over the last period (the pipeline's, from the joint angles read;
else the twist the law last commanded), L̂₆ the set's L̂ over all six twist axes, and commands

    v_c = −K L̂⁺ e − L̂⁺ d_k    (then the saturation as above),

which removes the lag: e → 0 at a constant ė_t.  The filter keeps image noise out of the joints: a
still target seen with white noise of std σ on e gives r the std √2 σ/dt and d the std
(β/dt) σ √(2/(2 − β)), i.e. β/√(2 − β) of r's (`FeedForward.noise_fraction`; 0.13 at dt = 0.1 s,
τ = `FEEDFORWARD_TAU` = 0.5 s).  A target moving along a lap at Ω rad/s is followed with
the residual |1 − 1/(1 + iΩτ)| = Ωτ/√(1 + Ω²τ²) of its rate (0.2 at Ω = 0.4 rad/s).  The estimate
starts at d = 0 and restarts (no e_{k−1}, d = 0) when the target is lost and at `reset()`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vservo.settings import DEFAULTS
from vservo.vision.features import Features
from vservo.vision.visual_features import INTERACTIONS, make_feature_set

__all__ = ["FEEDFORWARD_TAU", "INTERACTIONS", "ControlOutput", "FeedForward", "ServoLaw", "VisualServoLaw",
           "check_limits", "gains", "saturate"]

FEEDFORWARD_TAU = 0.5  # s: the feed-forward filter's time constant τ (module docstring)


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
    feedforward: np.ndarray | None = None  # d_k, the estimate of ∂e/∂t fed forward (None: off, or lost)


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


class FeedForward:
    """The filtered estimate d_k of ∂e/∂t (module docstring) at control period `dt`, time constant `tau`."""

    def __init__(self, dt: float, tau: float = FEEDFORWARD_TAU):
        for name, value in (("dt", dt), ("tau", tau)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"feed-forward {name} must be a positive number of seconds, got {value}")
        self.dt, self.tau = float(dt), float(tau)
        self.beta = -math.expm1(-self.dt / self.tau)  # β = 1 − exp(−dt/τ)
        self.reset()

    @property
    def noise_fraction(self) -> float:
        """std(d)/std(r) for white noise on e: β/√(2 − β) (module docstring)."""
        return self.beta / math.sqrt(2.0 - self.beta)

    def reset(self) -> None:
        """No previous error, d = 0: the next `update` only remembers its error."""
        self._last_error: np.ndarray | None = None
        self.estimate: np.ndarray | None = None

    def update(self, e: np.ndarray, L6: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """d_k from the error e_k, the set's L̂₆ (rows × 6) and the twist ξ_{k−1} executed since e_{k−1}."""
        e = np.asarray(e, float)
        if self.estimate is None:
            self.estimate = np.zeros_like(e)
        if self._last_error is not None:
            rate = (e - self._last_error) / self.dt - L6 @ np.asarray(twist, float)
            self.estimate = self.estimate + self.beta * (rate - self.estimate)
        self._last_error = e.copy()
        return self.estimate


class ServoLaw:
    """What every law shares (the interface `vservo.loop.pipeline.ServoPipeline` takes): its feature set
    `features` (names, error, missing, moment_error, converged, order, weights, tilt_hold, reset), the
    gains `gain` (6,) and the speed limits; `compute` gives v_c = `_velocity(current, e)` (+ the law's
    feed-forward, `_feedforward_velocity`) saturated (`saturate`), or zero velocity, valid=False and the
    reason when the target is lost.  `feedforward`: the law's `FeedForward`, None for none."""

    gain: np.ndarray
    max_linear: float
    max_angular: float
    feedforward: FeedForward | None = None
    _commanded = np.zeros(6)  # the v_c last commanded (replaced, never changed in place)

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
        self._commanded = np.zeros(6)
        if self.feedforward is not None:
            self.feedforward.reset()

    def converged(self, out: ControlOutput, tolerances, intrinsics) -> bool:
        """`out` valid and within `tolerances` (centroid_px, area, alpha_deg) by the set's own criterion."""
        return out.valid and self.features.converged(out.moment_error, out.error, tolerances, intrinsics)

    def _velocity(self, current: Features, e: np.ndarray) -> np.ndarray:
        """v_c (6,) before saturation for the error e of the valid features `current`."""
        raise NotImplementedError

    def _feedforward_velocity(self, current: Features, e: np.ndarray,
                              twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the feed-forward's share of v_c (6,), its estimate d_k); only a law with a `feedforward` has one."""
        raise NotImplementedError

    def compute(self, current: Features, twist=None) -> ControlOutput:
        """One step of the law for the current features; `twist` ξ (6,) is the camera twist executed since
        the previous frame, for the feed-forward (None: the twist this law last commanded)."""
        reason = current.reason if not current.valid else self.features.missing(current)
        if reason:
            if self.feedforward is not None:
                self.feedforward.reset()
            self._commanded = np.zeros(6)
            return ControlOutput(np.zeros(6), np.full(len(self.features.names), np.nan), False,
                                 f"target lost: {reason}", moment_error=np.full(4, np.nan))
        e = self.features.error(current)
        v_c, d = self._velocity(current, e), None
        if self.feedforward is not None:
            v_ff, d = self._feedforward_velocity(current, e, self._commanded if twist is None else twist)
            v_c = v_c + v_ff
        v_c, saturated = saturate(v_c, self.max_linear, self.max_angular)
        self._commanded = v_c
        return ControlOutput(v_c, e, True, "", saturated, self.features.moment_error(current), feedforward=d)


class VisualServoLaw(ServoLaw):
    """v_c = −K L̂⁻¹ (s − s*) for the feature set `feature_set` (module docstring)."""

    def __init__(self, desired: Features, depth: float, *, gain=DEFAULTS.gain, interaction: str = DEFAULTS.interaction,
                 max_linear: float = DEFAULTS.max_linear, max_angular: float = DEFAULTS.max_angular,
                 feature_set: str = DEFAULTS.features, feedforward: FeedForward | None = None):
        """The law for `feature_set` with s* = `desired` at depth Z* = `depth` (m), the target's motion fed
        forward by `feedforward` when given; the keyword defaults are the servo's (`vservo.settings.DEFAULTS`)."""
        if not desired.valid:
            raise ValueError(f"desired features are invalid: {desired.reason}")
        if not (math.isfinite(depth) and depth > 0):
            raise ValueError(f"desired depth must be a finite positive number of metres, got {depth}")
        if interaction not in INTERACTIONS:
            raise ValueError(f"interaction must be one of {INTERACTIONS}, got {interaction!r}")
        check_limits(max_linear, max_angular)
        self.features = make_feature_set(feature_set, desired, depth)
        self.desired, self.depth, self.gain = desired, float(depth), gains(gain)
        self.interaction, self.feature_set, self.feedforward = interaction, feature_set, feedforward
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


    def _solve(self, current: Features, rhs: np.ndarray, scale) -> np.ndarray:
        """−scale · L̂⁻¹ rhs on the controlled axes (least squares for more rows than axes), 0 on the others."""
        L = self.features.interaction(current, self.interaction)
        v = -scale * (np.linalg.solve(L, rhs) if L.shape[0] == L.shape[1] else np.linalg.lstsq(L, rhs, rcond=None)[0])
        v_c = np.zeros(6)
        v_c[self.columns] = v
        return v_c

    def _velocity(self, current: Features, e: np.ndarray) -> np.ndarray:
        """v_c = −K L̂⁻¹ e on the controlled axes (least squares for more rows than axes), 0 on the others."""
        return self._solve(current, e, self.gain[self.columns])

    def _feedforward_velocity(self, current: Features, e: np.ndarray,
                              twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(−L̂⁺ d_k, d_k): d_k from `FeedForward.update` with L̂₆, the set's L̂ over all six twist axes."""
        L6 = np.vstack([ft.interaction_at(current, self.interaction) for ft in self.features.features])
        d = self.feedforward.update(e, L6, twist)
        return self._solve(current, d, 1.0), d.copy()
