"""The posture terms of the critic's cost: a costate per secondary objective, Riccati start, SNAC-trained.

The paper's critic weighs the task error and the joint motion only, U = eᵀQe + ΔθᵀRΔθ, and its costate
λ̂ = W̄e is linear in e: at e = 0 it asks for nothing, so the null-space motion of a long run is whatever the
task steps leave.  With a posture term c·h(θ) in the stage cost (h one of `vservo.resolution.secondary`'s
objectives: joint-limit margin, manipulability, a preferred posture) the state is [e; θ] with
e(k+1) = e(k) − J Δθ, θ(k+1) = θ(k) + Δθ (A = I, B = [−J; I]); the optimal step (eq. 13 with this B) is

    Δθ = R⁻¹ (Jᵀ λ_e(k+1) − λ_θ(k+1)),

and the critic gets a second output, the joint-space costate, with consequents linear in the objective's
gradient as W_i's are in e:

    IF θ2 is F^a AND … THEN λ̂_θ(k+1) = V_i ∇h(θ(k)),   λ̂_θ = Σ_i μ̄_i V_i ∇h   (V_i n×n, over the task's joints).

Its costate equation is λ_θ(k) = c N(θ(k)) ∇h(θ(k)) + λ_θ(k+1): the posture term enters through its gradient
along the self-motion manifold, N = I − J⁺J (training only), so that the cost's optimum is the task's — e = 0
with h stationary among the postures that reach it — not a trade of task error against posture.  The control
path takes no pseudo-inverse: the step's posture part −R⁻¹λ̂_θ is applied through the critic's own null-space
projector N_c = I − R⁻¹JᵀΛJ (`vservo.resolution.kernels._critic_null_step`), capped as every null-space motion.

Riccati start (`riccati_costate`): with R = r·I and h's quadratic model of unit Hessian, the null-space part
decouples from the task: in coordinates y = Zᵀθ of the null space (Z orthonormal), y(k+1) = y + u with stage
cost c yᵀy + r uᵀu, whose DARE (A = B = I) is diagonal: p² = c (r + p), p = (c + √(c² + 4cr))/2, and the optimal
u = −p/(r + p) y, i.e. λ_θ(k+1) = V θ(k) with V = r p/(r + p) N (Δθ = −R⁻¹λ_θ) at each rule's own posture.  The cost weight
c of each objective (`cost_weight`) is chosen so that p/(r + p) is the gradient law's gain k
(`vservo.resolution.secondary.GAINS`): c = k² r/(1 − k) — the start is the classic gradient projection, and SNAC
(`train_costate`) then trains V on the real h, on the arm (the task's own motion, the clamps, the limits band) and
with the critic's own step.
"""
from __future__ import annotations

import logging
import time
from dataclasses import asdict

import numpy as np

from vservo.resolution.costate_kernels import costate_transitions
from vservo.resolution.critic import COSTATE_OBJECTIVES, FuzzyCritic
from vservo.resolution.secondary import GAINS
from vservo.resolution.snac import TrainingConfig, least_squares_step, safeguarded_step

logger = logging.getLogger(__name__)

#: The costate's SNAC by default: runs longer and fewer than the task critic's (the null-space motion is slower
#: than the task's), from goals of one zone.  The ridge is 10⁴× the task critic's: ∇h is a function of the
#: posture, so the samples a rule sees hold ∇h in few directions and V_i is identified only along them (measured
#: on the Panda's pose critic, posture objective, 8 000 transitions of the start: ρ = 1e-6 fits them to 3.8 %
#: by moving V 9.7× its norm in directions the samples cannot see; ρ = 1e-2 to 4.7 % moving it 0.26×); the
#: ridge keeps V_i at its start where the samples say nothing.
COSTATE_TRAINING = {"points": 20_000, "steps": 40, "radii": (0.1,), "batch": 5_000, "max_passes": 2,
                    "validation": 500, "fit_samples": 20_000, "ridge": 1e-2}


def cost_weight(objective: str, r: np.ndarray) -> float:
    """c of the posture term c·h(θ) in the stage cost: k² r/(1 − k), k the objective's gradient gain and r
    the mean of R's diagonal, so that the Riccati start moves as the gradient law (module doc)."""
    k = GAINS[objective]
    return k * k * float(np.mean(r)) / (1.0 - k)


def null_projectors(jac: np.ndarray) -> np.ndarray:
    """N = I − J⁺J (…, n, n) for Jacobians (…, m, n): the right singular vectors of σ_j > max(m, n)·ε·σ_1 removed."""
    _, s, vt = np.linalg.svd(jac, full_matrices=False)
    keep = s > max(jac.shape[-2:]) * np.finfo(float).eps * s[..., :1]
    rows = vt * keep[..., None]
    return np.eye(jac.shape[-1]) - np.swapaxes(rows, -1, -2) @ rows


def riccati_costate(critic: FuzzyCritic, arm, objective: str) -> np.ndarray:
    """V_i = r p/(r + p) N_i (n_rules, n, n) at each rule's own posture (θ1 = 0, joints that are not premises
    at 0, as `FuzzyCritic.from_riccati_nodes`), p = (c + √(c² + 4cr))/2 the null-space DARE's solution with
    c = `cost_weight`; R must be r·I."""
    if critic.grid.premises != "posture":
        raise ValueError("costate: a posture critic only (the paper's premises cannot tell postures apart)")
    if not np.allclose(critic.r, critic.r[0]):
        raise ValueError(f"costate: the closed-form Riccati start needs R = r·I, got r = {critic.r.tolist()}")
    r, c = float(critic.r[0]), cost_weight(objective, critic.r)
    postures = np.zeros((critic.grid.n_rules, arm.n))
    postures[:, list(critic.grid.joints)] = critic.grid.centers()
    m, n_t = critic.Q.shape[0], len(critic.r)
    jac = arm.position_jacobian_batch(postures)[1][:, :, :n_t] if m == 3 else arm.jacobian_batch(postures)
    p = (c + np.sqrt(c * c + 4.0 * c * r)) / 2.0
    return r * p / (r + p) * null_projectors(jac)


def _resolver(critic: FuzzyCritic, arm, objective: str, max_step: float):
    from vservo.resolution.resolver import CriticResolver
    return CriticResolver(critic, arm, max_step=max_step, secondary=objective)


def costate_run(critic: FuzzyCritic, arm, objective: str, state, steps: int, picks, max_step: float):
    """Run the critic's own steps (`vservo.resolution.costate_kernels.costate_transitions`) from the start/goal
    pairs `state` ((q, goal) or (q, goal, goal rotation)); returns ((idx, μ̄, g̃, λ̃) of the picked transitions
    with ∇h ≠ 0, the runs' summed cost).  picks[k] are the points whose step k enters the fit."""
    resolver = _resolver(critic, arm, objective, max_step)
    head, weights, secondary, costate = resolver._params
    secondary = secondary.copy()
    secondary[[2, 5]] = max_step, np.inf   # the run-time caps off (`train_costate`); the limits band kept
    q, goal, *rot = state
    n, steps_ = len(q), int(steps)
    slots = np.full((steps_, n), -1, dtype=np.int64)
    rows = 0
    for k, pick in enumerate(picks):
        slots[k, pick] = np.arange(rows, rows + len(pick))
        rows += len(pick)
    n_t, firing = len(critic.r), critic.grid.firing
    out = (np.zeros((rows, firing), np.int64), np.zeros((rows, firing)), np.zeros((rows, n_t)), np.zeros((rows, n_t)),
           np.zeros(rows, bool))
    cost = np.zeros(n)
    goal_rot = rot[0] if rot else np.zeros((n, 3, 3))
    costate_transitions(np.ascontiguousarray(q), np.ascontiguousarray(goal), np.ascontiguousarray(goal_rot), steps_,
                        slots, resolver._arm, arm.chain, head, weights, secondary, costate, critic.Q, critic.r,
                        cost_weight(objective, critic.r), *out, cost)
    ok = out[4]
    return tuple(part[ok] for part in out[:4]), float(cost.sum())


def _update(critic: FuzzyCritic, arm, objective: str, samples, validation, config: TrainingConfig, baseline):
    """V ← V + η δ, δ the least-squares step on `samples`, safeguarded on `validation` (None: plain SNAC, η the
    learning rate); returns (η, the validation cost it leaves)."""
    old = critic.costates[objective]
    delta = least_squares_step(old, [samples], critic.grid.n_rules, config.ridge)
    if validation is None:
        critic.costates[objective] = old + config.learning_rate * delta
        return config.learning_rate, None

    def run_cost(v):
        critic.costates[objective] = v
        return costate_run(critic, arm, objective, validation, config.steps, [np.zeros(0, np.int64)] * config.steps,
                           config.max_step)[1]
    critic.costates[objective], eta, cost = safeguarded_step(old, delta, config.learning_rate, run_cost, baseline)
    return eta, cost


def train_costate(critic: FuzzyCritic, plant, objective: str, config: TrainingConfig, progress=None) -> dict:
    """Give `critic` (in place) its costate of `objective`, replacing any it has: the Riccati start
    (`riccati_costate`), then SNAC with the task critic W fixed, as `vservo.resolution.snac.train` runs it: per zone radius and
    pass, batches of start/goal pairs from `plant` (`vservo.resolution.snac.ArmPlant`, `PosePlant`) run
    `config.steps` steps of the critic's own step (`costate_run`), their transitions make one least-squares fit
    of V (`vservo.resolution.snac.least_squares_step`, λ̃ on g̃), and V moves η of the way there, safeguarded on
    `config.validation` pairs of the zone (`vservo.resolution.snac.safeguarded_step`: a fit that raises their
    cost Σ eᵀQe + ΔθᵀRΔθ + c h is shortened or dropped).  Returns the summary, also recorded in the critic's
    settings ("costates").  `progress(done, total, text)` follows the transitions.

    The runs take the null-space motion without its run-time caps (at most `NULL_FRACTION` of the step cap per
    joint, the task leak `CRITIC_LEAK`; `vservo.resolution.secondary`): the cap is a saturation, and the costate
    of a saturated motion grows with the distance to the optimum, which consequents linear in ∇h cannot hold —
    trained under it, V grew 22× (posture) to 1 179× (limits) in two passes on the Panda and would then ask for
    far more than the Riccati gain near the optimum.  Trained without it, V is the costate of the linear regime
    (the Riccati start's fixed point for a quadratic h), and at run time the cap applies as to the gradient law."""
    if objective not in COSTATE_OBJECTIVES:
        raise ValueError(f"costate: objective {objective!r}: choose one of {', '.join(COSTATE_OBJECTIVES)}")
    arm = plant.arm
    critic.costates[objective] = riccati_costate(critic, arm, objective)
    planned = config.planned_transitions
    done, rejected, history = 0, 0, []
    t0 = time.perf_counter()
    for zone, radius in enumerate(config.radii):
        validation = plant.sample(np.random.default_rng([config.seed, zone, 2 ** 32]), config.validation, radius) \
            if config.validation else None
        cost = None
        for pass_ in range(config.max_passes):
            before = critic.costates[objective].copy()
            for start in range(0, config.per_zone, config.batch):
                n = min(config.batch, config.per_zone - start)
                rng = np.random.default_rng([config.seed, zone, pass_, start])
                per_step = max(1, min(config.fit_samples // config.steps, n))
                picks = [rng.choice(n, size=per_step, replace=False) for _ in range(config.steps)]
                samples, _ = costate_run(critic, arm, objective, plant.sample(rng, n, radius), config.steps, picks,
                                         config.max_step)
                done += n * config.steps
                if not len(samples[0]):
                    continue
                eta, cost = _update(critic, arm, objective, samples, validation, config, cost)
                rejected += eta == 0.0
                if progress:
                    progress(done, planned, f"{objective} costate: zone {zone + 1}/{len(config.radii)} pass {pass_ + 1}")
            change = float(np.linalg.norm(critic.costates[objective] - before) / np.linalg.norm(before))
            history.append({"zone": zone + 1, "radius": radius, "pass": pass_ + 1, "relative_change": change})
            logger.info("%s costate: zone %d pass %d: relative change %.3g", objective, zone + 1, pass_ + 1, change)
            if change < config.tol:
                planned -= (config.max_passes - pass_ - 1) * config.per_zone * config.steps
                break
    elapsed = time.perf_counter() - t0
    summary = {"objective": objective, "cost_weight": cost_weight(objective, critic.r), "transitions": done,
               "seconds": elapsed, "rejected_fits": int(rejected), "history": history}
    critic.settings.setdefault("costates", {})[objective] = {
        "cost_weight": summary["cost_weight"], "training": asdict(config),
        "summary": {k: summary[k] for k in ("transitions", "seconds", "rejected_fits")}}
    return summary
