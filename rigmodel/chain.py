"""The compiled kinematics of any serial chain of revolute joints (numba, one code path for every arm).

An arm is stated as T_base_tip(q) = O_0 · R(a_1, q_1) · O_1 · R(a_2, q_2) ⋯ R(a_n, q_n) · O_n, with O_i
fixed 4×4 transforms and a_i unit axes (`rigmodel.arm.ArmModel`).  `canonical_chain` rewrites it with
every joint turning about its own z axis: a_i = S_i e_z for a rotation S_i (a signed permutation when
a_i is ± a coordinate axis, so those chains stay exact), R(a_i, q) = S_i Rz(q) S_iᵀ, hence

    T = C_0 · Rz(q_1) · C_1 ⋯ Rz(q_n) · C_n,   C_0 = O_0 S_1,  C_i = S_iᵀ O_i S_{i+1},  C_n = S_nᵀ O_n,

stored as the (n + 1, 3, 4) array of the C_i's top rows (the kernels' only description of the arm).

`chain_pose_row` walks it once: in the world frame F_i = C_0 Rz(q_1) ⋯ C_{i−1} joint i sits at
p_i = F_i's origin with axis z_i = F_i's z column, and turning by q_i maps F's axis columns (x, y) to
(c x + s y, c y − s x).  The geometric Jacobian column of joint i is [z_i × (p_tip − p_i); z_i]
(base-frame axes).  Exact IEEE arithmetic (no fastmath), cached on disk, no allocation per posture:
the Jacobian's columns hold p_i and z_i until the tip is known.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from rigmodel.kinematics import _JIT, _finite

#: Zero-size stand-ins for an output a caller does not want (`chain_pose_row` skips them).
NO_POSE, NO_JACOBIAN = np.empty((0, 4)), np.empty((0, 0))


def axis_frame(axis) -> np.ndarray:
    """A rotation S (3×3) with S e_z = axis (unit): columns x, y = axis × x, axis, where x is e_x (e_y when
    the axis is within 45° of ±e_x) made orthogonal to the axis.  Exact for ± coordinate axes."""
    z = np.asarray(axis, dtype=float)
    helper = np.eye(3)[1 if abs(z[0]) > math.sqrt(0.5) else 0]
    x = helper - (helper @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def canonical_chain(origins: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """The kernels' chain (n + 1, 3, 4): C_0 = O_0 S_1, C_i = S_iᵀ O_i S_{i+1}, C_n = S_nᵀ O_n (module doc)."""
    n = len(axes)
    frames = [np.eye(4) for _ in range(n + 2)]  # S_0 = S_{n+1} = I
    for i, a in enumerate(axes, start=1):
        frames[i][:3, :3] = axis_frame(a)
    chain = [frames[i].T @ origins[i] @ frames[i + 1] for i in range(n + 1)]
    return np.ascontiguousarray(np.array(chain)[:, :3, :])


@numba.njit(**_JIT)
def chain_pose_row(q, chain, T, J):
    """T ← T_base_tip(q) (4×4) and J ← [J_v; J_ω] (6×n) of the chain at q (n,); a zero-size T or J is skipped.

    Callable from other compiled kernels (as `rigmodel.kinematics._pose_row` with the chain for d).
    """
    n = chain.shape[0] - 1
    jac = J.shape[0] > 0
    C = chain[0]
    x0, x1, x2 = C[0, 0], C[1, 0], C[2, 0]
    y0, y1, y2 = C[0, 1], C[1, 1], C[2, 1]
    z0, z1, z2 = C[0, 2], C[1, 2], C[2, 2]
    p0, p1, p2 = C[0, 3], C[1, 3], C[2, 3]
    for i in range(n):
        if jac:
            J[0, i], J[1, i], J[2, i] = p0, p1, p2
            J[3, i], J[4, i], J[5, i] = z0, z1, z2
        c, s = math.cos(q[i]), math.sin(q[i])
        u0, u1, u2 = c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2
        v0, v1, v2 = c * y0 - s * x0, c * y1 - s * x1, c * y2 - s * x2
        C = chain[i + 1]
        p0 += u0 * C[0, 3] + v0 * C[1, 3] + z0 * C[2, 3]
        p1 += u1 * C[0, 3] + v1 * C[1, 3] + z1 * C[2, 3]
        p2 += u2 * C[0, 3] + v2 * C[1, 3] + z2 * C[2, 3]
        x0, y0, z0 = (u0 * C[0, 0] + v0 * C[1, 0] + z0 * C[2, 0], u0 * C[0, 1] + v0 * C[1, 1] + z0 * C[2, 1],
                      u0 * C[0, 2] + v0 * C[1, 2] + z0 * C[2, 2])
        x1, y1, z1 = (u1 * C[0, 0] + v1 * C[1, 0] + z1 * C[2, 0], u1 * C[0, 1] + v1 * C[1, 1] + z1 * C[2, 1],
                      u1 * C[0, 2] + v1 * C[1, 2] + z1 * C[2, 2])
        x2, y2, z2 = (u2 * C[0, 0] + v2 * C[1, 0] + z2 * C[2, 0], u2 * C[0, 1] + v2 * C[1, 1] + z2 * C[2, 1],
                      u2 * C[0, 2] + v2 * C[1, 2] + z2 * C[2, 2])
    if T.shape[0]:
        T[0, 0], T[0, 1], T[0, 2], T[0, 3] = x0, y0, z0, p0
        T[1, 0], T[1, 1], T[1, 2], T[1, 3] = x1, y1, z1, p1
        T[2, 0], T[2, 1], T[2, 2], T[2, 3] = x2, y2, z2, p2
        T[3, 0], T[3, 1], T[3, 2], T[3, 3] = 0.0, 0.0, 0.0, 1.0
    if jac:
        for i in range(n):
            r0, r1, r2 = p0 - J[0, i], p1 - J[1, i], p2 - J[2, i]
            w0, w1, w2 = J[3, i], J[4, i], J[5, i]
            J[0, i], J[1, i], J[2, i] = w1 * r2 - w2 * r1, w2 * r0 - w0 * r2, w0 * r1 - w1 * r0


#: `chain_pose_into`'s outcomes (nothing is written unless OK).
OK, WRONG_LENGTH, NOT_FINITE = 0, 1, 2


@numba.njit("int64(float64[::1], float64[:, :, ::1], float64[:, ::1], float64[:, ::1])", **_JIT)
def chain_pose_into(q, chain, T, J) -> int:
    """`chain_pose_row` for one posture q (n,): OK, or WRONG_LENGTH or NOT_FINITE (nothing written).

    Compiled for C-contiguous float64 arrays only (a TypeError for anything else, which the caller
    converts): the dispatch of a single posture then costs less than the chain itself."""
    if q.shape[0] != chain.shape[0] - 1:
        return WRONG_LENGTH
    if not _finite(q):
        return NOT_FINITE
    chain_pose_row(q, chain, T, J)
    return OK


@numba.njit(**_JIT)
def chain_pose_batch_into(q, chain, T, J) -> bool:
    """`chain_pose_row` for each row of q (N, n) into T (N or 0, 4, 4) and J (N or 0, 6, n);
    False (nothing written) if any entry of q is not finite."""
    for k in range(q.shape[0]):
        if not _finite(q[k]):
            return False
    no_pose, no_jacobian = np.empty((0, 4)), np.empty((0, 0))
    for k in range(q.shape[0]):
        chain_pose_row(q[k], chain, T[k] if T.shape[0] else no_pose, J[k] if J.shape[0] else no_jacobian)
    return True
