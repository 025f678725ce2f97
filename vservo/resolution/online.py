"""Adaptive in operation: bounded online SNAC updates of a posture critic's firing rules.

After a step Δθ from posture q with error e, the arm shows the next posture q′ and error e′.  That
transition gives SNAC's target for the costate the critic produced (paper steps 5–6, with the
stiffness correction of `vservo.resolution.snac`):

    λ_a = W̄(q) e,   λ_d = Q e′ + W̄(q′) e′,   λ_t = λ_a + (I + (Q + W̄) G)⁻¹ (λ_d − λ_a),   G = J R⁻¹ Jᵀ,

(λ_a the costate the step followed: after each of the resolver's plain residual sweeps, λ_a + W̄(e − Gλ_a)), and the
firing rules move by a normalised least-mean-squares step on the shoulder-frame consequents
(λ_s = Σ_i μ̄_i W_i e_s) toward the correction λ_t − λ_a:

    W_i ← W_i + η μ̄_i (λ_t,s − λ_a,s) e_sᵀ / (Σ_j μ̄_j² ‖e_s‖²).

Bounds, so that a bad transition cannot destabilise the arm: only transitions the linear model
describes are used (no joint clamped, the step not shortened by the cap or the guard's fallback,
‖e‖ within `max_error`); each update changes a rule by at most `max_change` of its trained norm;
and every rule stays within `trust` (relative, Frobenius) of its trained weights — projected back
onto that ball.  The control step itself is unchanged (products only; its guard and backtracking
still make every step descend).  Updates touch only the 2^D firing rules; the compiled step reads
the new weights at once.
"""
from __future__ import annotations

import numpy as np

from vservo.resolution.critic import shoulder_rotations
from vservo.resolution.resolver import CriticResolver


class OnlineCritic:
    """A `CriticResolver` on a posture critic that learns from the transitions it is shown (`adapt`)."""

    def __init__(self, resolver: CriticResolver, learning_rate: float = 0.02, max_change: float = 0.02,
                 trust: float = 0.05, max_error: float = 0.05):
        critic = resolver.critic
        if critic.grid.premises != "posture":
            raise ValueError("online SNAC: needs a posture critic (the paper's critic fires every rule)")
        if resolver.step != "plain":
            raise ValueError(f"online SNAC: learns from a plain critic step (its costate is W̄e and its sweeps); this "
                             f"resolver's step is {resolver.step!r}: make the CriticResolver with step='plain'")
        for name, value, high in (("learning_rate", learning_rate, 1.0), ("max_change", max_change, 1.0),
                                  ("trust", trust, 10.0), ("max_error", max_error, 10.0)):
            if not (np.isfinite(value) and 0 < value <= high):
                raise ValueError(f"online SNAC: {name} must be in (0, {high:g}], got {value!r}")
        self.resolver, self.critic = resolver, critic
        self.eta, self.max_change, self.trust, self.max_error = learning_rate, max_change, trust, max_error
        self.trained = critic.weights.copy()
        self._norms = np.linalg.norm(self.trained.reshape(len(self.trained), -1), axis=1)
        self._kernel_weights = resolver._params[1]          # (n_rules, m·m), read by the compiled step
        self.updates = self.skipped = 0

    def solve(self, q, e) -> np.ndarray:
        return self.resolver.solve(q, e)

    def adapt(self, q, e, dq, q_next, e_next) -> bool:
        """One bounded SNAC update from the transition (q, e) --Δθ--> (q′, e′); False if it was skipped."""
        q, e, dq = np.asarray(q, float), np.asarray(e, float), np.asarray(dq, float)
        q_next, e_next = np.asarray(q_next, float), np.asarray(e_next, float)
        critic, m = self.critic, self.critic.Q.shape[0]
        norm = np.linalg.norm(e)
        if self.resolver.last_violations or not 1e-9 < norm <= self.max_error or not np.all(np.isfinite(e_next)):
            self.skipped += 1
            return False
        arm = self.resolver.arm
        jac = arm.jacobian(q) if m == 6 else arm.position_jacobian(q)[1]
        active = critic.grid.active(q[None])        # posture premises: no flange position needed
        mixed = critic.base_weights(q[None], active)  # W̄ in the base frame (1, m, m)
        lam_a = np.einsum("nij,nj->ni", mixed, e[None])[0]
        gram = (jac / critic.r) @ jac.T
        for _ in range(self.resolver.refine):  # the costate the step followed: with the residual sweeps
            lam_a = lam_a + np.einsum("nij,nj->ni", mixed, (e - gram @ lam_a)[None])[0]
        n = jac.shape[1]
        step = jac.T @ lam_a / critic.r
        ratio = dq[:n] @ step / max(step @ step, 1e-300)
        if not 0.999 < ratio < 1.001 or np.linalg.norm(dq[:n] - step) > 1e-6 * np.linalg.norm(step) + 1e-15:
            self.skipped += 1                                 # the step was shortened or replaced: no model
            return False
        lam_d = critic.Q @ e_next + critic.costate_batch(q_next[None], None, e_next[None])[0]
        lam_t = lam_a + np.linalg.solve(np.eye(m) + (critic.Q + mixed[0]) @ gram, lam_d - lam_a)
        rot = shoulder_rotations(q[:1], m)[0]
        e_s, error_s = rot.T @ e, rot.T @ (lam_t - lam_a)
        idx, mu = active[0][0], active[1][0]
        scale = self.eta / (np.sum(mu * mu) * (e_s @ e_s))
        for rule, weight in zip(idx, mu):
            if weight == 0.0:
                continue
            change = scale * weight * np.outer(error_s, e_s)
            cap = self.max_change * self._norms[rule]
            size = np.linalg.norm(change)
            if size > cap:
                change *= cap / size
            new = critic.weights[rule] + change
            drift = new - self.trained[rule]
            limit = self.trust * self._norms[rule]
            if np.linalg.norm(drift) > limit:
                new = self.trained[rule] + drift * (limit / np.linalg.norm(drift))
            critic.weights[rule] = new
            self._kernel_weights[rule] = new.reshape(-1)
        self.updates += 1
        return True
