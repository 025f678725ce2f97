"""Compiled single-step kernels shared by every resolver (numba, nopython).

At a few microseconds per step the cost of a resolver is numpy's per-call
overhead, not arithmetic, so the one-configuration path of each resolver is
compiled: the same position chain (`rigmodel.kinematics._position_chain`, compiled
from its own source), the same step cap and joint-limit clamp, and each
method's own algebra.  Every resolver gets the same treatment, so comparisons
between them stay like for like.

Arguments are packed so that a call costs little to dispatch: `arm` is
`pack_arm(PowerCube, max_step)` = [d_1..d_7, lower_1..7, upper_1..7, max_step].
Each kernel returns (dq (7,), n_violations): n_violations counts the joints whose
commanded position q + dq lay past a limit before it was clamped, or is −1 (and dq
zero) when q, e or the method's step is not finite.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from rigmodel.kinematics import _position_chain

_chain = numba.njit(cache=True)(_position_chain)

#: ρ², ρ = 1 m/rad: how a rotation error weighs against a position error in the backtracking
#: test — the metric of the critic's guard (eᵀv > 0 on [Δx; Δφ]), so that a step the guard lets
#: through is a descent direction of the test too and halving it always ends in a decrease.
ROTATION_SCALE2 = 1.0


def pack_arm(arm, max_step: float) -> np.ndarray:
    """[d (7), lower (7), upper (7), max_step] for the kernels."""
    return np.concatenate([arm.d, arm.limits.lower, arm.limits.upper, [float(max_step)]])


@numba.njit(cache=True)
def _kinematics(q, arm):
    d = (arm[0], arm[1], arm[2], arm[3], arm[4], arm[5], arm[6])
    return _chain(np.cos(q), np.sin(q), d)


@numba.njit(cache=True)
def _task_jacobian(jt, axes, m):
    """The task Jacobian: J_v (3×6) for the positioning task, [J_v 0; J_ω] (6×7) for the pose task."""
    if m == 3:
        out = np.empty((3, 6))
        for i in range(6):
            out[0, i] = jt[0][i]
            out[1, i] = jt[1][i]
            out[2, i] = jt[2][i]
        return out
    out = np.zeros((6, 7))
    for i in range(6):
        out[0, i] = jt[0][i]
        out[1, i] = jt[1][i]
        out[2, i] = jt[2][i]
    for i in range(7):
        out[3, i] = axes[i][0]
        out[4, i] = axes[i][1]
        out[5, i] = axes[i][2]
    return out


def task_dimension(e) -> int:
    """3 for a position step (3-D, or 4-D with a tool roll), 6 for a pose step [Δx; Δφ]."""
    return 6 if len(e) == 6 else 3


@numba.njit(cache=True)
def _finish(q, dqn, xt, axes, e, arm):
    """Tool roll, step cap, limit clamp and backtracking: the tail every resolver shares.

    dqn holds Δθ1..6 (positioning task) or Δθ1..7 (pose task).  With a 4-D step
    e = [Δx, Δy, Δz, Δφ_z], the wrist roll makes the tool roll Δφ_z:
    Δθ7 = Δφ_z − Σ_i (z_6 · z_{i−1}) Δθ_i (undoing what θ1..6 roll the tool).
    Then the step is scaled so that max|Δθ_i| ≤ max_step, and q + Δθ clamped.
    Last, the step is halved (up to 12 times, then dropped) until the flange
    really ends closer to the goal position x + e_xyz than it starts:
    ‖x + e_xyz − x(q + Δθ)‖ ≤ ‖e_xyz‖, so a step never makes the position error grow.
    For a pose step the rotation joins the test to first order, with a length scale
    ρ = 1 m/rad (`ROTATION_SCALE2`): ‖x + e_xyz − x(q + Δθ)‖² + ρ²‖e_φ − J_ω Δθ‖² ≤ ‖e_xyz‖² + ρ²‖e_φ‖².
    """
    dq = np.zeros(7)
    finite = True
    for i in range(7):
        finite = finite and math.isfinite(q[i])
    for i in range(e.shape[0]):
        finite = finite and math.isfinite(e[i])
    for i in range(dqn.shape[0]):
        finite = finite and math.isfinite(dqn[i])
        dq[i] = dqn[i]
    if not finite:
        dq[:] = 0.0
        return dq, -1
    if e.shape[0] == 4:
        z6 = axes[6]
        roll = 0.0
        for i in range(6):
            zi = axes[i]
            roll += (z6[0] * zi[0] + z6[1] * zi[1] + z6[2] * zi[2]) * dq[i]
        dq[6] = e[3] - roll
    max_step = arm[21]
    peak = 0.0
    for i in range(7):
        peak = max(peak, abs(dq[i]))
    if peak > max_step:
        scale = max_step / peak
        for i in range(7):
            dq[i] *= scale
    violations = 0
    for i in range(7):
        target = q[i] + dq[i]
        lower, upper = arm[7 + i], arm[14 + i]
        if target < lower:
            violations += 1
            dq[i] = lower - q[i]
        elif target > upper:
            violations += 1
            dq[i] = upper - q[i]
    start = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    turn = np.zeros(3)
    if e.shape[0] == 6:
        for r in range(3):
            start += ROTATION_SCALE2 * e[3 + r] * e[3 + r]
            for i in range(7):
                turn[r] += axes[i][r] * dq[i]
    trial = np.empty(7)
    for _ in range(13):
        for i in range(7):
            trial[i] = q[i] + dq[i]
        xn, _, _ = _kinematics(trial, arm)
        d0, d1, d2 = xt[0] + e[0] - xn[0], xt[1] + e[1] - xn[1], xt[2] + e[2] - xn[2]
        left = d0 * d0 + d1 * d1 + d2 * d2
        if e.shape[0] == 6:
            for r in range(3):
                left += ROTATION_SCALE2 * (e[3 + r] - turn[r]) ** 2
                turn[r] *= 0.5
        if left <= start:
            return dq, violations
        for i in range(7):
            dq[i] *= 0.5
    dq[:] = 0.0
    return dq, violations


@numba.njit(cache=True, fastmath=True)
def critic_step(q, e, arm, params):
    """Δθ = R⁻¹ Jᵀ λ̂, λ̂ = Σ_i μ̄_i(x) W_i e (paper eqs. 12–13); no inverse.

    μ̄ is the normalised product of per-axis Gaussians, which factorises:
    μ̄_abc = ḡx_a ḡy_b ḡz_c.  On each axis the centres are evenly spaced,
    c_k = c_0 + k s, so g_k ∝ A^k C_k with A = exp((x − c_0) s/σ²) and
    C_k = exp(−k² s²/(2σ²)): one exponential per axis.  x is clipped to the
    fuzzified region grown by one spacing, so nothing overflows.  The rules are
    mixed first, W̄ = Σ_i μ̄_i W_i, then λ̂ = W̄ e.
    `params` (see `vservo.critic.FuzzyCritic.kernel_params`): rows 0–2, one per
    axis, [Z_j, c_0, s/σ², clip_lo, clip_hi, C_0, …]; row 3 [guard, limit margin, m,
    1/r_1, …, 1/r_n]; row 4 + (m·i + k) holds the entries W_r[i, k] of every rule r
    (so each mixed entry is one contiguous dot product), m = 3
    (position task, J = J_v, n = 6 joints) or m = 6 (pose task, J = [J_v; J_ω], n = 7).
    With a limit margin > 0, R grows for joints nearing a limit (`_limit_weighting`).
    With guard ≠ 0 the step is shortened to the first-order optimum along itself,
    α = min(1, eᵀv/‖v‖²) with v = J Δθ, and replaced by the Jacobian-transpose
    direction R⁻¹Jᵀe if it points away from e (eᵀv ≤ 0).
    """
    xt, jt, axes = _kinematics(q, arm)
    m = int(params[3, 2])
    mm = m * m
    jac = _task_jacobian(jt, axes, m)
    n = jac.shape[1]
    zx, zy, zz = int(params[0, 0]), int(params[1, 0]), int(params[2, 0])
    n_rules = zx * zy * zz
    scratch = np.empty(zx + zy + zz + n_rules + mm + m + n)
    gx, gy, gz = scratch[:zx], scratch[zx:zx + zy], scratch[zx + zy:zx + zy + zz]
    mu = scratch[zx + zy + zz:zx + zy + zz + n_rules]
    mixed = scratch[zx + zy + zz + n_rules:zx + zy + zz + n_rules + mm]
    lam = scratch[zx + zy + zz + n_rules + mm:zx + zy + zz + n_rules + mm + m]
    dq = scratch[zx + zy + zz + n_rules + mm + m:]
    _axis_memberships(xt[0], params[0], gx)
    _axis_memberships(xt[1], params[1], gy)
    _axis_memberships(xt[2], params[2], gz)
    r = 0
    for a in range(zx):
        for b in range(zy):
            gab = gx[a] * gy[b]
            for c in range(zz):
                mu[r] = gab * gz[c]
                r += 1
    for k in range(mm):
        row = params[4 + k]
        acc = 0.0
        for r in range(n_rules):
            acc += row[r] * mu[r]
        mixed[k] = acc
    for i in range(m):
        acc = 0.0
        for k in range(m):
            acc += mixed[m * i + k] * e[k]
        lam[i] = acc
    r_inv = params[3, 3:3 + n]
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += jac[k, i] * lam[k]
        dq[i] = r_inv[i] * acc
    margin = params[3, 1]
    if margin > 0.0:
        _limit_weighting(q, dq, arm, margin)
    if params[3, 0] != 0.0:
        _guard(dq, jac, e, r_inv)
        if margin > 0.0:  # the guard may have fallen back to Jᵀe
            _limit_weighting(q, dq, arm, margin)
    return _finish(q, dq, xt, axes, e, arm)


@numba.njit(cache=True, fastmath=True)
def _axis_memberships(x, row, out):
    """Normalised memberships ḡ_k of one axis into out (see `critic_step`)."""
    xj = min(max(x, row[3]), row[4])
    step = math.exp((xj - row[1]) * row[2])
    power, total = 1.0, 0.0
    for k in range(out.shape[0]):
        v = power * row[5 + k]
        out[k] = v
        total += v
        power *= step
    for k in range(out.shape[0]):
        out[k] /= total


@numba.njit(cache=True)
def _limit_weighting(q, dq, arm, margin):
    """Joint-limit-aware R, in place: r_i ← r_i · max(1, (margin + |Δθ_i|) / d_i) for a
    joint moving toward a limit d_i away, so that |Δθ_i| < d_i always: no joint is
    asked to cover more than its remaining range (one at its limit stays there)."""
    for i in range(dq.shape[0]):
        if dq[i] > 0.0:
            d = arm[14 + i] - q[i]
        else:
            d = q[i] - arm[7 + i]
        reach = margin + abs(dq[i])
        if d <= 0.0:
            dq[i] = 0.0
        elif d < reach:
            dq[i] *= d / reach


@numba.njit(cache=True)
def _guard(dq, jac, e, r_inv):
    """Shorten dq in place to α = min(1, eᵀv/‖v‖²), v = J dq; R⁻¹Jᵀe direction if eᵀv ≤ 0."""
    m, n = jac.shape
    for attempt in range(2):
        ev = 0.0
        vv = 0.0
        for r in range(m):
            v = 0.0
            for i in range(n):
                v += jac[r, i] * dq[i]
            ev += e[r] * v
            vv += v * v
        if ev > 0.0:
            if ev < vv:
                alpha = ev / vv
                for i in range(n):
                    dq[i] *= alpha
            return
        if attempt == 0:
            for i in range(n):
                acc = 0.0
                for r in range(m):
                    acc += jac[r, i] * e[r]
                dq[i] = r_inv[i] * acc


@numba.njit(cache=True)
def pinv_step(q, e, arm):
    """Δθ = J⁺ e with the Moore–Penrose pseudo-inverse (SVD)."""
    xt, jt, axes = _kinematics(q, arm)
    m = 6 if e.shape[0] == 6 else 3
    dq = np.linalg.pinv(_task_jacobian(jt, axes, m)) @ e[:m]
    return _finish(q, dq, xt, axes, e, arm)


@numba.njit(cache=True)
def dls_step(q, e, arm, damping2):
    """Δθ = Jᵀ (J Jᵀ + δ² I)⁻¹ e, damped least squares (solved, not inverted)."""
    xt, jt, axes = _kinematics(q, arm)
    m = 6 if e.shape[0] == 6 else 3
    jac = _task_jacobian(jt, axes, m)
    a = jac @ jac.T
    for i in range(m):
        a[i, i] += damping2
    dq = jac.T @ np.linalg.solve(a, e[:m].copy())
    return _finish(q, dq, xt, axes, e, arm)


@numba.njit(cache=True)
def finish_step(q, dqn, e, arm):
    """The shared tail for a Δθ computed outside (the LQR reference)."""
    xt, jt, axes = _kinematics(q, arm)
    return _finish(q, dqn, xt, axes, e, arm)


@numba.njit(cache=True)
def task_jacobian(q, arm, m):
    """The task Jacobian at q (3×6 or 6×7), compiled (for the LQR reference)."""
    xt, jt, axes = _kinematics(q, arm)
    return _task_jacobian(jt, axes, m)
