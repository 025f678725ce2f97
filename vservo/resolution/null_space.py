"""Compiled pieces of the secondary objectives (`vservo.resolution.secondary`): z = −k ∇h(q), the exact
null-space projector and the cap of the null-space motion.

`secondary` is `vservo.resolution.secondary.pack_secondary`'s [code, k, null cap, ρ, critic sweeps, critic
leak, q_home (n)]; `arm` the packed arm of `vservo.resolution.kernels`.  J is the kernels' 6×n_t Jacobian
[J_v; J_ω] of the chain the task runs on (base frame, tip linear velocity), `jac` its task rows (m×n_t, m = 3
or 6).  Compiled exactly (no fast-math), as the kernels' checks.
"""
from __future__ import annotations

import numba
import numpy as np

from rigmodel.kinematics import _JIT as _EXACT
from vservo.resolution.secondary import BAND_CREEP, HOME, OBJECTIVES, W_FLOOR

LIMITS, MANIPULABILITY = OBJECTIVES["limits"], OBJECTIVES["manipulability"]


@numba.njit(**_EXACT)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(**_EXACT)
def jacobian_derivative(J, k, m, out):
    """out (m×n_t) ← ∂J_task/∂q_k of the geometric Jacobian, from J's own columns (revolute joints, z_i = J_ω,i):
    ∂J_v,i/∂q_k = z_k × J_v,i for k ≤ i, z_i × J_v,k for k > i; ∂J_ω,i/∂q_k = z_k × z_i for k < i, 0 for k ≥ i."""
    n = J.shape[1]
    zk0, zk1, zk2 = J[3, k], J[4, k], J[5, k]
    for i in range(n):
        if k <= i:
            out[0, i], out[1, i], out[2, i] = _cross(zk0, zk1, zk2, J[0, i], J[1, i], J[2, i])
        else:
            out[0, i], out[1, i], out[2, i] = _cross(J[3, i], J[4, i], J[5, i], J[0, k], J[1, k], J[2, k])
        if m == 6:
            if k < i:
                out[3, i], out[4, i], out[5, i] = _cross(zk0, zk1, zk2, J[3, i], J[4, i], J[5, i])
            else:
                out[3, i], out[4, i], out[5, i] = 0.0, 0.0, 0.0


@numba.njit(**_EXACT)
def manipulability_gradient(J, m, u, s, vt, out):
    """out (n_t) ← ∇w, w = √det(J Jᵀ) = Π_j σ_j of the task rows, from their thin SVD (u, s, vt):
    ∂w/∂q_k = Σ_j (Π_{l≠j} σ_l) u_jᵀ (∂J/∂q_k) v_j (no division: finite at a singularity); returns w."""
    n, r = J.shape[1], s.shape[0]
    w = 1.0
    for j in range(r):
        w *= s[j]
    others = np.empty(r)
    for j in range(r):
        acc = 1.0
        for other in range(r):
            if other != j:
                acc *= s[other]
        others[j] = acc
    dj = np.empty((m, n))
    for k in range(n):
        jacobian_derivative(J, k, m, dj)
        g = 0.0
        for j in range(r):
            acc = 0.0
            for i in range(n):
                col = 0.0
                for row in range(m):
                    col += u[row, j] * dj[row, i]
                acc += col * vt[j, i]
            g += others[j] * acc
        out[k] = g
    return w


@numba.njit(**_EXACT)
def manipulability_step(J, m, u, s, vt, k, z):
    """z (n_t) ← k ∇w / max(w, `W_FLOOR`) = −k ∇h/|h| for h = −w (`manipulability_gradient`)."""
    w = manipulability_gradient(J, m, u, s, vt, z)
    scale = k / max(w, W_FLOOR)
    for i in range(z.shape[0]):
        z[i] *= scale


@numba.njit(**_EXACT)
def joint_objective_step(q, arm, secondary, z):
    """z (n_t) ← −k ∇h(q) of the limits or posture objective (`vservo.resolution.secondary`, module doc) over
    the task's first n_t joints."""
    n_t, joints = z.shape[0], int(arm[0])
    k = secondary[1]
    if int(secondary[0]) == LIMITS:
        rho = secondary[3]
        for i in range(n_t):
            lower, upper = arm[3 + i], arm[3 + joints + i]
            band = rho * (upper - lower)
            if q[i] < lower + band:
                z[i] = k * (lower + band - q[i])
            elif q[i] > upper - band:
                z[i] = -k * (q[i] - upper + band)
            else:
                z[i] = 0.0
    else:
        for i in range(n_t):
            z[i] = -k * (q[i] - secondary[HOME + i])


@numba.njit(**_EXACT)
def objective_step(q, J, m, u, s, vt, arm, secondary, z):
    """z (n_t) ← −k ∇h(q) of objective `secondary` (`manipulability_step` from the task rows' thin SVD (u, s,
    vt), else `joint_objective_step`)."""
    if int(secondary[0]) == MANIPULABILITY:
        manipulability_step(J, m, u, s, vt, secondary[1], z)
    else:
        joint_objective_step(q, arm, secondary, z)


@numba.njit(**_EXACT)
def objective_direction(q, J, jac, arm, secondary, z):
    """z (n_t) ← −k ∇h(q) of objective `secondary` for the task rows `jac` (m × n_t) of J (6 × n_t), taking their
    SVD only for the manipulability objective (`manipulability_step`, else `joint_objective_step`); returns the
    singular values it took (none for a joint objective), for `objective_value`."""
    if int(secondary[0]) == MANIPULABILITY:
        u, s, vt = np.linalg.svd(np.ascontiguousarray(jac), full_matrices=False)
        manipulability_step(J, jac.shape[0], u, s, vt, secondary[1], z)
        return s
    joint_objective_step(q, arm, secondary, z)
    return np.empty(0)


@numba.njit(**_EXACT)
def objective_value(q, s, arm, secondary):
    """h(q) of objective `secondary` (`vservo.resolution.secondary`, module doc), s the task rows' singular
    values: limits ½ Σ δ_i², manipulability −log max(Π σ_j, `W_FLOOR`), posture ½ ‖q − q_home‖², over the
    task's n_t joints (n_t = len(q) here)."""
    code, joints = int(secondary[0]), int(arm[0])
    if code == MANIPULABILITY:
        w = 1.0
        for j in range(s.shape[0]):
            w *= s[j]
        return -np.log(max(w, W_FLOOR))
    h = 0.0
    for i in range(q.shape[0]):
        if code == LIMITS:
            lower, upper = arm[3 + i], arm[3 + joints + i]
            band = secondary[3] * (upper - lower)
            d = max(0.0, lower + band - q[i]) + max(0.0, q[i] - upper + band)
        else:
            d = q[i] - secondary[HOME + i]
        h += 0.5 * d * d
    return h


@numba.njit(**_EXACT)
def project_null(m, s, vt, z):
    """z ← N z, N = I − J⁺J the exact projector onto the null space of task rows (m × n_t) whose thin SVD has
    singular values s and right vectors vt: those of σ_j > max(m, n_t)·ε·σ_1 removed, so J N z = 0 to rounding."""
    n_t = vt.shape[1]
    tol = max(m, n_t) * np.finfo(np.float64).eps * s[0]
    for j in range(s.shape[0]):
        if s[j] > tol:
            acc = 0.0
            for i in range(n_t):
                acc += vt[j, i] * z[i]
            for i in range(n_t):
                z[i] -= acc * vt[j, i]


@numba.njit(**_EXACT)
def cap_null_motion(nz, q, arm, secondary):
    """nz scaled in place by one factor s ∈ [0, 1] (its direction, hence its null-space property, kept): the
    largest with max_i |s nz_i| ≤ secondary[2] (the null cap) that takes no joint into the limits band
    (`vservo.resolution.secondary.BAND`): a joint moving toward its limit keeps s |nz_i| ≤ max(0, d_i − ρ r_i) +
    `BAND_CREEP`, d_i the range left to that limit, r_i the joint's range (the creep lets a joint that the task's
    Jacobian leaves out of the null space, a structural zero of N z in rounding, not stop the motion).  Whatever
    the objective, the null-space motion never carries a joint nearer a limit than the band's edge (the task's
    own motion may)."""
    joints, rho = int(arm[0]), secondary[3]
    peak = 0.0
    for i in range(nz.shape[0]):
        peak = max(peak, abs(nz[i]))
    scale = 1.0 if peak <= secondary[2] else secondary[2] / peak
    for i in range(nz.shape[0]):
        if nz[i] == 0.0:
            continue
        lower, upper = arm[3 + i], arm[3 + joints + i]
        left = max(0.0, (upper - q[i] if nz[i] > 0.0 else q[i] - lower) - rho * (upper - lower)) + BAND_CREEP
        if scale * abs(nz[i]) > left:
            scale = left / abs(nz[i])
    for i in range(nz.shape[0]):
        nz[i] *= scale


@numba.njit(**_EXACT)
def exact_null_step(q, jac, J, arm, secondary, dq):
    """dq += N z of `projected_null_step` from the thin SVD of the task rows `jac`."""
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    projected_null_step(q, J, jac.shape[0], u, s, vt, arm, secondary, dq)


@numba.njit(**_EXACT)
def pinv_solve(u, s, vt, e):
    """J⁺ e from the thin SVD J = U Σ Vᵀ, σ_j ≤ 1e-15·σ_1 dropped (numpy's `pinv` cut-off)."""
    y = np.zeros(s.shape[0])
    cut = 1e-15 * s[0]
    for j in range(s.shape[0]):
        if s[j] > cut:
            acc = 0.0
            for r in range(u.shape[0]):
                acc += u[r, j] * e[r]
            y[j] = acc / s[j]
    return vt.T @ y


@numba.njit(**_EXACT)
def projected_null_step(q, J, m, u, s, vt, arm, secondary, dq):
    """dq += N z, N the exact projector onto the null space of the task rows (m × n_t) whose thin SVD is
    (u, s, vt) (`project_null`); z = −k ∇h (`objective_step`), N z capped (`cap_null_motion`)."""
    n_t = vt.shape[1]
    z = np.empty(n_t)
    objective_step(q, J, m, u, s, vt, arm, secondary, z)
    project_null(m, s, vt, z)
    cap_null_motion(z, q, arm, secondary)
    for i in range(n_t):
        dq[i] += z[i]
