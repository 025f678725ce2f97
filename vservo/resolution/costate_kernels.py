"""SNAC transitions of a posture critic's secondary-objective costate, compiled (`vservo.resolution.costate`).

Each point runs the resolver's own compiled step (`vservo.resolution.kernels._posture_critic_step`, with the
objective and the costate being trained: the motion it will command, clamps, caps and all) for `steps` steps
toward its goal.  For the transitions picked for the fit it records, at θ(k), the firing rules and weights,
g̃ = ∇h(θ(k))/‖∇h(θ(k))‖ and the costate target

    λ̃_d = (c N(θ(k+1)) ∇h(θ(k+1)) + V̄(θ(k+1)) ∇h(θ(k+1))) / ‖∇h(θ(k))‖,

the costate equation of the joint-space state, λ_θ(k+1) = ∂U/∂θ(k+1) + λ_θ(k+2) (A = I, B = I), with the
stage cost's posture term c·h entering through its gradient along the self-motion manifold, N ∇h (N = I − J⁺J
exact: training only), so that its optimum is the task's (e = 0 with h stationary among the postures that
reach it) rather than a trade of task error against posture.  The run's cost is Σ_k e(k)ᵀQe(k) + ΔθᵀRΔθ +
c h(θ(k)).  Points are independent: they run in parallel and write fixed rows (the same for any thread
count).  Compiled exactly (no fastmath).
"""
from __future__ import annotations

import math

import numba
import numpy as np

from vservo.resolution.kernels import _posture_critic_step, firing_rules
from vservo.resolution.null_space import objective_direction, objective_value, project_null
from vservo.resolution.snac_kernels import _observe

_FLAGS = {"cache": True, "error_model": "numpy", "parallel": True}
_SERIAL = {"cache": True, "error_model": "numpy"}


@numba.njit(**_SERIAL)
def _gradient(q, J, m, n_t, arm, secondary, g):
    """g ← ∇h(θ) over the task's n_t joints (secondary packed with k = 1: z = −∇h); returns h(θ)."""
    s = objective_direction(q[:n_t], J[:, :n_t], J[:m, :n_t], arm, secondary, g)
    for i in range(n_t):
        g[i] = -g[i]
    return objective_value(q[:n_t], s, arm, secondary)


@numba.njit(**_SERIAL)
def _mixed_costate(rules, mu, costate, g, out):
    """out ← V̄ g, V̄ = Σ_k μ̄_k V_k over the firing rules (rules, mu)."""
    n_t = g.shape[0]
    for i in range(n_t):
        out[i] = 0.0
    for k in range(rules.shape[0]):
        if mu[k] != 0.0:
            row = costate[rules[k]]
            for i in range(n_t):
                acc = 0.0
                for c in range(n_t):
                    acc += row[n_t * i + c] * g[c]
                out[i] += mu[k] * acc


@numba.njit(**_FLAGS)
def costate_transitions(q0, goal_x, goal_R, steps, slots, arm, chain, head, weights, secondary, costate, Q, r,
                        cost_weight, out_rules, out_mu, out_g, out_lam, out_ok, out_cost):
    """Run `steps` resolver steps from each start q0[i] toward its goal; write the picked transitions.

    slots[k, i] ≥ 0 is the output row of point i's transition at step k (−1: not picked); a row whose
    ‖∇h(θ(k))‖ ≤ 1e-12 (nothing to learn), or that the resolver refused, is left out (out_ok false).  `arm`,
    `head`, `weights`, `secondary` (packed with k = 1) and `costate` (n_rules, n_t·n_t) are the resolver's
    packed arguments; `chain` the arm model's (all n joints); r the diagonal of R over the task's n_t joints.
    out_cost[i] is the run's cost (module doc).
    """
    m, n_t = Q.shape[0], r.shape[0]
    d = head.shape[0] - 1
    firing = 1 << d
    joints = chain.shape[0] - 1
    for i in numba.prange(q0.shape[0]):
        q, q1 = q0[i].copy(), np.empty(joints)
        T, J, Rw = np.empty((4, 4)), np.empty((6, joints)), np.empty((3, 3))
        e = np.empty(m)
        g, g1, lam_d, projected = np.empty(n_t), np.empty(n_t), np.empty(n_t), np.empty(n_t)
        rules, mu = np.empty(firing, np.int64), np.empty(firing)
        rules1, mu1 = np.empty(firing, np.int64), np.empty(firing)
        _observe(q, chain, goal_x[i], goal_R[i], m, T, J, e, Rw)
        h = _gradient(q, J, m, n_t, arm, secondary, g)
        firing_rules(q, head, d, rules, mu)
        cost = 0.0
        for k in range(steps):
            dq, code = _posture_critic_step(q, e, arm, head, weights, secondary, costate)
            if code < 0:
                break
            for a in range(m):
                for c in range(m):
                    cost += e[a] * Q[a, c] * e[c]
            for j in range(n_t):
                cost += r[j] * dq[j] * dq[j]
            cost += cost_weight * h
            for j in range(joints):
                q1[j] = q[j] + dq[j]
            _observe(q1, chain, goal_x[i], goal_R[i], m, T, J, e, Rw)
            h = _gradient(q1, J, m, n_t, arm, secondary, g1)
            firing_rules(q1, head, d, rules1, mu1)
            row = slots[k, i]
            if row >= 0:
                norm = math.sqrt(np.sum(g * g))
                out_ok[row] = norm > 1e-12
                if norm > 1e-12:
                    _mixed_costate(rules1, mu1, costate, g1, lam_d)   # λ̂_θ(k+2) = V̄(k+1) ∇h(k+1)
                    _, s, vt = np.linalg.svd(np.ascontiguousarray(J[:m, :n_t]), full_matrices=False)
                    projected[:] = g1
                    project_null(m, s, vt, projected)
                    for j in range(n_t):
                        out_lam[row, j] = (cost_weight * projected[j] + lam_d[j]) / norm
                        out_g[row, j] = g[j] / norm
                    out_rules[row] = rules
                    out_mu[row] = mu
            q, q1 = q1, q
            g, g1 = g1, g
            rules, rules1, mu, mu1 = rules1, rules, mu1, mu
        out_cost[i] = cost
