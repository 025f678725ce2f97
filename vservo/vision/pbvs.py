"""Position-based visual servoing on a target's pose (ViSP's vpFeatureTranslation + vpFeatureThetaU).

The target's pose T_camera_target (`Features.T_camera_target`, e.g. a fiducial tag's, metres) is
measured in each frame; the desired pose T_cd_o (`desired_T_camera_target`) is the pose the camera
should see it at.  The current camera relative to the desired one is

    cdMc = T_cd_c = T_cd_o · T_c_o⁻¹   (R = cdRc, t = cd_t_c),

and the error e = (e_t, θu) (6,): θu the rotation vector of cdRc (θ ∈ [0, π], s* = 0, vpFeatureThetaU
cdRc) and, by `variant` (vpFeatureTranslation):
- "cdMc" (default): e_t = cd_t_c (s* = 0), L_t = [cdRc  0];
- "cMo": e_t = c_t_o − cd_t_o (the target's origin in the camera), L_t = [−I  [c_t_o]ₓ]
  (ṫ = −v − ω × t: the target's origin moves on a straight line in the camera frame);
and for θu (both variants) L_θu = [0  L_w], L_w = I + (θ/2)[u]ₓ + (1 − sinc θ / sinc²(θ/2)) [u]ₓ²
(ė = L v_c for the camera body twist v_c = [v; ω], moving the camera as T_o_c ← T_o_c·exp(v_c dt)).
The law is v_c = −K L⁻¹ e (L 6×6, solved exactly), K a scalar or one gain per twist axis; with
"cdMc" it is v = −K cdRcᵀ cd_t_c, ω = −K θu (L_w θu = θu), both errors decay as e^(−Kt) and the
camera centre moves on a straight line.  Per control period dt (the camera moved by exp(v_c dt),
unsaturated) θu falls by exactly 1 − K dt (ω = −K θu for both variants), and "cdMc"'s cd_t_c by 1 − K dt
up to a turn of O(K dt θ): with an exact pose the law converges when (1 − K dt)^k e₀ is within the
tolerances.  The law is only as steady as the measured pose, whose noise it follows at the full gain
(nothing filters it): near the desired view the tilt of a small tag seen square-on, with the matching
sideways shift (the camera orbiting the tag), is the pose's weakest part.  Gains and saturation are
VisualServoLaw's (`vservo.vision.control.gains`, `vservo.vision.control.saturate`): the whole twist is scaled by
min(1, max_linear/‖v‖, max_angular/‖ω‖).  A frame without a valid pose gives zero velocity,
valid=False and the reason.

`PoseServoLaw` has VisualServoLaw's interface (`compute`, `reset`, `converged`, `order`, `weights`,
`tilt_hold`, `feature_set` = "pbvs", `gain`, `features`), so `vservo.loop.pipeline.ServoPipeline` takes it
as its law.  Converged: θ below the α tolerance and ‖cd_t_c‖ below the translation that moves the
target's image by the centroid tolerance at the desired depth, ‖cd_t_c‖ · f_x / Z* < centroid_px.
"""
from __future__ import annotations

import math

import numpy as np

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import check_transform, invert_transform, skew
from vservo.settings import DEFAULTS
from vservo.vision.control import ServoLaw, check_limits, gains
from vservo.vision.features import Features

__all__ = ["VARIANTS", "PoseFeatures", "PoseServoLaw", "pose_error", "pose_interaction", "rotation_vector"]

VARIANTS = ("cdMc", "cMo")


def rotation_vector(R) -> np.ndarray:
    """θu of the rotation R (the log map, θ ∈ [0, π]): θ = atan2(‖w‖/2, (tr R − 1)/2) with
    w = (R32 − R23, R13 − R31, R21 − R12) = 2 sin θ · u, θu = w / (2 sinc θ); near θ = π (sin θ → 0)
    u comes from the symmetric part instead, uuᵀ = ((R + Rᵀ)/2 − cos θ I)/(1 − cos θ), signed like w."""
    R = np.asarray(R, dtype=float)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos = (np.trace(R) - 1.0) / 2.0
    theta = math.atan2(float(np.linalg.norm(w)) / 2.0, cos)
    if theta < math.pi - 1e-3:
        return w / (2.0 * _sinc(theta))
    uu = ((R + R.T) / 2.0 - cos * np.eye(3)) / (1.0 - cos)
    i = int(np.argmax(np.diag(uu)))
    u = uu[:, i] / math.sqrt(uu[i, i])
    return theta * (-u if u @ w < 0 else u)


def _sinc(x: float) -> float:
    return math.sin(x) / x if abs(x) > 1e-8 else 1.0 - x * x / 6.0


def pose_error(T_camera_target, desired_T_camera_target, variant: str = "cdMc") -> np.ndarray:
    """e = (e_t, θu) (6,) of the current camera relative to the desired one (module docstring)."""
    T_cd_c = check_transform(desired_T_camera_target, "desired T_camera_target") @ invert_transform(T_camera_target)
    theta_u = rotation_vector(T_cd_c[:3, :3])
    if variant == "cdMc":
        e_t = T_cd_c[:3, 3]
    else:
        e_t = np.asarray(T_camera_target, float)[:3, 3] - np.asarray(desired_T_camera_target, float)[:3, 3]
    return np.concatenate([e_t, theta_u])


def pose_interaction(T_camera_target, desired_T_camera_target, variant: str = "cdMc") -> np.ndarray:
    """L (6×6) with ė = L v_c for the error of `pose_error` (module docstring)."""
    T_cd_c = check_transform(desired_T_camera_target, "desired T_camera_target") @ invert_transform(T_camera_target)
    theta_u = rotation_vector(T_cd_c[:3, :3])
    theta = float(np.linalg.norm(theta_u))
    L_w = np.eye(3) + skew(theta_u / 2.0)
    if theta > 1e-8:
        U = skew(theta_u / theta)
        L_w += (1.0 - _sinc(theta) / _sinc(theta / 2.0) ** 2) * U @ U
    L = np.zeros((6, 6))
    if variant == "cdMc":
        L[:3, :3] = T_cd_c[:3, :3]
    else:
        L[:3, :3] = -np.eye(3)
        L[:3, 3:] = skew(np.asarray(T_camera_target, float)[:3, 3])
    L[3:, 3:] = L_w
    return L


class PoseFeatures:
    """The pose as the law's feature set (the interface of `vservo.vision.visual_features.FeatureSet` that the
    pipeline uses): names, error, interaction, missing, converged; no roll estimate (`roll` None)."""

    names = ("t_x", "t_y", "t_z", "tu_x", "tu_y", "tu_z")
    order, weights, tilt_hold = 3, "binary", False
    roll = None

    def __init__(self, desired_T_camera_target, variant: str = "cdMc", desired: Features | None = None):
        if variant not in VARIANTS:
            raise ValueError(f"pose error variant {variant!r}: choose one of {', '.join(VARIANTS)}")
        self.T_star = check_transform(desired_T_camera_target, "desired T_camera_target").copy()
        if not self.T_star[2, 3] > 0:
            raise ValueError(f"desired T_camera_target puts the target behind the camera (z = {self.T_star[2, 3]:.3g} m)")
        self.variant, self.desired = variant, desired
        self.depth = float(self.T_star[2, 3])

    def reset(self) -> None:
        """Nothing is carried from frame to frame."""

    @staticmethod
    def missing(f: Features) -> str:
        """Why `f` gives no pose ("" when it does)."""
        if f.T_camera_target is None:
            return "no pose of the target (a tag seen with its --tag-size gives one)"
        T = np.asarray(f.T_camera_target, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return "the target's pose is not a finite 4×4 transform"
        return ""

    def error(self, f: Features) -> np.ndarray:
        return pose_error(f.T_camera_target, self.T_star, self.variant)

    def interaction(self, f: Features) -> np.ndarray:
        return pose_interaction(f.T_camera_target, self.T_star, self.variant)

    def moment_error(self, f: Features) -> np.ndarray:
        """[Δx_g, Δy_g, Δa, Δα] against the desired features when given (for records and plots), else NaN."""
        if self.desired is None or not self.desired.valid:
            return np.full(4, np.nan)
        d = f.vector - self.desired.vector
        d[3] = math.remainder(d[3], math.pi)
        return d

    def converged(self, moment_error, feature_error, tolerances, intrinsics: CameraIntrinsics) -> bool:
        """θ < tolerances.alpha_deg and ‖cd_t_c‖ · f_x / Z* < tolerances.centroid_px (module docstring);
        `moment_error` is not used (the pose says it all)."""
        e = np.asarray(feature_error, float)
        if e.shape != (6,) or not np.all(np.isfinite(e)):
            return False
        t = e[:3] if self.variant == "cdMc" else self._cd_t_c(e)
        return (math.degrees(float(np.linalg.norm(e[3:]))) < tolerances.alpha_deg
                and float(np.linalg.norm(t)) * intrinsics.fx / self.depth < tolerances.centroid_px)

    def _cd_t_c(self, e: np.ndarray) -> np.ndarray:
        """cd_t_c from the "cMo" error: c_t_o = cd_t_o + e_t, cdRc = exp(θu), cd_t_c = cd_t_o − cdRc c_t_o."""
        theta_u = e[3:]
        theta = float(np.linalg.norm(theta_u))
        W = skew(theta_u)
        R = np.eye(3) + _sinc(theta) * W + 0.5 * _sinc(theta / 2.0) ** 2 * W @ W
        return self.T_star[:3, 3] - R @ (self.T_star[:3, 3] + e[:3])


class PoseServoLaw(ServoLaw):
    """v_c = −K L⁻¹ e on the target's pose (module docstring); VisualServoLaw's interface (`ServoLaw`)."""

    feature_set = "pbvs"

    def __init__(self, desired_T_camera_target, gain=DEFAULTS.gain, max_linear: float = DEFAULTS.max_linear,
                 max_angular: float = DEFAULTS.max_angular, *, variant: str = "cdMc",
                 desired: Features | None = None):
        """The law to the desired pose T_cd_o = `desired_T_camera_target` (4×4, metres); `desired`, the
        features seen there (optional), only gives the records their moment error."""
        check_limits(max_linear, max_angular)
        self.features = PoseFeatures(desired_T_camera_target, variant, desired)
        self.desired_T_camera_target = self.features.T_star
        self.desired = desired
        self.gain = gains(gain)
        self.max_linear, self.max_angular = float(max_linear), float(max_angular)
        self.depth = self.features.depth

    @classmethod
    def from_features(cls, desired: Features, **kw) -> PoseServoLaw:
        """The law to the pose of the target in the desired features (e.g. those of the desired image's tag)."""
        if not desired.valid:
            raise ValueError(f"desired features are invalid: {desired.reason}")
        if desired.T_camera_target is None:
            raise ValueError("desired features hold no target pose (a tag seen with its --tag-size gives one)")
        return cls(desired.T_camera_target, desired=desired, **kw)

    def _velocity(self, current: Features, e: np.ndarray) -> np.ndarray:
        """v_c = −K L⁻¹ e (L 6×6, `PoseFeatures.interaction`)."""
        return -self.gain * np.linalg.solve(self.features.interaction(current), e)
