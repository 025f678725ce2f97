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

Three forms are provided: `fk`/`jacobian`/`fk_jacobian` (one configuration, 4×4 and
6×7), `position_jacobian` (x and the 3×6 J_v of the positioning task), and
`fk_batch`/`jacobian_batch`/`fk_jacobian_batch`/`position_jacobian_batch` (N configurations
at once, for training and evaluation).  Each is one pass of the unrolled chain
`_position_chain`, compiled with numba (cached on disk, exact IEEE arithmetic: no fastmath).
`link_frames`/`link_frames_batch` with `jacobian_from_frames` are the plain numpy DH product,
kept as the independent reference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np

#: Link offsets of the PowerCube arm in Table I, metres.
D1, D3, D5, D7 = 0.318, 0.3375, 0.3085, 0.2656
#: Table I's rows (standard DH, a_i = 0): offsets d_i (m) and twists α_i (rad) of the seven links.
TABLE_I_D = np.array([D1, 0.0, D3, 0.0, D5, 0.0, D7])
TABLE_I_ALPHA = np.radians([-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, 0.0])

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
    """Per-joint position limits (rad), a velocity limit (rad/s) and, where known, an acceleration limit
    (rad/s², None when not stated)."""

    lower: np.ndarray = field(default_factory=lambda: DEFAULT_LOWER.copy())
    upper: np.ndarray = field(default_factory=lambda: DEFAULT_UPPER.copy())
    max_velocity: np.ndarray = field(default_factory=lambda: np.full(7, np.radians(60.0)))
    max_acceleration: np.ndarray | None = None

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
        if self.max_acceleration is not None:
            acc = np.broadcast_to(np.asarray(self.max_acceleration, float), lo.shape).copy()
            if not np.all(acc > 0):
                raise ValueError("joint limits: max_acceleration must be positive")
            object.__setattr__(self, "max_acceleration", acc)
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


class PoseBatches:
    """The batched forms of a model whose `_pose_batch(q, pose, jacobian)` fills (N, 4, 4) tip poses and
    (N, 6, n) Jacobians in one pass of its chain per posture (the PowerCube's, `rigmodel.arm.ArmModel`)."""

    def fk_batch(self, q) -> np.ndarray:
        """Tip poses for N postures: (N, 4, 4)."""
        return self._pose_batch(q, True, False)[0]

    def jacobian_batch(self, q) -> np.ndarray:
        """Geometric Jacobians for N postures: (N, 6, n)."""
        return self._pose_batch(q, False, True)[1]

    def fk_jacobian_batch(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(`fk_batch(q)`, `jacobian_batch(q)`) from one pass of the chain per posture."""
        return self._pose_batch(q, True, True)


def damped_inverse_kinematics(arm, T_d: np.ndarray, q: np.ndarray, *, tol: float, max_iter: int, damping: float,
                              who: str = "") -> np.ndarray:
    """Joint angles putting `arm`'s tip at the checked pose T_d, from the seed q (clamped to `arm.limits`).

    Damped least squares: e = [p_d − p; log(R_d Rᵀ)] (base frame), Δq = Jᵀ(JJᵀ + δ²I)⁻¹ e with J the 6×n
    geometric Jacobian (`arm.fk_jacobian`), steps capped at 0.2 rad, clamped to the joint limits; the
    minimum-norm steps keep the posture near the seed.  ValueError (starting with `who`) if the pose is not
    reached to `tol` (m and rad) within the limits in `max_iter` steps."""
    lim = arm.limits
    q = lim.clamp(q)
    err = math.inf
    for _ in range(max_iter):
        T, J = arm.fk_jacobian(q)
        e = np.concatenate([T_d[:3, 3] - T[:3, 3], rotation_log(T_d[:3, :3] @ T[:3, :3].T)])
        err = float(np.abs(e).max())
        if err < tol:
            return q
        dq = J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), e)
        q = lim.clamp(q + dq * min(1.0, 0.2 / max(np.abs(dq).max(), 1e-12)))
    raise ValueError(f"{who}pose not reachable within the joint limits from the seed "
                     f"(residual {err:.3g} after {max_iter} iterations)")


class PowerCube(PoseBatches):
    """The 7-DOF PowerCube arm of the paper: DH model, FK, Jacobians, limits."""

    def __init__(self, d=(D1, D3, D5, D7), limits: JointLimits | None = None):
        d1, d3, d5, d7 = (float(v) for v in d)
        self.d = np.array([d1, 0.0, d3, 0.0, d5, 0.0, d7])
        self.a = np.zeros(7)
        self.alpha = TABLE_I_ALPHA.copy()
        self.limits = limits or JointLimits()
        self._d = self.d.copy()  # the compiled chain's offsets (a = 0 and α of Table I are built in)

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
        T = np.empty((4, 4))
        _pose(q, self._d, T, _NO_JACOBIAN)
        return T

    def jacobian(self, q) -> np.ndarray:
        """6×7 geometric Jacobian [J_v; J_ω] of the flange in the base frame."""
        J = np.empty((6, 7))
        _pose(q, self._d, _NO_POSE, J)
        return J

    def fk_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(`fk(q)`, `jacobian(q)`) from one pass of the chain."""
        T, J = np.empty((4, 4)), np.empty((6, 7))
        _pose(q, self._d, T, J)
        return T, J

    def position_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Flange position x (3,) and the 3×6 position Jacobian ∂x/∂θ1..6, for q of 6 or 7 entries."""
        x, jac = np.empty(3), np.empty((3, 6))
        _checked(_position_into, q, ((6,), (7,)), self._d, x, jac)
        return x, jac

    def inverse_kinematics(self, T_base_flange, q_seed=HOME, tol: float = 1e-9, max_iter: int = 300,
                           damping: float = 1e-3) -> np.ndarray:
        """Joint angles (7,) putting the flange at T_base_flange (full 6-DOF pose): `damped_inverse_kinematics`
        from q_seed."""
        T_d = np.asarray(T_base_flange, dtype=float)
        if T_d.shape != (4, 4) or not np.all(np.isfinite(T_d)):
            raise ValueError(f"inverse kinematics: target must be a finite 4×4 pose, got shape {T_d.shape}")
        return damped_inverse_kinematics(self, T_d, _check_q(q_seed), tol=tol, max_iter=max_iter, damping=damping)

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

    def _pose_batch(self, q, pose: bool, jacobian: bool) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != 7:
            raise ValueError(f"joint batch must have shape (N, 7), got {q.shape}")
        n = q.shape[0]
        T, J = np.empty((n if pose else 0, 4, 4)), np.empty((n if jacobian else 0, 6, 7))
        _pose_batch_into(np.ascontiguousarray(q), self._d, T, J)
        return T, J

    def position_jacobian_batch(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Flange positions (N, 3) and position Jacobians (N, 3, 6) for q of shape (N, ≥6)."""
        q = np.asarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] < 6:
            raise ValueError(f"joint batch must have shape (N, 6) or (N, 7), got {q.shape}")
        x, jac = np.empty((q.shape[0], 3)), np.empty((q.shape[0], 3, 6))
        _position_batch_into(np.ascontiguousarray(q), self._d, x, jac)
        return x, jac


def jacobian_from_frames(frames: np.ndarray) -> np.ndarray:
    """Geometric Jacobians (…, 6, 7) from link frames T_0_0..T_0_7 (…, 8, 4, 4) (`link_frames`):
    column i is [z_{i−1} × (p_7 − p_{i−1}); z_{i−1}] (the numpy reference of the compiled chain)."""
    z = frames[..., :7, :3, 2]
    p = frames[..., :7, :3, 3]
    jv = np.cross(z, frames[..., 7:8, :3, 3] - p)
    return np.concatenate([np.swapaxes(jv, -1, -2), np.swapaxes(z, -1, -2)], axis=-2)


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


#: Options of every compiled kinematics kernel: cached on disk, exact IEEE arithmetic (no fastmath).
#: `vservo.resolution.kernels` uses these options and this compiled `_chain` too.
_JIT = {"cache": True, "error_model": "numpy"}
_chain = numba.njit(**_JIT)(_position_chain)
#: Zero-size stand-ins for an output a caller does not want (`_pose_row` skips them).
_NO_POSE, _NO_JACOBIAN = np.empty((0, 4)), np.empty((0, 7))


@numba.njit(**_JIT)
def _finite(q) -> bool:
    for v in q:
        if not math.isfinite(v):
            return False
    return True


@numba.njit(**_JIT)
def _chain_at(q, d):
    """`_position_chain` at θ1..θ6 = q[0..5] with the offsets d (7,)."""
    c = (math.cos(q[0]), math.cos(q[1]), math.cos(q[2]), math.cos(q[3]), math.cos(q[4]), math.cos(q[5]))
    s = (math.sin(q[0]), math.sin(q[1]), math.sin(q[2]), math.sin(q[3]), math.sin(q[4]), math.sin(q[5]))
    return _chain(c, s, (d[0], d[1], d[2], d[3], d[4], d[5], d[6]))


@numba.njit(**_JIT)
def _pose_row(q, d, T, J):
    """T ← T_0_7(q) (4×4) and J ← [J_v; J_ω] (6×7) from one pass; a zero-size T or J is skipped.

    The chain gives p_7, the J_v columns 1..6 and the joint axes z_0..z_6.  The flange axes follow
    from the last two: α6 = +90° makes y_6 = z_5, so x_6 = y_6 × z_6, and joint 7 (α7 = 0) turns
    them about z_7 = z_6: x_7 = c7 x_6 + s7 y_6, y_7 = c7 y_6 − s7 x_6.  θ7 does not move the
    flange origin: column 7 of J_v is z_6 × (p_7 − p_6) = z_6 × d7 z_6 = 0.
    """
    p, jv, axes = _chain_at(q, d)
    if T.shape[0]:
        y, z = axes[5], axes[6]
        x = (y[1] * z[2] - y[2] * z[1], y[2] * z[0] - y[0] * z[2], y[0] * z[1] - y[1] * z[0])
        c, s = math.cos(q[6]), math.sin(q[6])
        for r in range(3):
            T[r, 0] = c * x[r] + s * y[r]
            T[r, 1] = c * y[r] - s * x[r]
            T[r, 2] = z[r]
            T[r, 3] = p[r]
            T[3, r] = 0.0
        T[3, 3] = 1.0
    if J.shape[0]:
        for r in range(3):
            for i in range(6):
                J[r, i] = jv[r][i]
            J[r, 6] = 0.0
            for i in range(7):
                J[3 + r, i] = axes[i][r]


@numba.njit(**_JIT)
def _pose_into(q, d, T, J) -> bool:
    """`_pose_row` for one configuration q (7,); False (nothing written) if q is not finite."""
    if not _finite(q):
        return False
    _pose_row(q, d, T, J)
    return True


@numba.njit(**_JIT)
def _pose_batch_into(q, d, T, J):
    """`_pose_row` for each row of q (N, 7) into T (N or 0, 4, 4) and J (N or 0, 6, 7)."""
    no_pose, no_jacobian = np.empty((0, 4)), np.empty((0, 7))
    for k in range(q.shape[0]):
        _pose_row(q[k], d, T[k] if T.shape[0] else no_pose, J[k] if J.shape[0] else no_jacobian)


@numba.njit(**_JIT)
def _position_row(q, d, x, jac):
    """x ← flange position (3,), jac ← J_v[:, :6] (3×6) at θ1..θ6 = q[0..5]."""
    p, jv, _ = _chain_at(q, d)
    for r in range(3):
        x[r] = p[r]
        for i in range(6):
            jac[r, i] = jv[r][i]


@numba.njit(**_JIT)
def _position_into(q, d, x, jac) -> bool:
    """`_position_row` for one configuration q (6 or 7 entries); False if q is not finite."""
    if not _finite(q):
        return False
    _position_row(q, d, x, jac)
    return True


@numba.njit(**_JIT)
def _position_batch_into(q, d, x, jac):
    for k in range(q.shape[0]):
        _position_row(q[k], d, x[k], jac[k])


def _checked(into, q, shapes, d, out1, out2) -> None:
    """`into(q, d, out1, out2)` (a compiled wrapper returning False for a non-finite q) for q checked here
    (one of `shapes`, as a C-contiguous float vector) and there (finite)."""
    v = np.ascontiguousarray(q, dtype=float)
    if v.shape not in shapes:
        raise ValueError(f"joint vector must have {' or '.join(str(s[0]) for s in shapes)} entries, "
                         f"got shape {np.shape(q)}")
    if not into(v, d, out1, out2):
        raise ValueError(f"joint vector has non-finite entries: {v}")


def _pose(q, d, T, J) -> None:
    """`_pose_into` for a checked q of 7 entries (`_checked`)."""
    _checked(_pose_into, q, ((7,),), d, T, J)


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
