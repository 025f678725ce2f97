"""SNAC transitions of a posture critic on the arm, compiled: every step of every point in one pass.

`vservo.resolution.snac.transitions` states the algorithm in numpy (and runs it for the paper's grid and the
linear plant); this kernel does the same arithmetic per point, fused in one loop (small m×m
working arrays per step, no batch-sized temporaries): the
chain and Jacobian of the arm model (`rigmodel.chain.chain_pose_row`, any arm), the firing rules
(`vservo.resolution.kernels.firing_rules`),
λ_a = W̄ e, u = R⁻¹Jᵀλ_a, the capped and clamped step, and for the transitions picked for the fit
λ_d = Q e(k+1) + W̄(k+1) e(k+1) and λ_t = λ_a + (I + (Q + W̄) G)⁻¹ (λ_d − λ_a), where
G = J S R⁻¹ Jᵀ is the step's real sensitivity: S holds the cap's scale for every joint the clamp
left free and 0 for a clamped one.
Points are independent, so they run in parallel (`prange`) and write fixed output rows: the
result is the same for any thread count.  Compiled exactly (no fastmath).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from rigmodel.chain import chain_pose_row
from vservo.resolution.kernels import firing_rules

_FLAGS = {"cache": True, "error_model": "numpy", "parallel": True}
_SERIAL = {"cache": True, "error_model": "numpy"}


@numba.njit(**_SERIAL)
def rotation_log(R, out):
    """φ with exp([φ]×) = R (3×3) into out (3,): φ = θ/(2 sin θ) (R32 − R23, R13 − R31, R21 − R12),
    cos θ = (tr R − 1)/2; near θ = π the axis comes from (R + I)/2 = a aᵀ (as `rigmodel.kinematics.rotation_log`)."""
    cos = min(1.0, max(-1.0, (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0))
    angle = math.acos(cos)
    w0, w1, w2 = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    if math.pi - angle < 1e-4:
        col = 0
        for i in range(1, 3):
            if R[i, i] > R[col, col]:
                col = i
        norm = math.sqrt(max((R[col, col] + 1.0) / 2.0, 1e-300))
        a = [(R[i, col] + (1.0 if i == col else 0.0)) / 2.0 / norm for i in range(3)]
        sign = -1.0 if a[0] * w0 + a[1] * w1 + a[2] * w2 < 0 else 1.0
        for i in range(3):
            out[i] = sign * angle * a[i]
        return
    sin = math.sin(angle)
    factor = 0.5 + angle * angle / 12.0 if angle < 1e-6 else angle / (2.0 * sin)
    out[0], out[1], out[2] = factor * w0, factor * w1, factor * w2


@numba.njit(**_SERIAL)
def _observe(q, chain, goal_x, goal_R, m, T, J, e, R):
    """T, J at q and the task error e: x_d − x, and for the pose task log(R_d Rᵀ) as well."""
    chain_pose_row(q, chain, T, J)
    for r in range(3):
        e[r] = goal_x[r] - T[r, 3]
    if m == 6:
        for i in range(3):
            for k in range(3):
                acc = 0.0
                for c in range(3):
                    acc += goal_R[i, c] * T[k, c]
                R[i, k] = acc
        rotation_log(R, e[3:])


@numba.njit(**_SERIAL)
def _shoulder_weights(q, head, d, weights, m, rules, mu, out):
    """W̄_s = Σ_k μ̄_k W_k (m×m, in the consequents' shoulder frame) at posture q into out; rules, mu ← the
    firing rules and their weights."""
    firing_rules(q, head, d, rules, mu)
    for i in range(m):
        for c in range(m):
            out[i, c] = 0.0
    for k in range(rules.shape[0]):
        if mu[k] != 0.0:
            row = weights[rules[k]]
            for i in range(m):
                for c in range(m):
                    out[i, c] += mu[k] * row[m * i + c]


@numba.njit(**_SERIAL)
def _turn(c1, s1, v, out, sign):
    """out ← R_z(θ1) v (sign 1) or R_z(θ1)ᵀ v (sign −1) on each 3-block of v; c1, s1 = cos θ1, sin θ1."""
    for b in range(0, v.shape[0], 3):
        x, y = v[b], v[b + 1]
        out[b] = c1 * x - sign * s1 * y
        out[b + 1] = c1 * y + sign * s1 * x
        out[b + 2] = v[b + 2]


@numba.njit(**_SERIAL)
def _costate(W, c1, s1, e, scratch, out):
    """out ← R_z(θ1) W̄_s R_z(θ1)ᵀ e, the base-frame costate of e (scratch: m entries)."""
    _turn(c1, s1, e, out, -1.0)
    _matvec(W, out, scratch)
    _turn(c1, s1, scratch, out, 1.0)


@numba.njit(**_SERIAL)
def _base_matrix(W, c1, s1, out):
    """out ← R_z(θ1) W̄_s R_z(θ1)ᵀ (m×m): row i of W̄_s R_zᵀ is R_z W̄_s[i]; then R_z turns every column."""
    m = W.shape[0]
    for i in range(m):
        _turn(c1, s1, W[i], out[i], 1.0)
    for c in range(m):
        for b in range(0, m, 3):
            x, y = out[b, c], out[b + 1, c]
            out[b, c] = c1 * x - s1 * y
            out[b + 1, c] = c1 * y + s1 * x


@numba.njit(**_SERIAL)
def _mul(A, B, out, transpose_b=False):
    """out ← A B (or A Bᵀ) for small dense matrices, in a fixed order (no BLAS)."""
    for i in range(A.shape[0]):
        for j in range(out.shape[1]):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[i, k] * (B[j, k] if transpose_b else B[k, j])
            out[i, j] = acc


@numba.njit(**_SERIAL)
def _matvec(A, x, out, transpose=False):
    """out ← A x (or Aᵀ x), fixed order."""
    rows = A.shape[1] if transpose else A.shape[0]
    for i in range(rows):
        acc = 0.0
        for k in range(x.shape[0]):
            acc += (A[k, i] if transpose else A[i, k]) * x[k]
        out[i] = acc


@numba.njit(**_SERIAL)
def _solve_small(A, x):
    """x ← A⁻¹ x for a small dense A (Gaussian elimination, partial pivoting; A is overwritten; training only)."""
    n = x.shape[0]
    for col in range(n):
        pivot = col
        for r in range(col + 1, n):
            if abs(A[r, col]) > abs(A[pivot, col]):
                pivot = r
        if pivot != col:
            for c in range(n):
                A[col, c], A[pivot, c] = A[pivot, c], A[col, c]
            x[col], x[pivot] = x[pivot], x[col]
        for r in range(col + 1, n):
            f = A[r, col] / A[col, col]
            for c in range(col, n):
                A[r, c] -= f * A[col, c]
            x[r] -= f * x[col]
    for r in range(n - 1, -1, -1):
        acc = x[r]
        for c in range(r + 1, n):
            acc -= A[r, c] * x[c]
        x[r] = acc / A[r, r]


@numba.njit(**_FLAGS)
def posture_transitions(q0, goal_x, goal_R, steps, slots, chain, lower, upper, max_step, head, weights, Q, r_inv,
                        out_rules, out_mu, out_e, out_lam, out_ok, out_cost):
    """Run `steps` steps from each start q0[i] toward its goal; write the picked transitions.

    slots[k, i] ≥ 0 is the output row of point i's transition at step k (−1: not picked); a row
    whose ‖e‖ ≤ 1e-12 is left out (out_ok false).  `chain` is the arm model's (`ArmModel.chain`, all n
    joints) for the pose task, its position chain (`vservo.resolution.kernels.position_chain`) for the
    position task; the joints u drives are the Jacobian's first len(r_inv) columns (the p position joints
    for the position task, all n for the pose task); the step is scaled to
    max|u_i| ≤ max_step and θ + u clamped to [lower, upper] (as `vservo.resolution.snac.ArmPlant.apply`).
    Outputs in the shoulder frame: ẽ = R_z(θ1)ᵀ e/‖e‖, λ̃ = R_z(θ1)ᵀ λ_t/‖e‖; out_cost[i] the run's
    cost Σ_k e(k)ᵀQe(k) + ΔθᵀRΔθ over the joint steps the clamp left free.  W̄ stays in the shoulder
    frame: λ_a = R_z W̄_s R_zᵀ e is two turns of a vector; the base-frame matrix is formed only for the
    picked transitions' stiffness.  Nothing is allocated per step.
    """
    m, n = Q.shape[0], r_inv.shape[0]
    dims = head.shape[0] - 1
    firing = 1 << dims
    joints = chain.shape[0] - 1
    for i in numba.prange(q0.shape[0]):
        q, q1 = q0[i, :joints].copy(), np.empty(joints)
        T, J = np.empty((4, 4)), np.empty((6, joints))
        T1, J1 = np.empty((4, 4)), np.empty((6, joints))
        Rw = np.empty((3, 3))
        e, e1 = np.empty(m), np.empty(m)
        W, W1, Wb = np.empty((m, m)), np.empty((m, m)), np.empty((m, m))
        rules, mu = np.empty(firing, np.int64), np.empty(firing)
        rules1, mu1 = np.empty(firing, np.int64), np.empty(firing)
        lam_a, lam_d, lam_t, turned, u = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(n)
        free = np.empty(n)
        gram, stiff, jr = np.empty((m, m)), np.empty((m, m)), np.empty((m, n))
        _observe(q, chain, goal_x[i], goal_R[i], m, T, J, e, Rw)
        _shoulder_weights(q, head, dims, weights, m, rules, mu, W)
        c1, s1 = math.cos(q[0]), math.sin(q[0])
        cost = 0.0
        for k in range(steps):
            jac = J[:m, :n]
            _costate(W, c1, s1, e, turned, lam_a)
            _matvec(jac, lam_a, u, True)
            peak = 0.0
            for j in range(n):
                u[j] *= r_inv[j]
                peak = max(peak, abs(u[j]))
            scale = min(1.0, max_step / max(peak, 1e-300))
            for j in range(joints):
                q1[j] = q[j]
            for j in range(n):  # free[j]: the scale a joint moves by (0 where the clamp holds it)
                q1[j] = min(max(q[j] + u[j] * scale, lower[j]), upper[j])
                free[j] = scale if q1[j] == q[j] + u[j] * scale else 0.0
            for r in range(m):
                for c in range(m):
                    cost += e[r] * Q[r, c] * e[c]
            for j in range(n):
                cost += (u[j] * free[j]) ** 2 / r_inv[j]
            _observe(q1, chain, goal_x[i], goal_R[i], m, T1, J1, e1, Rw)
            _shoulder_weights(q1, head, dims, weights, m, rules1, mu1, W1)
            c1n, s1n = math.cos(q1[0]), math.sin(q1[0])
            row = slots[k, i]
            if row >= 0:
                norm = math.sqrt(np.sum(e * e))
                out_ok[row] = norm > 1e-12
                if norm > 1e-12:
                    _costate(W1, c1n, s1n, e1, turned, lam_d)   # λ_d − λ_a = Q e(k+1) + W̄(k+1) e(k+1) − λ_a
                    for r in range(m):
                        acc = 0.0
                        for c in range(m):
                            acc += Q[r, c] * e1[c]
                        lam_d[r] += acc - lam_a[r]
                        for j in range(n):
                            jr[r, j] = jac[r, j] * r_inv[j] * free[j]
                    _mul(jr, jac, gram, True)
                    _base_matrix(W, c1, s1, Wb)
                    for r in range(m):
                        for c in range(m):
                            acc = 1.0 if r == c else 0.0
                            for k2 in range(m):
                                acc += (Q[r, k2] + Wb[r, k2]) * gram[k2, c]
                            stiff[r, c] = acc
                    _solve_small(stiff, lam_d)
                    for r in range(m):
                        lam_t[r] = (lam_a[r] + lam_d[r]) / norm
                        turned[r] = e[r] / norm
                    _turn(c1, s1, turned, out_e[row], -1.0)
                    _turn(c1, s1, lam_t, out_lam[row], -1.0)
                    out_rules[row] = rules
                    out_mu[row] = mu
            q, q1 = q1, q
            c1, s1 = c1n, s1n
            T, T1, J, J1, e, e1, W, W1 = T1, T, J1, J, e1, e, W1, W
            rules, rules1, mu, mu1 = rules1, rules, mu1, mu
        out_cost[i] = cost
