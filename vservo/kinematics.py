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

    n_joints = 7

    def __init__(self, d=(D1, D3, D5, D7), limits: JointLimits | None = None):
        d1, d3, d5, d7 = (float(v) for v in d)
        self.d = np.array([d1, 0.0, d3, 0.0, d5, 0.0, d7])
        self.a = np.zeros(7)
        self.alpha = np.radians([-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, 0.0])
        self.limits = limits or JointLimits()
        self._d = tuple(self.d)
        # sign of sin(α_i) for the lean path (cos α_i = 0 for i < 7).
        self._sa = tuple(int(round(math.sin(al))) for al in self.alpha)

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

        The lean path used by every resolver at each step: exploits a_i = 0 and
        α_i = ±90° so that each link only rotates two axis columns, then
        J_i = z_{i−1} × (x − p_{i−1}).  Pure float arithmetic, one array built.
        """
        # Rotation columns (x, y, z axes) and origin of frame 0.
        xa, ya, za = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
        px = py = pz = 0.0
        zs, ps = [], []
        dd, sa = self._d, self._sa
        for i in range(6):
            zs.append(za)
            ps.append((px, py, pz))
            c, s = math.cos(q[i]), math.sin(q[i])
            d = dd[i]
            if d:
                px += d * za[0]
                py += d * za[1]
                pz += d * za[2]
            # Rz(θ): x' = c x + s y, y' = −s x + c y; then Rx(±90°): y'' = ±z, z'' = ∓y'.
            nx = (c * xa[0] + s * ya[0], c * xa[1] + s * ya[1], c * xa[2] + s * ya[2])
            ny = (c * ya[0] - s * xa[0], c * ya[1] - s * xa[1], c * ya[2] - s * xa[2])
            if sa[i] > 0:
                xa, ya, za = nx, za, (-ny[0], -ny[1], -ny[2])
            else:
                xa, ya, za = nx, (-za[0], -za[1], -za[2]), ny
        d = dd[6]
        px += d * za[0]
        py += d * za[1]
        pz += d * za[2]
        jac = []
        for (zx, zy, zz), (ox, oy, oz) in zip(zs, ps):
            rx, ry, rz = px - ox, py - oy, pz - oz
            jac.append((zy * rz - zz * ry, zz * rx - zx * rz, zx * ry - zy * rx))
        return np.array((px, py, pz)), np.array(jac).T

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
        """Flange positions (N, 3) and position Jacobians (N, 3, 6)."""
        q = np.asarray(q, dtype=float)
        if q.ndim == 2 and q.shape[1] == 6:
            q = np.concatenate([q, np.zeros((q.shape[0], 1))], axis=1)
        frames = self.link_frames_batch(q)
        z = frames[:, :6, :3, 2]
        p = frames[:, :6, :3, 3]
        pe = frames[:, 7, :3, 3]
        return pe, np.cross(z, pe[:, None, :] - p).transpose(0, 2, 1)


def _check_q(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (7,):
        raise ValueError(f"joint vector must have 7 entries, got shape {q.shape}")
    if not np.all(np.isfinite(q)):
        raise ValueError(f"joint vector has non-finite entries: {q}")
    return q


def rotation_log(R: np.ndarray) -> np.ndarray:
    """so(3) logarithm: the rotation vector φ (axis·angle, |φ| ≤ π) with exp([φ]×) = R."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:
        # Near π: axis from the symmetric part.
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        axis = (R[:, i] + R[i, :]) / 2.0
        axis[i] = axis[i] if axis[i] else 1.0
        axis /= np.linalg.norm(axis)
        return angle * axis
    return angle / (2.0 * math.sin(angle)) * w


def reach_posture(arm: PowerCube, x_goal, q_start=HOME, tol=1e-7, max_iter=200, damping=1e-3) -> np.ndarray:
    """Posture reached from q_start by moving the flange to x_goal.

    An experiment set-up helper (not a control path): damped least-squares
    iterations Δθ = Jᵀ(JJᵀ + δ²I)⁻¹ e on θ1..6, within joint limits.  Raises
    ValueError if x_goal is not reached to tol.
    """
    q = np.array(q_start, dtype=float)
    x_goal = np.asarray(x_goal, dtype=float)
    for _ in range(max_iter):
        x, J = arm.position_jacobian(q)
        e = x_goal - x
        if np.linalg.norm(e) < tol:
            return q
        step = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(3), e)
        scale = min(1.0, 0.2 / max(np.abs(step).max(), 1e-12))
        q[:6] = np.clip(q[:6] + scale * step, arm.limits.lower[:6], arm.limits.upper[:6])
    raise ValueError(f"reach_posture: {x_goal} not reached from the given posture (residual {np.linalg.norm(e):.3g} m)")
