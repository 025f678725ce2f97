"""Hand–eye and base-frame transforms of twists.

Default hand–eye mounting (`DEFAULT_HAND_EYE`, T_flange_camera): the paper puts the
camera inside the gripper with camera x along gripper y and camera y along gripper x.
Read literally that is a reflection (det = −1); the project uses the proper rotation
of +90° about the gripper z axis: x_c = +y_g, y_c = −x_g, z_c = +z_g (the camera looks
out along the approach axis).  The camera centre sits on the flange axis, 5 cm in
front of the flange.

Twists are [v; ω] (linear first).  Conventions used below:
- a *body* twist of frame b is the velocity of b's origin and b's angular velocity, both
  expressed in b (the camera twist v_c of the visual-servo law is one);
- body twists of rigidly attached frames a, b relate by the adjoint:
  V_a = Ad(T_a_b) V_b with Ad(T) = [[R, [p]ₓR], [0, R]];
- the resolver takes the flange twist in the *base* frame: the velocity of the flange
  origin and the angular velocity, both rotated into the base by R_base_flange (the
  frame of the geometric Jacobian `PowerCube.jacobian`).
"""
from __future__ import annotations

import numpy as np

DEFAULT_HAND_EYE = np.array([
    [0.0, -1.0, 0.0, 0.0],
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.05],
    [0.0, 0.0, 0.0, 1.0],
])

_TOL = 1e-6


def check_rotation(R, name: str = "rotation") -> np.ndarray:
    """Return R as a float 3×3 array if it is a proper rotation (RᵀR = I, det R = +1 within 1e-6);
    else ValueError naming the problem (shape, non-finite, not orthonormal, reflection)."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"{name}: expected a 3×3 matrix, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name}: contains NaN or infinite entries")
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > _TOL:
        raise ValueError(f"{name}: not orthonormal (max |RᵀR − I| = {err:.3g})")
    if np.linalg.det(R) < 0:
        raise ValueError(f"{name}: det = −1, a reflection, not a proper rotation (det = +1)")
    return R


def check_transform(T, name: str = "transform") -> np.ndarray:
    """Return T as a float 4×4 array if it is a rigid transform (last row [0 0 0 1], proper rotation)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected a 4×4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains NaN or infinite entries")
    if np.abs(T[3] - (0.0, 0.0, 0.0, 1.0)).max() > _TOL:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    check_rotation(T[:3, :3], f"{name} rotation")
    return T


def _twist(v, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    if v.shape != (6,):
        raise ValueError(f"{name}: expected a 6-vector twist [v; ω], got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: contains NaN or infinite entries")
    return v


def skew(w) -> np.ndarray:
    """[w]ₓ, the 3×3 matrix with [w]ₓ u = w × u."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def invert_transform(T) -> np.ndarray:
    """T⁻¹ = [[Rᵀ, −Rᵀp], [0, 1]] of a rigid transform."""
    T = check_transform(T)
    R, p = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ p
    return out


def adjoint(T) -> np.ndarray:
    """Ad(T) = [[R, [p]ₓR], [0, R]] (6×6), mapping body twists [v; ω] of frame b to frame a for T = T_a_b."""
    T = check_transform(T)
    R, p = T[:3, :3], T[:3, 3]
    Ad = np.zeros((6, 6))
    Ad[:3, :3] = R
    Ad[:3, 3:] = skew(p) @ R
    Ad[3:, 3:] = R
    return Ad


def se3_exp(twist) -> np.ndarray:
    """exp of the twist [v; ω] as a 4×4 transform (Rodrigues for R, V = I + (1−cos θ)/θ² [ω]ₓ +
    (θ − sin θ)/θ³ [ω]ₓ², p = V v).  Right-multiplying a pose by se3_exp(V·dt) moves it by the body twist V."""
    twist = _twist(twist, "twist")
    v, w = twist[:3], twist[3:]
    theta = float(np.linalg.norm(w))
    W = skew(w)
    W2 = W @ W
    if theta < 1e-8:  # series: sin θ/θ → 1, (1−cos θ)/θ² → ½, (θ − sin θ)/θ³ → ⅙
        a, b, c = 1.0, 0.5, 1.0 / 6.0
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + a * W + b * W2
    T[:3, 3] = (np.eye(3) + b * W + c * W2) @ v
    return T


def camera_twist_to_flange(v_c, T_flange_camera=DEFAULT_HAND_EYE) -> np.ndarray:
    """Flange body twist from the camera body twist: V_f = Ad(T_flange_camera) V_c.

    The lever arm p × ω appears in the linear part when the camera is off the flange origin."""
    return adjoint(check_transform(T_flange_camera, "T_flange_camera")) @ _twist(v_c, "camera twist")


def flange_twist_to_base(v_f, T_base_flange) -> np.ndarray:
    """Flange twist in the base frame: [R v; R ω] with R = R_base_flange (velocity of the flange origin)."""
    R = check_transform(T_base_flange, "T_base_flange")[:3, :3]
    v_f = _twist(v_f, "flange twist")
    return np.concatenate([R @ v_f[:3], R @ v_f[3:]])


def camera_twist_to_base(v_c, T_base_flange, T_flange_camera=DEFAULT_HAND_EYE) -> np.ndarray:
    """Camera body twist → flange twist in the base frame (what the resolver consumes)."""
    return flange_twist_to_base(camera_twist_to_flange(v_c, T_flange_camera), T_base_flange)
