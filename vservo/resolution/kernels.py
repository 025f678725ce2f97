"""Compiled single-step kernels shared by every resolver (numba, nopython).

At a few microseconds per step the cost of a resolver is numpy's per-call
overhead, not arithmetic, so the one-configuration path of each resolver is
compiled: the same chain of the arm model (`rigmodel.chain.chain_pose_row`, one code path
for every arm), the same step cap and joint-limit clamp, and each method's own algebra.
Every resolver gets the same treatment, so comparisons
between them stay like for like.

Arguments are packed so that a call costs little to dispatch: `arm` is `pack_arm(model, max_step)` =
[n, p, max_step, lower_1..n, upper_1..n, chain (n + 1, 3, 4), position chain (p + 1, 3, 4)] (row-major) for a
model of n joints whose first p are the positioning task's (`rigmodel.arm.ArmModel.position_joints`: the
3×p task J_v; p = n − 1 when the last joint only rolls the tool, as the PowerCube's θ7).  `chain` is the
model's (`ArmModel.chain`); the position chain is its first p joints with the fixed rest folded in at
θ_{p+1..n} = 0, which puts the tip at the same point whatever those angles (they do not move it): the
backtracking's position tests walk it.  The pose task uses [J_v; J_ω] (6×n).
Each kernel returns (dq (n,), k): k ≥ 0 counts the joints whose commanded position
q + dq lay past a limit before it was clamped; n < 0 (dq zero) refuses the input:
`NON_FINITE_INPUT` (q or e holds NaN/±inf), `OUTSIDE_LIMITS` (a joint of q lies more than
`POSTURE_TOLERANCE` past a limit) or `NON_FINITE_STEP` (the method's Δθ is not finite).

Safety: every check runs in code compiled *without* fastmath.  LLVM's fast-math flags
`nnan`/`ninf` let it assume that no value is NaN or infinite, which deletes `isfinite`
tests — in the function itself and in any check inlined into it or fed by its values —
so the top-level kernels and the shared tail are compiled exactly (IEEE), and only the
critic's pure-arithmetic loops get `FAST`: reassociation and contraction (vectorised
sums, FMA), never nnan/ninf.  Errors use numpy's model (a division by zero gives inf,
caught by the final finiteness test) rather than raising ZeroDivisionError.
A Cartesian step longer than `MAX_STEP_NORM` is scaled down to it (only its direction
means anything past the arm's reach), and the command q + dq always lies within the
limits exactly: the clamp is corrected by ulps where q + (limit − q) rounds past the limit.
"""
from __future__ import annotations

import logging
import math

import numba
import numpy as np

from rigmodel.chain import chain_pose_row
from rigmodel.kinematics import _JIT as _EXACT
from vservo.resolution.arms import as_arm
from vservo.resolution.null_space import (
    cap_null_motion,
    exact_null_step,
    objective_direction,
    pinv_solve,
    projected_null_step,
)

logger = logging.getLogger(__name__)

#: Fast-math flags of the critic's arithmetic loops: no nnan/ninf (the checks must stay).
FAST = {"reassoc", "contract", "nsz", "arcp"}
_ARITHMETIC = {"cache": True, "error_model": "numpy", "fastmath": FAST}

NON_FINITE_INPUT, NON_FINITE_STEP, OUTSIDE_LIMITS = -1, -2, -3
#: rad: how far past a limit a posture may read (encoder overshoot) and still be served; the
#: command then brings that joint back to its limit.
POSTURE_TOLERANCE = 0.05
#: Norm of the longest Cartesian step taken as it is ([m] and [rad] alike); longer ones are scaled to it.
MAX_STEP_NORM = 10.0

#: ρ², ρ = 1 m/rad: how a rotation error weighs against a position error in the backtracking
#: test — the metric of the critic's guard (eᵀv > 0 on [Δx; Δφ]), so that a step the guard lets
#: through is a descent direction of the test too and halving it always ends in a decrease.
ROTATION_SCALE2 = 1.0


_announced: set = set()


def announce_compile(*kernels) -> None:
    """Log, once per kernel and process and before its first call, that it is being compiled
    when numba's on-disk cache does not hold it for this source (the ~15 s of a first run)."""
    fresh = [k for k in kernels if k not in _announced]
    if not fresh:
        return
    _announced.update(fresh)
    try:  # numba internals: an empty index means no compiled code for the current source
        missing = [k.__name__ for k in fresh if not k.overloads and not k._cache._cache_file._load_index()]
    except (AttributeError, OSError):
        missing = [k.__name__ for k in fresh if not k.overloads]
    if missing:
        logger.warning("compiling the resolver kernel%s %s with numba: about 15 s, once (cached afterwards)",
                       "s" if len(missing) > 1 else "", ", ".join(missing))


def pack_arm(arm, max_step: float) -> np.ndarray:
    """[n, p, max_step, lower (n), upper (n), chain (n + 1, 3, 4), position chain (p + 1, 3, 4)] of an
    `ArmModel` (module doc; `vservo.resolution.arms.as_arm` for None or the former PowerCube class)."""
    arm = as_arm(arm)
    p = len(arm.position_joints)
    return np.concatenate([[arm.n, p, float(max_step)], arm.limits.lower, arm.limits.upper, arm.chain.ravel(),
                           position_chain(arm.chain, p).ravel()])


def position_chain(chain: np.ndarray, p: int) -> np.ndarray:
    """The first p joints of a chain (n + 1, 3, 4), C_p′ = C_p · C_{p+1} ⋯ C_n (the joints past p at 0)."""
    rows = np.array([0.0, 0.0, 0.0, 1.0])
    tail = np.eye(4)
    for c in chain[:p:-1]:
        tail = np.vstack([c, rows]) @ tail
    out = chain[:p + 1].copy()
    out[p] = (np.vstack([chain[p], rows]) @ tail)[:3]
    return out


@numba.njit(**_EXACT)
def _chain(arm, whole):
    """The model's chain (n + 1, 3, 4) if `whole`, else the position chain (p + 1, 3, 4): views into the
    packed arm."""
    n, p = int(arm[0]), int(arm[1])
    start = 3 + 2 * n
    if whole:
        return arm[start:start + 12 * (n + 1)].reshape((n + 1, 3, 4))
    start += 12 * (n + 1)
    return arm[start:start + 12 * (p + 1)].reshape((p + 1, 3, 4))


@numba.njit(**_EXACT)
def _kinematics(q, arm, whole):
    """(T, J, position) at q from one pass of a chain: the tip pose (4×4; its rotation only if `whole`),
    [J_v; J_ω], 6×n of the whole chain (every joint's axis) or 6×p of the position chain (what a 3-D step
    needs), and the position chain (`_chain`, for the backtracking's tests)."""
    position = _chain(arm, False)
    chain = _chain(arm, True) if whole else position
    T, J = np.empty((4, 4)), np.empty((6, chain.shape[0] - 1))
    chain_pose_row(q, chain, T, J)
    return T, J, position


@numba.njit(**_EXACT)
def _task_jacobian(J, arm, m):
    """The task Jacobian: J_v over the p position joints (3×p, a copy) for the positioning task,
    [J_v; J_ω] (6×n, J itself) for the pose task."""
    if m != 3:
        return J
    p = int(arm[1])
    out = np.empty((3, p))
    for i in range(p):
        out[0, i] = J[0, i]
        out[1, i] = J[1, i]
        out[2, i] = J[2, i]
    return out


def task_dimension(e) -> int:
    """3 for a position step (3-D, or 4-D with a tool roll), 6 for a pose step [Δx; Δφ]."""
    return 6 if len(e) == 6 else 3


@numba.njit(**_EXACT)
def admit(q, e, arm):
    """(0, e′) for a usable posture and step, e′ a fresh copy of e scaled down to `MAX_STEP_NORM`
    if longer; else (NON_FINITE_INPUT or OUTSIDE_LIMITS, e′).  Compiled exactly: the input check."""
    n, joints = e.shape[0], int(arm[0])
    out = np.empty(n)
    for i in range(joints):
        if not math.isfinite(q[i]):
            return NON_FINITE_INPUT, out
        if q[i] < arm[3 + i] - POSTURE_TOLERANCE or q[i] > arm[3 + joints + i] + POSTURE_TOLERANCE:
            return OUTSIDE_LIMITS, out
    peak = 0.0
    for i in range(n):
        if not math.isfinite(e[i]):
            return NON_FINITE_INPUT, out
        peak = max(peak, abs(e[i]))
    scale = 1.0
    if peak * math.sqrt(n) > MAX_STEP_NORM:
        acc = 0.0
        for i in range(n):
            acc += (e[i] / peak) ** 2
        norm = peak * math.sqrt(acc)  # no overflow, whatever the entries
        if norm > MAX_STEP_NORM:
            scale = MAX_STEP_NORM / norm
    for i in range(n):
        out[i] = e[i] * scale
    return 0, out


@numba.njit(**_EXACT)
def _into_limits(q, dq, arm):
    """dq_i ← the step that puts q_i + dq_i on the limit it passes, exactly in floating point
    (fl(q + fl(limit − q)) may round past the limit: corrected by ulps)."""
    n = dq.shape[0]
    for i in range(n):
        lower, upper = arm[3 + i], arm[3 + n + i]
        if q[i] + dq[i] < lower:
            dq[i] = lower - q[i]
            while q[i] + dq[i] < lower:
                dq[i] = np.nextafter(dq[i], np.inf)
        elif q[i] + dq[i] > upper:
            dq[i] = upper - q[i]
            while q[i] + dq[i] > upper:
                dq[i] = np.nextafter(dq[i], -np.inf)


@numba.njit(**_EXACT)
def _finish(q, dqn, T, J, position, e, arm):
    """Tool roll, step cap, limit clamp and backtracking: the tail every resolver shares.

    q and e have passed `admit`; T, J and the position chain are `_kinematics`' at q (J of every joint
    unless e is a 3-D step).
    dqn holds Δθ of the p position joints (positioning task) or of all n (pose task); a non-finite
    one is refused (NON_FINITE_STEP).  With a 4-D step e = [Δx, Δy, Δz, Δφ_z] (an arm whose last
    joint n rolls the tool: p = n − 1), that joint makes the tool roll Δφ_z:
    Δθ_n = Δφ_z − Σ_{i<n} (z_n · z_i) Δθ_i (undoing what the others roll the tool; z_i = J_ω column i).
    Then the step is scaled so that max|Δθ_i| ≤ max_step, and q + Δθ clamped.
    Last, the step is halved (up to 12 times, then dropped) until the tip
    really ends closer to the goal position x + e_xyz than it starts:
    ‖x + e_xyz − x(q + Δθ)‖ ≤ ‖e_xyz‖, so a step never makes the position error grow.
    For a pose step the rotation joins the test to first order, with a length scale
    ρ = 1 m/rad (`ROTATION_SCALE2`): ‖x + e_xyz − x(q + Δθ)‖² + ρ²‖e_φ − J_ω Δθ‖² ≤ ‖e_xyz‖² + ρ²‖e_φ‖².
    Every returned step passes `_into_limits` (a joint read within the tolerance past its limit
    is brought back to it, even by a dropped step).
    """
    n = int(arm[0])
    dq, trial, Tn = np.zeros(n), np.empty(n), np.empty((4, 4))
    no_jacobian = J[:0, :0]  # the trials need the tip position only
    for i in range(dqn.shape[0]):
        if not math.isfinite(dqn[i]):
            return dq, NON_FINITE_STEP
        dq[i] = dqn[i]
    if e.shape[0] == 4:
        last = n - 1
        roll = 0.0
        for i in range(last):
            roll += (J[3, last] * J[3, i] + J[4, last] * J[4, i] + J[5, last] * J[5, i]) * dq[i]
        dq[last] = e[3] - roll
    max_step = arm[2]
    peak = 0.0
    for i in range(n):
        peak = max(peak, abs(dq[i]))
    if peak > max_step:
        scale = max_step / peak
        for i in range(n):
            dq[i] *= scale
    violations = 0
    for i in range(n):
        target = q[i] + dq[i]
        lower, upper = arm[3 + i], arm[3 + n + i]
        if target < lower:
            violations += 1
            dq[i] = lower - q[i]
        elif target > upper:
            violations += 1
            dq[i] = upper - q[i]
    start = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    t0 = t1 = t2 = 0.0  # J_ω Δθ, the first-order turn
    if e.shape[0] == 6:
        start += ROTATION_SCALE2 * (e[3] * e[3] + e[4] * e[4] + e[5] * e[5])
        for i in range(n):
            t0 += J[3, i] * dq[i]
            t1 += J[4, i] * dq[i]
            t2 += J[5, i] * dq[i]
    for _ in range(13):
        for i in range(n):
            trial[i] = q[i] + dq[i]
        chain_pose_row(trial, position, Tn, no_jacobian)
        d0, d1, d2 = T[0, 3] + e[0] - Tn[0, 3], T[1, 3] + e[1] - Tn[1, 3], T[2, 3] + e[2] - Tn[2, 3]
        left = d0 * d0 + d1 * d1 + d2 * d2
        if e.shape[0] == 6:
            left += ROTATION_SCALE2 * ((e[3] - t0) ** 2 + (e[4] - t1) ** 2 + (e[5] - t2) ** 2)
            t0, t1, t2 = 0.5 * t0, 0.5 * t1, 0.5 * t2
        if left <= start:
            _into_limits(q, dq, arm)
            return dq, violations
        for i in range(n):
            dq[i] *= 0.5
    dq[:] = 0.0
    _into_limits(q, dq, arm)
    return dq, violations


@numba.njit(**_EXACT)
def critic_step(q, e, arm, params):
    """`_critic_step` without a secondary objective (its body compiled without the term)."""
    return _critic_step(q, e, arm, params, None)


@numba.njit(**_EXACT)
def critic_secondary_step(q, e, arm, params, secondary):
    """`_critic_step` with the null-space objective `secondary`."""
    return _critic_step(q, e, arm, params, secondary)


@numba.njit(**_EXACT)
def _critic_step(q, e, arm, params, secondary):
    """Δθ = R⁻¹ Jᵀ λ̂, λ̂ = Σ_i μ̄_i(x) W_i e (paper eqs. 12–13); no inverse.

    μ̄ is the normalised product of per-axis Gaussians, which factorises:
    μ̄_abc = ḡx_a ḡy_b ḡz_c.  On each axis the centres are evenly spaced,
    c_k = c_0 + k s, so g_k ∝ A^k C_k with A = exp((x − c_0) s/σ²) and
    C_k = exp(−k² s²/(2σ²)): one exponential per axis.  x is clipped to the
    fuzzified region grown by one spacing, so nothing overflows.  The rules are
    mixed first, W̄ = Σ_i μ̄_i W_i, then λ̂ = W̄ e.  (`vservo.resolution.critic.FuzzyGrid` bounds the
    zones and width so that A^k C_k stays finite: Z(Z − 1)/w² ≤ `vservo.resolution.critic.MAX_MEMBERSHIP_EXPONENT`.)
    `params` (see `vservo.resolution.critic.FuzzyCritic.kernel_params`): rows 0–2, one per
    axis, [Z_j, c_0, s/σ², clip_lo, clip_hi, C_0, …]; row 3 [guard, limit margin, m,
    1/r_1, …, 1/r_n, sweeps, steered]; row 4 + (m·i + k) holds the entries W_r[i, k] of every rule r
    (so each mixed entry is one contiguous dot product), m = 3
    (position task, J = J_v on the p position joints) or m = 6 (pose task, J = [J_v; J_ω] on all n).
    With a limit margin > 0, R grows for joints nearing a limit (`_limit_weighting`).
    With guard ≠ 0 the step is shortened to the first-order optimum along itself,
    α = min(1, eᵀv/‖v‖²) with v = J Δθ, and replaced by the Jacobian-transpose
    direction R⁻¹Jᵀe if it points away from e (eᵀv ≤ 0).  Before that, the residual sweeps
    λ̂ ← λ̂ + W̄ (e − G λ̂), plain or steered (`_sweeps`), as `posture_critic_step` does.
    With `secondary` (`vservo.resolution.secondary.pack_secondary`; None: compiled without the term, the
    entry point `critic_step`), the critic's own null-space motion is added last (`_critic_null_step`).
    """
    code, e = admit(q, e, arm)
    if code != 0:
        return np.zeros(q.shape[0]), code
    T, J, position = _kinematics(q, arm, e.shape[0] != 3)
    m = int(params[3, 2])
    mm = m * m
    jac = _task_jacobian(J, arm, m)
    n = jac.shape[1]
    zx, zy, zz = int(params[0, 0]), int(params[1, 0]), int(params[2, 0])
    n_rules = zx * zy * zz
    scratch = np.empty(zx + zy + zz + n_rules + mm + 5 * m + 2 * n)
    gx, gy, gz = scratch[:zx], scratch[zx:zx + zy], scratch[zx + zy:zx + zy + zz]
    mu = scratch[zx + zy + zz:zx + zy + zz + n_rules]
    mixed = scratch[zx + zy + zz + n_rules:zx + zy + zz + n_rules + mm]
    lam = scratch[zx + zy + zz + n_rules + mm:zx + zy + zz + n_rules + mm + m]
    sweep = scratch[zx + zy + zz + n_rules + mm + m:zx + zy + zz + n_rules + mm + 5 * m + n]
    dq = scratch[zx + zy + zz + n_rules + mm + 5 * m + n:]
    total = (_axis_memberships(T[0, 3], params[0], gx) * _axis_memberships(T[1, 3], params[1], gy)
             * _axis_memberships(T[2, 3], params[2], gz))
    for a in range(zx):  # μ̄ = gx gy gz / (Σgx Σgy Σgz): normalised once
        gx[a] /= total
    r = 0
    for a in range(zx):
        for b in range(zy):
            gab = gx[a] * gy[b]
            for c in range(zz):
                mu[r] = gab * gz[c]
                r += 1
    _mix(params, mu, mixed)
    r_inv = params[3, 3:3 + n]
    for i in range(m):
        acc = 0.0
        for k in range(m):
            acc += mixed[m * i + k] * e[k]
        lam[i] = acc
    steered = params[3, 4 + n] != 0.0  # base-frame consequents: the sweeps without a turn
    r_inv = _sweeps(mixed, 1.0, 0.0, e, jac, r_inv, lam, q, arm, params[3, 1], int(params[3, 3 + n]), steered, sweep)
    _critic_direction(q, e, lam, jac, arm, r_inv, params[3, 1], params[3, 0] != 0.0, steered, dq)
    if secondary is not None:
        _critic_null_step(q, jac, J, arm, secondary, mixed, 1.0, 0.0, r_inv, dq, sweep, np.empty(0))
    return _finish(q, dq, T, J, position, e, arm)


@numba.njit(**_EXACT)
def _sweeps(mixed, c1, s1, e, jac, r_inv, lam, q, arm, margin, sweeps, steered, scratch):
    """`sweeps` residual sweeps on λ̂ in place, each the critic applied to the error its own step leaves by
    the plant model e(k+1) = e − J R⁻¹ Jᵀ λ̂; returns the R⁻¹ (n,) the step is to take.

    Plain (the PowerCube's shipped critics): λ̂ ← λ̂ + R_z W̄ R_zᵀ (e − G λ̂), G = J R⁻¹ Jᵀ (a one-step
    error I − G W̄ = ε becomes ε^(sweeps + 1)); R⁻¹ as given.
    Steered: R first grows for the joints that R⁻¹Jᵀλ̂ drives toward a limit (`_limit_factor`, step-relative),
    and every sweep models the plant with that R, so the other joints take up what a braked joint
    cannot do; each sweep moves along its correction c = R_z W̄ R_zᵀ (e − G λ̂) by the minimal-residual
    length α = rᵀv/‖v‖², v = G c, r = e − G λ̂ (none if rᵀv ≤ 0), so that a sweep never leaves a larger
    modelled error, even where the rules' W̄ is far from G⁻¹.  Returns the grown R⁻¹ (in scratch).
    scratch ≥ 4m + n."""
    m, n = jac.shape
    residual, rotated, correction = scratch[:m], scratch[m:2 * m], scratch[2 * m:3 * m]
    if not steered:
        for _ in range(sweeps):
            for r in range(m):
                residual[r] = e[r]
            _subtract_gram(jac, r_inv, lam, residual)
            _shoulder_costate(mixed, c1, s1, residual, rotated, correction)
            for r in range(m):
                lam[r] += correction[r]
        return r_inv
    modelled, braked = scratch[3 * m:4 * m], scratch[4 * m:4 * m + n]
    joints = int(arm[0])
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += jac[k, i] * lam[k]
        braked[i] = r_inv[i] * _limit_factor(q[i], r_inv[i] * acc, arm[3 + i], arm[3 + joints + i], margin, True)
    for _ in range(sweeps):
        for r in range(m):
            residual[r] = e[r]
            modelled[r] = 0.0
        _subtract_gram(jac, braked, lam, residual)
        _shoulder_costate(mixed, c1, s1, residual, rotated, correction)
        _subtract_gram(jac, braked, correction, modelled)  # −G c
        rv = 0.0
        vv = 0.0
        for r in range(m):
            rv -= residual[r] * modelled[r]
            vv += modelled[r] * modelled[r]
        if not rv > 0.0:
            break
        alpha = rv / vv
        for r in range(m):
            lam[r] += alpha * correction[r]
    return braked


@numba.njit(**_EXACT)
def _subtract_gram(jac, r_inv, x, out):
    """out ← out − J R⁻¹ Jᵀ x, joint by joint."""
    m, n = jac.shape
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += jac[k, i] * x[k]
        acc *= r_inv[i]
        for r in range(m):
            out[r] -= jac[r, i] * acc


@numba.njit(**_EXACT)
def _critic_direction(q, e, lam, jac, arm, r_inv, margin, guard, steered, dq):
    """Δθ = R⁻¹ Jᵀ λ̂ into dq, then the limit-aware R (step-relative if `steered`) and the guard."""
    m, n = jac.shape
    for i in range(n):
        acc = 0.0
        for k in range(m):
            acc += jac[k, i] * lam[k]
        dq[i] = r_inv[i] * acc
    if margin > 0.0:
        _limit_weighting(q, dq, arm, margin, steered)
    if guard:
        _guard(dq, jac, e, r_inv)
        if margin > 0.0:  # the guard may have fallen back to Jᵀe
            _limit_weighting(q, dq, arm, margin, steered)


@numba.njit(**_EXACT)
def _critic_null_step(q, jac, J, arm, secondary, mixed, c1, s1, r_inv, dq, scratch, vbar):
    """dq += N_c z, the critic's null-space motion: z = −k ∇h (`vservo.resolution.null_space`), or with a trained
    costate of the objective (`vservo.resolution.costate`; `vbar` = V̄ = Σ_r μ̄_r V_r, n_t·n_t row-major, empty
    without one, and k = 1) z = −R⁻¹ λ̂_θ, λ̂_θ = V̄ ∇h; and
    N_c z = z − R⁻¹ Jᵀ λ̂_z, λ̂_z the critic's costate of the task step J z — R_z W̄ R_zᵀ J z, then secondary[4]
    plain residual sweeps (`_sweeps`) — so N_c = I − R⁻¹ Jᵀ Λ J with products only (no pseudo-inverse; the
    manipulability gradient alone takes the SVD of J).  J N_c z = (I − G Λ) J z, G = J R⁻¹ Jᵀ: the critic's
    one-step error ε^(sweeps + 1) applied to J z, removed by the next step.  N_c z is capped as the exact one
    (`vservo.resolution.null_space.cap_null_motion`), then scaled so that its leak ‖J N_c z‖ is at most
    secondary[5].  scratch ≥ 4m + n_t."""
    m, n_t = jac.shape
    z, nz = np.empty(n_t), np.empty(n_t)
    objective_direction(q, J, jac, arm, secondary, z)
    if vbar.shape[0] > 0:
        for i in range(n_t):
            acc = 0.0
            for c in range(n_t):
                acc += vbar[n_t * i + c] * z[c]
            nz[i] = r_inv[i] * acc
        z[:] = nz
    task, rotated, lam = np.zeros(m), np.empty(m), np.empty(m)
    for r in range(m):
        acc = 0.0
        for i in range(n_t):
            acc += jac[r, i] * z[i]
        task[r] = acc
    _shoulder_costate(mixed, c1, s1, task, rotated, lam)
    _sweeps(mixed, c1, s1, task, jac, r_inv, lam, q, arm, 0.0, int(secondary[4]), False, scratch)
    for i in range(n_t):
        acc = 0.0
        for r in range(m):
            acc += jac[r, i] * lam[r]
        nz[i] = z[i] - r_inv[i] * acc
    cap_null_motion(nz, q, arm, secondary)
    leak = 0.0
    for r in range(m):
        acc = 0.0
        for i in range(n_t):
            acc += jac[r, i] * nz[i]
        leak += acc * acc
    leak = math.sqrt(leak)
    scale = secondary[5] / leak if leak > secondary[5] else 1.0
    for i in range(n_t):
        dq[i] += scale * nz[i]


@numba.njit(**_EXACT)
def posture_critic_step(q, e, arm, head, weights):
    """`_posture_critic_step` without a secondary objective (its body compiled without the term)."""
    return _posture_critic_step(q, e, arm, head, weights, None, None)


@numba.njit(**_EXACT)
def posture_critic_secondary_step(q, e, arm, head, weights, secondary, costate):
    """`_posture_critic_step` with the null-space objective `secondary` and its trained costate (`costate`
    (n_rules, n_t·n_t), no rows: none, the gradient law)."""
    return _posture_critic_step(q, e, arm, head, weights, secondary, costate)


@numba.njit(**_EXACT)
def _posture_critic_step(q, e, arm, head, weights, secondary, costate):
    """Δθ = R⁻¹ Jᵀ λ̂ with posture premises (`vservo.resolution.critic.PostureGrid`); no inverse.

    λ̂ = R_z(θ1) W̄ R_z(θ1)ᵀ e,  W̄ = Σ_r μ̄_r W_r over the 2^D firing rules (`firing_rules`).
    Then the residual sweeps: λ̂ ← λ̂ + R_z W̄ R_zᵀ (e − G λ̂), G = J R⁻¹ Jᵀ — the critic applied
    to the error its own step leaves by the plant model e(k+1) = e − J Δθ (a look-ahead, still products
    only: if the one-step error is I − G W̄ = ε, one sweep makes it ε²), plain or steered (`_sweeps`).
    `head` rows 0..D−1: [Z_j, joint_j, stride_j, t_0 … t_{Z−1}]; row D: [guard, limit margin, m, D,
    sweeps, steered, 1/r_1, …, 1/r_n]; `weights` (n_rules, m·m) row r = W_r row-major.  Then as
    `_critic_step`: limit-aware R, guard, the critic's null-space motion with `secondary` (`_critic_null_step`;
    with a trained costate, `costate` row r = V_r row-major (n_t·n_t), mixed over the same firing rules),
    shared tail.
    """
    code, e = admit(q, e, arm)
    if code != 0:
        return np.zeros(q.shape[0]), code
    T, J, position = _kinematics(q, arm, e.shape[0] != 3)
    last = head.shape[0] - 1
    m, d = int(head[last, 2]), int(head[last, 3])
    jac = _task_jacobian(J, arm, m)
    n = jac.shape[1]
    firing = 1 << d
    scratch = np.empty(m * m + 6 * m + 2 * n + firing)
    mixed = scratch[:m * m]
    rotated, lam = scratch[m * m:m * m + m], scratch[m * m + m:m * m + 2 * m]
    sweep = scratch[m * m + 2 * m:m * m + 6 * m + n]
    dq = scratch[m * m + 6 * m + n:m * m + 6 * m + 2 * n]
    weights_of = scratch[m * m + 6 * m + 2 * n:]
    rules = np.empty(firing, np.int64)
    firing_rules(q, head, d, rules, weights_of)
    mixed[:] = 0.0
    for k in range(firing):
        if weights_of[k] != 0.0:
            _accumulate(mixed, weights[rules[k]], weights_of[k])
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    margin, steered = head[last, 1], head[last, 5] != 0.0
    _shoulder_costate(mixed, c1, s1, e, rotated, lam)
    r_inv = _sweeps(mixed, c1, s1, e, jac, head[last, 6:6 + n], lam, q, arm, margin, int(head[last, 4]), steered, sweep)
    _critic_direction(q, e, lam, jac, arm, r_inv, margin, head[last, 0] != 0.0, steered, dq)
    if secondary is not None:
        vbar = np.zeros(costate.shape[1] if costate.shape[0] > 0 else 0)  # empty: the gradient law
        if costate.shape[0] > 0:
            for k in range(firing):
                if weights_of[k] != 0.0:
                    _accumulate(vbar, costate[rules[k]], weights_of[k])
        _critic_null_step(q, jac, J, arm, secondary, mixed, c1, s1, r_inv, dq, sweep, vbar)
    return _finish(q, dq, T, J, position, e, arm)


@numba.njit(**_EXACT)
def _shoulder_costate(mixed, c1, s1, x, rotated, out):
    """out ← R_z(θ1) W̄ R_z(θ1)ᵀ x (blockwise rotations for a pose task), W̄ = mixed (m·m, row-major)."""
    m = out.shape[0]
    for b in range(0, m, 3):
        rotated[b], rotated[b + 1], rotated[b + 2] = c1 * x[b] + s1 * x[b + 1], c1 * x[b + 1] - s1 * x[b], x[b + 2]
    for i in range(m):
        acc = 0.0
        for k in range(m):
            acc += mixed[m * i + k] * rotated[k]
        out[i] = acc
    for b in range(0, m, 3):
        out[b], out[b + 1] = c1 * out[b] - s1 * out[b + 1], s1 * out[b] + c1 * out[b + 1]


@numba.njit(**_EXACT)
def firing_rules(q, head, d, rules, weights):
    """The 2^D firing rules of a posture grid and their weights, into rules and weights (2^D,).

    On premise axis j (joint θ_j, clipped to the knots, in knot interval k_j at fraction t_j) the
    two neighbouring knots weigh 1 − t_j and t_j, so the rule r = Σ_j (k_j + c_j) stride_j of corner
    c ∈ {0, 1}^D weighs Π_j (c_j ? t_j : 1 − t_j).  `head` as in `posture_critic_step`."""
    weights[0] = 1.0
    rules[0] = 0
    filled = 1
    for j in range(d):  # doubling: the corners with c_j = 1 are those with c_j = 0, one knot on
        row = head[j]
        z, stride = int(row[0]), int(row[2])
        theta = min(max(q[int(row[1])], row[3]), row[2 + z])
        k = 0
        while k < z - 2 and theta >= row[4 + k]:
            k += 1
        t = (theta - row[3 + k]) / (row[4 + k] - row[3 + k])
        for c in range(filled):
            w, r = weights[c], rules[c] + k * stride
            weights[c], rules[c] = w * (1.0 - t), r
            weights[c + filled], rules[c + filled] = w * t, r + stride
        filled *= 2


@numba.njit(**_ARITHMETIC)
def _accumulate(mixed, row, weight):
    """mixed += weight · row (pure arithmetic, vectorised)."""
    for k in range(mixed.shape[0]):
        mixed[k] += weight * row[k]


@numba.njit(**_ARITHMETIC)
def _mix(params, mu, mixed):
    """W̄ entries: mixed[k] = Σ_r params[4 + k, r] μ̄_r — pure arithmetic, reassociated and
    vectorised; four entries per pass over μ̄ (a quarter of the reductions' overhead)."""
    m, n = mixed.shape[0], mu.shape[0]
    k = 0
    while k + 4 <= m:
        w0, w1, w2, w3 = params[4 + k], params[5 + k], params[6 + k], params[7 + k]
        a0 = a1 = a2 = a3 = 0.0
        for r in range(n):
            g = mu[r]
            a0 += w0[r] * g
            a1 += w1[r] * g
            a2 += w2[r] * g
            a3 += w3[r] * g
        mixed[k], mixed[k + 1], mixed[k + 2], mixed[k + 3] = a0, a1, a2, a3
        k += 4
    while k < m:
        w0 = params[4 + k]
        acc = 0.0
        for r in range(n):
            acc += w0[r] * mu[r]
        mixed[k] = acc
        k += 1


@numba.njit(**_ARITHMETIC)
def _axis_memberships(x, row, out):
    """Memberships g_k ∝ A^k C_k of one axis into out, unnormalised; returns Σ_k g_k (≥ 1: g_0 = 1)."""
    xj = min(max(x, row[3]), row[4])
    step = math.exp((xj - row[1]) * row[2])
    power, total = 1.0, 0.0
    for k in range(out.shape[0]):
        v = power * row[5 + k]
        out[k] = v
        total += v
        power *= step
    return total


@numba.njit(**_EXACT)
def _limit_weighting(q, dq, arm, margin, steered=False):
    """Joint-limit-aware R, in place: r_i ← r_i / f_i, Δθ_i ← f_i Δθ_i with f_i = `_limit_factor`, so
    that |Δθ_i| < d_i always: no joint is asked to cover more than its remaining range d_i toward the
    limit it moves to (one at its limit stays there)."""
    n = int(arm[0])
    for i in range(dq.shape[0]):
        f = _limit_factor(q[i], dq[i], arm[3 + i], arm[3 + n + i], margin, steered)
        if f == 0.0:
            dq[i] = 0.0
        elif f != 1.0:
            dq[i] *= f


@numba.njit(**_EXACT)
def _limit_factor(q, dq, lower, upper, margin, steered):
    """The limit-aware R's factor on a joint's step dq from q: min(1, d/reach), d the range left toward the
    limit dq moves to (0 at or past it), reach = |dq| + margin, or with `steered` |dq| + min(margin, |dq|):
    a short step is then braked only when it would cover more than half the range left, so a joint
    near its limit still makes the last millimetres (plain: within the margin every step is braked by
    d/(margin + |dq|), however short)."""
    d = upper - q if dq > 0.0 else q - lower
    if d <= 0.0:
        return 0.0
    reach = abs(dq) + (min(margin, abs(dq)) if steered else margin)
    return d / reach if d < reach else 1.0


@numba.njit(**_EXACT)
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


@numba.njit(**_EXACT)
def pinv_step(q, e, arm):
    """`_pinv_step` without a secondary objective (its body compiled without the term)."""
    return _pinv_step(q, e, arm, None)


@numba.njit(**_EXACT)
def pinv_secondary_step(q, e, arm, secondary):
    """`_pinv_step` with the null-space objective `secondary`."""
    return _pinv_step(q, e, arm, secondary)


@numba.njit(**_EXACT)
def _pinv_step(q, e, arm, secondary):
    """Δθ = J⁺ e with the Moore–Penrose pseudo-inverse (SVD); with `secondary`
    (`vservo.resolution.secondary.pack_secondary`; None: compiled without the term), + (I − J⁺J) z
    (`vservo.resolution.null_space.projected_null_step`, one SVD for both)."""
    code, e = admit(q, e, arm)
    if code != 0:
        return np.zeros(q.shape[0]), code
    T, J, position = _kinematics(q, arm, e.shape[0] != 3)
    m = 6 if e.shape[0] == 6 else 3
    jac = _task_jacobian(J, arm, m)
    if secondary is None:
        dq = np.linalg.pinv(jac) @ e[:m]
    else:  # one SVD for the step and the projector
        u, s, vt = np.linalg.svd(jac, full_matrices=False)
        dq = pinv_solve(u, s, vt, e[:m])
        projected_null_step(q, J, m, u, s, vt, arm, secondary, dq)
    return _finish(q, dq, T, J, position, e, arm)


@numba.njit(**_EXACT)
def dls_step(q, e, arm, damping2):
    """`_dls_step` without a secondary objective (its body compiled without the term)."""
    return _dls_step(q, e, arm, damping2, None)


@numba.njit(**_EXACT)
def dls_secondary_step(q, e, arm, damping2, secondary):
    """`_dls_step` with the null-space objective `secondary`."""
    return _dls_step(q, e, arm, damping2, secondary)


@numba.njit(**_EXACT)
def _dls_step(q, e, arm, damping2, secondary):
    """Δθ = Jᵀ (J Jᵀ + δ² I)⁻¹ e, damped least squares (solved, not inverted); with `secondary`, + (I − J⁺J) z as
    `pinv_step` (the exact projector: the damping acts on the task step only)."""
    code, e = admit(q, e, arm)
    if code != 0:
        return np.zeros(q.shape[0]), code
    T, J, position = _kinematics(q, arm, e.shape[0] != 3)
    m = 6 if e.shape[0] == 6 else 3
    jac = _task_jacobian(J, arm, m)
    a = jac @ jac.T
    for i in range(m):
        a[i, i] += damping2
    dq = jac.T @ np.linalg.solve(a, e[:m].copy())
    if secondary is not None:
        exact_null_step(q, jac, J, arm, secondary, dq)
    return _finish(q, dq, T, J, position, e, arm)


@numba.njit(**_EXACT)
def finish_step(q, dqn, e, arm):
    """`_finish_step` without a secondary objective."""
    return _finish_step(q, dqn, e, arm, None)


@numba.njit(**_EXACT)
def finish_secondary_step(q, dqn, e, arm, secondary):
    """`_finish_step` with the null-space objective `secondary`."""
    return _finish_step(q, dqn, e, arm, secondary)


@numba.njit(**_EXACT)
def _finish_step(q, dqn, e, arm, secondary):
    """The shared tail for a Δθ computed outside (the LQR reference, which checks q and e itself); with
    `secondary`, (I − J⁺J) z added first as `_pinv_step`."""
    code, e = admit(q, e, arm)
    if code != 0:
        return np.zeros(q.shape[0]), code
    T, J, position = _kinematics(q, arm, e.shape[0] != 3)
    if secondary is not None:
        dqn = dqn.copy()
        exact_null_step(q, _task_jacobian(J, arm, 6 if e.shape[0] == 6 else 3), J, arm, secondary, dqn)
    return _finish(q, dqn, T, J, position, e, arm)


@numba.njit(**_EXACT)
def task_jacobian(q, arm, m):
    """The task Jacobian at q (3×p or 6×n), compiled (for the LQR reference)."""
    return _task_jacobian(_kinematics(q, arm, m != 3)[1], arm, m).copy()
