"""Compiled single-step kernels shared by every resolver (numba, nopython).

At a few microseconds per step the cost of a resolver is numpy's per-call
overhead, not arithmetic, so the one-configuration path of each resolver is
compiled: the same position chain (`vservo.kinematics._position_chain`, compiled
from its own source), the same step cap and joint-limit clamp, and each
method's own algebra.  Every resolver gets the same treatment, so comparisons
between them stay like for like.

Arguments are packed so that a call costs little to dispatch: `arm` is
`pack_arm(PowerCube, max_step)` = [d_1..d_7, lower_1..7, upper_1..7, max_step].
Each kernel returns (dq (7,), n_violations): n_violations counts the joints whose
commanded position q + dq lay past a limit before it was clamped.
"""
from __future__ import annotations

import math

import numba
import numpy as np

from vservo.kinematics import _position_chain

_chain = numba.njit(cache=True)(_position_chain)


def pack_arm(arm, max_step: float) -> np.ndarray:
    """[d (7), lower (7), upper (7), max_step] for the kernels."""
    return np.concatenate([arm.d, arm.limits.lower, arm.limits.upper, [float(max_step)]])


@numba.njit(cache=True)
def _kinematics(q, arm):
    d = (arm[0], arm[1], arm[2], arm[3], arm[4], arm[5], arm[6])
    return _chain(np.cos(q), np.sin(q), d)


@numba.njit(cache=True)
def _rows(jac):
    out = np.empty((3, 6))
    for i in range(6):
        out[0, i] = jac[0][i]
        out[1, i] = jac[1][i]
        out[2, i] = jac[2][i]
    return out


@numba.njit(cache=True)
def _finish(q, dq6, xt, axes, e, arm):
    """Tool roll, step cap, limit clamp and backtracking: the tail every resolver shares.

    With a 4-D step e = [Δx, Δy, Δz, Δφ_z], the wrist roll makes the tool roll
    Δφ_z: Δθ7 = Δφ_z − Σ_i (z_6 · z_{i−1}) Δθ_i (undoing what θ1..6 roll the tool).
    Then the step is scaled so that max|Δθ_i| ≤ max_step, and q + Δθ clamped.
    Last, the step is halved (up to 12 times, then dropped) until the flange
    really ends closer to the goal x + e than it starts: ‖x + e − x(q + Δθ)‖ ≤ ‖e‖,
    so a step never makes the position error grow, whatever the posture.
    """
    dq = np.zeros(7)
    for i in range(6):
        dq[i] = dq6[i]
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
    trial = np.empty(7)
    for _ in range(13):
        for i in range(7):
            trial[i] = q[i] + dq[i]
        xn, _, _ = _kinematics(trial, arm)
        d0, d1, d2 = xt[0] + e[0] - xn[0], xt[1] + e[1] - xn[1], xt[2] + e[2] - xn[2]
        if d0 * d0 + d1 * d1 + d2 * d2 <= start:
            return dq, violations
        for i in range(7):
            dq[i] *= 0.5
    dq[:] = 0.0
    return dq, violations


@numba.njit(cache=True)
def critic_step(q, e, arm, fuzzy, weights_t):
    """Δθ = R⁻¹ Jᵀ λ̂, λ̂ = Σ_i μ̄_i(x) W_i e (paper eqs. 12–13); no inverse.

    μ̄ is the normalised product of per-axis Gaussians, which factorises:
    μ̄_abc = ḡx_a ḡy_b ḡz_c.  On each axis the centres are evenly spaced,
    c_k = c_0 + k s, so g_k ∝ A^k C_k with A = exp((x − c_0) s/σ²) and
    C_k = exp(−k² s²/(2σ²)): one exponential per axis.  x is clipped to the
    fuzzified region grown by one spacing, so nothing overflows.
    `fuzzy` (see `vservo.critic.FuzzyCritic.kernel_params`): rows 0–2, one per
    axis, [Z_j, c_0, s/σ², clip_lo, clip_hi, C_0, …]; row 3 [guard, 1/r_1, …, 1/r_6,
    limit margin].  With a margin > 0, R grows for joints nearing a limit
    (`_limit_weighting`) before the guard.
    `weights_t` (9, Z_x Z_y Z_z): the rule matrices W_i, flattened and transposed.
    With guard ≠ 0 the step is shortened to the first-order optimum along itself,
    α = min(1, eᵀv/‖v‖²) with v = J Δθ, and replaced by the Jacobian-transpose
    direction R⁻¹Jᵀe if it points away from e (eᵀv ≤ 0).
    """
    xt, jt, axes = _kinematics(q, arm)
    n_rules = weights_t.shape[1]
    g = np.empty((3, fuzzy.shape[1]))
    for j in range(3):
        xj = min(max(xt[j], fuzzy[j, 3]), fuzzy[j, 4])
        step = math.exp((xj - fuzzy[j, 1]) * fuzzy[j, 2])
        power, total = 1.0, 0.0
        for k in range(int(fuzzy[j, 0])):
            v = power * fuzzy[j, 5 + k]
            g[j, k] = v
            total += v
            power *= step
        for k in range(int(fuzzy[j, 0])):
            g[j, k] /= total
    mu = np.empty(n_rules)
    r = 0
    for a in range(int(fuzzy[0, 0])):
        for b in range(int(fuzzy[1, 0])):
            gab = g[0, a] * g[1, b]
            for c in range(int(fuzzy[2, 0])):
                mu[r] = gab * g[2, c]
                r += 1
    lam0 = lam1 = lam2 = 0.0
    for k in range(3):
        w0 = w1 = w2 = 0.0
        row0, row1, row2 = weights_t[k], weights_t[3 + k], weights_t[6 + k]
        for r in range(n_rules):
            m = mu[r]
            w0 += row0[r] * m
            w1 += row1[r] * m
            w2 += row2[r] * m
        lam0 += w0 * e[k]
        lam1 += w1 * e[k]
        lam2 += w2 * e[k]
    r_inv = fuzzy[3, 1:7]
    dq6 = np.empty(6)
    for i in range(6):
        dq6[i] = r_inv[i] * (jt[0][i] * lam0 + jt[1][i] * lam1 + jt[2][i] * lam2)
    if fuzzy[3, 7] > 0.0:
        _limit_weighting(q, dq6, arm, fuzzy[3, 7])
    if fuzzy[3, 0] != 0.0:
        _guard(dq6, jt, e, r_inv)
        if fuzzy[3, 7] > 0.0:  # the guard may have fallen back to Jᵀe
            _limit_weighting(q, dq6, arm, fuzzy[3, 7])
    return _finish(q, dq6, xt, axes, e, arm)


@numba.njit(cache=True)
def _limit_weighting(q, dq6, arm, margin):
    """Joint-limit-aware R, in place: r_i ← r_i · max(1, (margin + |Δθ_i|) / d_i) for a
    joint moving toward a limit d_i away, so that |Δθ_i| < d_i always: no joint is
    asked to cover more than its remaining range (one at its limit stays there)."""
    for i in range(6):
        if dq6[i] > 0.0:
            d = arm[14 + i] - q[i]
        else:
            d = q[i] - arm[7 + i]
        reach = margin + abs(dq6[i])
        if d <= 0.0:
            dq6[i] = 0.0
        elif d < reach:
            dq6[i] *= d / reach


@numba.njit(cache=True)
def _guard(dq6, jt, e, r_inv):
    """Shorten dq6 in place to α = min(1, eᵀv/‖v‖²), v = J dq6; Jᵀe direction if eᵀv ≤ 0."""
    for attempt in range(2):
        ev = 0.0
        vv = 0.0
        for r in range(3):
            v = 0.0
            for i in range(6):
                v += jt[r][i] * dq6[i]
            ev += e[r] * v
            vv += v * v
        if ev > 0.0:
            if ev < vv:
                alpha = ev / vv
                for i in range(6):
                    dq6[i] *= alpha
            return
        if attempt == 0:
            for i in range(6):
                dq6[i] = r_inv[i] * (jt[0][i] * e[0] + jt[1][i] * e[1] + jt[2][i] * e[2])


@numba.njit(cache=True)
def pinv_step(q, e, arm):
    """Δθ = J⁺ e with the Moore–Penrose pseudo-inverse (SVD)."""
    xt, jt, axes = _kinematics(q, arm)
    dq6 = np.linalg.pinv(_rows(jt)) @ e[:3]
    return _finish(q, dq6, xt, axes, e, arm)


@numba.njit(cache=True)
def dls_step(q, e, arm, damping2):
    """Δθ = Jᵀ (J Jᵀ + δ² I)⁻¹ e, damped least squares (solved, not inverted)."""
    xt, jt, axes = _kinematics(q, arm)
    jac = _rows(jt)
    a = jac @ jac.T
    for i in range(3):
        a[i, i] += damping2
    dq6 = jac.T @ np.linalg.solve(a, e[:3].copy())
    return _finish(q, dq6, xt, axes, e, arm)


@numba.njit(cache=True)
def finish_step(q, dq6, e, arm):
    """The shared tail for a Δθ1..6 computed outside (the LQR reference)."""
    xt, jt, axes = _kinematics(q, arm)
    return _finish(q, dq6, xt, axes, e, arm)
