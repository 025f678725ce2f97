"""Kinematics of the 7-DOF Amtec PowerCube arm (paper Table I, standard DH).

Standard Denavit–Hartenberg: the transform of link i is

    A_i = Rz(θ_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)

and the flange pose is T_0_7 = A_1 ⋯ A_7.  Table I has a_i = 0 for every link,
α = (−90, 90, −90, 90, −90, 90, 0)°, d = (d1, 0, d3, 0, d5, 0, d7).

The geometric Jacobian in the base frame stacks, for revolute joint i with axis
z_{i−1} through origin p_{i−1} (both of frame i−1),

    J_v,i = z_{i−1} × (p_7 − p_{i−1}),    J_ω,i = z_{i−1}.

θ7 rolls the tool about the flange z axis, so it does not move the flange origin:
the positioning task uses the 3×6 block J_v[:, :6] (paper eq. 1).

Three forms are provided: `fk`/`jacobian` (one configuration, 4×4 and 6×7),
`position_jacobian` (the lean single-step path of every resolver), and
`fk_batch`/`jacobian_batch`/`position_jacobian_batch` (N configurations at once,
for training and evaluation).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Link offsets of the PowerCube arm in Table I, metres.
D1, D3, D5, D7 = 0.318, 0.3375, 0.3085, 0.2656

#: Default joint limits, radians: PowerCube PR rotary modules (θ1, θ3, θ5, θ7)
#: turn ±160°, PW pivot modules (θ2, θ4, θ6) ±115° with this arm's links.
DEFAULT_LOWER = np.radians([-160.0, -115.0, -160.0, -115.0, -160.0, -115.0, -160.0])
DEFAULT_UPPER = -DEFAULT_LOWER

#: Home posture: elbow and wrist bent so the flange points down over the middle
#: of the paper's workspace cube, about (0.45, 0, 0.15) m.
HOME = np.radians([0.0, 35.70, 0.0, 89.19, 0.0, 55.11, 0.0])


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """A = Rz(θ) Tz(d) Tx(a) Rx(α), the standard DH link transform (4×4)."""
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


@dataclass(frozen=True)
class JointLimits:
    """Per-joint position limits (rad) and a velocity limit (rad/s)."""

    lower: np.ndarray = field(default_factory=lambda: DEFAULT_LOWER.copy())
    upper: np.ndarray = field(default_factory=lambda: DEFAULT_UPPER.copy())
    max_velocity: np.ndarray = field(default_factory=lambda: np.full(7, np.radians(60.0)))

    def __post_init__(self):
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        vel = np.broadcast_to(np.asarray(self.max_velocity, float), lo.shape).copy()
        if lo.shape != hi.shape or lo.ndim != 1:
            raise ValueError(f"joint limits: lower {lo.shape} and upper {hi.shape} must be equal 1-D shapes")
        bad = np.flatnonzero(~(lo < hi))
        if bad.size:
            raise ValueError(f"joint limits: lower must be < upper (joint {bad[0] + 1})")
        if not np.all(vel > 0):
            raise ValueError("joint limits: max_velocity must be positive")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "max_velocity", vel)

    def violations(self, q: np.ndarray) -> np.ndarray:
        """Boolean mask of joints of q (…, 7) outside [lower, upper]."""
        q = np.asarray(q)
        return (q < self.lower) | (q > self.upper)

    def clamp(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower, self.upper)

    def contains(self, q: np.ndarray) -> bool:
        return not bool(np.any(self.violations(q)))


class PowerCube:
    """The 7-DOF PowerCube arm of the paper: DH model, FK, Jacobians, limits."""

    def __init__(self, d=(D1, D3, D5, D7), limits: JointLimits | None = None):
        d1, d3, d5, d7 = (float(v) for v in d)
        self.d = np.array([d1, 0.0, d3, 0.0, d5, 0.0, d7])
        self.a = np.zeros(7)
        self.alpha = np.radians([-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, 0.0])
        self.limits = limits or JointLimits()
        self._d = tuple(self.d)

    # ------------------------------------------------------------------ single
    def link_frames(self, q) -> np.ndarray:
        """T_0_i for i = 0..7 as an (8, 4, 4) array (frame 0 is the base)."""
        q = _check_q(q)
        frames = np.empty((8, 4, 4))
        frames[0] = np.eye(4)
        for i in range(7):
            frames[i + 1] = frames[i] @ dh_transform(q[i], self.d[i], self.a[i], self.alpha[i])
        return frames

    def fk(self, q) -> np.ndarray:
        """4×4 flange pose T_0_7(q) in the base frame."""
        return self.link_frames(q)[-1]

    def jacobian(self, q) -> np.ndarray:
        """6×7 geometric Jacobian [J_v; J_ω] of the flange in the base frame."""
        frames = self.link_frames(q)
        z = frames[:7, :3, 2]
        p = frames[:7, :3, 3]
        pe = frames[7, :3, 3]
        return np.vstack([np.cross(z, pe - p).T, z.T])

    def position_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Flange position x (3,) and the 3×6 position Jacobian ∂x/∂θ1..6.

        The lean path (see `_position_chain`): 5 µs, against 52 µs for `fk` + `jacobian`
        (measured side by side; the resolvers run the same chain compiled, `vservo.kernels`).
        """
        qs = q.tolist() if isinstance(q, np.ndarray) else list(q)
        x, jac, _ = _position_chain([math.cos(v) for v in qs], [math.sin(v) for v in qs], self._d)
        return np.array(x), np.array(jac)

    def inverse_kinematics(self, T_base_flange, q_seed=HOME, tol: float = 1e-9, max_iter: int = 300,
                           damping: float = 1e-3) -> np.ndarray:
        """Joint angles (7,) putting the flange at T_base_flange (full 6-DOF pose).

        Damped least squares: e = [p_d − p; log(R_d Rᵀ)] (base frame), Δq = Jᵀ(JJᵀ + δ²I)⁻¹ e with
        J the 6×7 geometric Jacobian, steps capped at 0.2 rad, clamped to the joint limits.  Starting
        from q_seed the minimum-norm steps keep the posture near the seed.  Raises ValueError if the
        pose is not reached to `tol` (m and rad) within the limits.
        """
        T_d = np.asarray(T_base_flange, dtype=float)
        if T_d.shape != (4, 4) or not np.all(np.isfinite(T_d)):
            raise ValueError(f"inverse kinematics: target must be a finite 4×4 pose, got shape {T_d.shape}")
        lim = self.limits
        q = lim.clamp(_check_q(q_seed))
        err = np.inf
        for _ in range(max_iter):
            T = self.fk(q)
            e = np.concatenate([T_d[:3, 3] - T[:3, 3], rotation_log(T_d[:3, :3] @ T[:3, :3].T)])
            err = float(np.abs(e).max())
            if err < tol:
                return q
            J = self.jacobian(q)
            dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
            q = lim.clamp(q + dq * min(1.0, 0.2 / max(np.abs(dq).max(), 1e-12)))
        raise ValueError(f"pose not reachable within the joint limits from the given seed "
                         f"(residual {err:.3g} after {max_iter} iterations)")

    # ----------------------------------------------------------------- batched
    def link_frames_batch(self, q) -> np.ndarray:
        """T_0_i for N configurations: (N, 8, 4, 4)."""
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != 7:
            raise ValueError(f"joint batch must have shape (N, 7), got {q.shape}")
        n = q.shape[0]
        ct, st = np.cos(q), np.sin(q)
        ca, sa = np.cos(self.alpha), np.sin(self.alpha)
        A = np.zeros((n, 7, 4, 4))
        A[..., 0, 0], A[..., 0, 1], A[..., 0, 2] = ct, -st * ca, st * sa
        A[..., 1, 0], A[..., 1, 1], A[..., 1, 2] = st, ct * ca, -ct * sa
        A[..., 2, 1], A[..., 2, 2], A[..., 2, 3] = sa, ca, self.d
        A[..., 0, 3], A[..., 1, 3] = self.a * ct, self.a * st
        A[..., 3, 3] = 1.0
        frames = np.empty((n, 8, 4, 4))
        frames[:, 0] = np.eye(4)
        for i in range(7):
            frames[:, i + 1] = frames[:, i] @ A[:, i]
        return frames

    def fk_batch(self, q) -> np.ndarray:
        """Flange poses for N configurations: (N, 4, 4)."""
        return self.link_frames_batch(q)[:, -1]

    def jacobian_batch(self, q) -> np.ndarray:
        """Geometric Jacobians for N configurations: (N, 6, 7)."""
        frames = self.link_frames_batch(q)
        z = frames[:, :7, :3, 2]
        p = frames[:, :7, :3, 3]
        pe = frames[:, 7:8, :3, 3]
        jv = np.cross(z, pe - p)
        return np.concatenate([jv.transpose(0, 2, 1), z.transpose(0, 2, 1)], axis=1)

    def position_jacobian_batch(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Flange positions (N, 3) and position Jacobians (N, 3, 6) for q of shape (N, ≥6)."""
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] < 6:
            raise ValueError(f"joint batch must have shape (N, 6) or (N, 7), got {q.shape}")
        qt = q.T
        x, jac, _ = _position_chain(np.cos(qt), np.sin(qt), self._d)
        n = q.shape[0]
        rows = [np.stack([np.broadcast_to(v, (n,)) for v in row], axis=-1) for row in jac]
        return np.stack(x, axis=-1), np.stack(rows, axis=1)


def _position_chain(cq, sq, d):
    """Flange position, position Jacobian rows and joint axes, unrolled for Table I.

    With a_i = 0, each link maps the axis columns (x, y, z) of frame i−1 by
    Rz(θ_i) then Rx(α_i):  x' = c x + s y,  and for α = −90°: y' = −z, z' = c y − s x;
    for α = +90°: y' = z, z' = s x − c y.  Origins move along z only where d_i ≠ 0:
    p_1 = p_2 = d1 z_0, p_3 = p_4 = p_2 + d3 z_2, p_5 = p_6 = p_4 + d5 z_4, x = p_6 + d7 z_6.
    Column i of J_v is z_{i−1} × (x − p_{i−1}).  Works on floats and on
    arrays of configurations alike: cq, sq are cos θ_i, sin θ_i (floats or arrays).
    """
    d1, _, d3, _, d5, _, d7 = d
    c, s = cq[0], sq[0]
    x0, x1, x2 = c, s, 0.0
    y0, y1, y2 = 0.0, 0.0, -1.0
    z10, z11, z12 = -s, c, 0.0
    c, s = cq[1], sq[1]                                    # joint 2, α = +90°
    nx0, nx1, nx2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
    z20, z21, z22 = s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2
    x0, x1, x2, y0, y1, y2 = nx0, nx1, nx2, z10, z11, z12
    p30, p31, p32 = d3 * z20, d3 * z21, d1 + d3 * z22
    c, s = cq[2], sq[2]                                    # joint 3, α = −90°
    nx0, nx1, nx2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
    z30, z31, z32 = c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2
    x0, x1, x2, y0, y1, y2 = nx0, nx1, nx2, -z20, -z21, -z22
    c, s = cq[3], sq[3]                                    # joint 4, α = +90°
    nx0, nx1, nx2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
    z40, z41, z42 = s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2
    x0, x1, x2, y0, y1, y2 = nx0, nx1, nx2, z30, z31, z32
    p50, p51, p52 = p30 + d5 * z40, p31 + d5 * z41, p32 + d5 * z42
    c, s = cq[4], sq[4]                                    # joint 5, α = −90°
    nx0, nx1, nx2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
    z50, z51, z52 = c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2
    x0, x1, x2, y0, y1, y2 = nx0, nx1, nx2, -z40, -z41, -z42
    c, s = cq[5], sq[5]                                    # joint 6, α = +90°
    z60, z61, z62 = s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2
    e0, e1, e2 = p50 + d7 * z60, p51 + d7 * z61, p52 + d7 * z62
    r0, r1, r2 = e0, e1, e2 - d1                                   # x − p_1 (= x − p_2)
    t0, t1, t2 = e0 - p30, e1 - p31, e2 - p32                      # x − p_3 (= x − p_4)
    u0, u1, u2 = e0 - p50, e1 - p51, e2 - p52                      # x − p_5
    jac = ((-e1, z11 * r2 - z12 * r1, z21 * t2 - z22 * t1, z31 * t2 - z32 * t1, z41 * u2 - z42 * u1, z51 * u2 - z52 * u1),
           (e0, z12 * r0 - z10 * r2, z22 * t0 - z20 * t2, z32 * t0 - z30 * t2, z42 * u0 - z40 * u2, z52 * u0 - z50 * u2),
           (0.0, z10 * r1 - z11 * r0, z20 * t1 - z21 * t0, z30 * t1 - z31 * t0, z40 * u1 - z41 * u0, z50 * u1 - z51 * u0))
    axes = ((0.0, 0.0, 1.0), (z10, z11, z12), (z20, z21, z22), (z30, z31, z32),
            (z40, z41, z42), (z50, z51, z52), (z60, z61, z62))
    return (e0, e1, e2), jac, axes


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (7,):
        raise ValueError(f"joint vector must have 7 entries, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"joint vector has non-finite entries: {q}")
    return q


def rotation_log(R: np.ndarray) -> np.ndarray:
    """so(3) logarithm of rotations R (…, 3, 3): rotation vectors φ (…, 3), |φ| ≤ π, exp([φ]×) = R.

    φ = θ/(2 sin θ) · (R32 − R23, R13 − R31, R21 − R12) with cos θ = (tr R − 1)/2;
    near θ = π the axis comes from the symmetric part, (R + I)/2 = a aᵀ.
    """
    R = np.asarray(R, dtype=float)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    sin = np.sin(angle)
    factor = np.where(angle < 1e-6, 0.5 + angle ** 2 / 12.0, angle / (2.0 * np.where(sin > 1e-12, sin, 1.0)))
    phi = factor[..., None] * w
    near_pi = np.pi - angle < 1e-4
    if np.any(near_pi):
        S = (R[near_pi] + np.eye(3)) / 2.0
        col = np.argmax(np.diagonal(S, axis1=-2, axis2=-1), axis=-1)
        axis = S[np.arange(len(S)), :, col] / np.sqrt(np.maximum(S[np.arange(len(S)), col, col], 1e-300))[:, None]
        sign = np.where(np.einsum("ni,ni->n", axis, w[near_pi]) < 0, -1.0, 1.0)
        phi[near_pi] = (sign * angle[near_pi])[:, None] * axis
    return phi


def rotation_exp(phi: np.ndarray) -> np.ndarray:
    """Rodrigues: exp([φ]×) for rotation vectors φ (…, 3) → (…, 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    angle = np.linalg.norm(phi, axis=-1)[..., None, None]
    K = np.zeros(phi.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    small = angle < 1e-8
    a = np.where(small, 1.0 - angle ** 2 / 6.0, np.sin(angle) / np.where(small, 1.0, angle))
    b = np.where(small, 0.5 - angle ** 2 / 24.0, (1.0 - np.cos(angle)) / np.where(small, 1.0, angle ** 2))
    return np.eye(3) + a * K + b * (K @ K)
