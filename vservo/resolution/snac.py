"""SNAC training of the T-S fuzzy critic (paper section III, steps 1–10), batched.

For a batch of operating points, at each step k:

    λ_a(k+1) = Σ_i μ̄_i(x(k)) W_i e(k)                      (step 2, eq. 12)
    u(k)     = R⁻¹ Jᵀ λ_a(k+1)                              (step 3, eq. 13)
    e(k+1)   = plant(e(k), u(k))                            (step 4)
    λ(k+2)   = Σ_i μ̄_i(x(k+1)) W_i e(k+1)                  (step 5)
    λ_d(k+1) = Q e(k+1) + λ(k+2)                            (step 6, costate eq. 8, A = I)

Each batch of operating points is run for N steps with the current weights; the
transitions give targets, and W moves a fraction η (the paper's learning rate,
0.5) of the way to the least-squares minimiser of ‖λ_d − λ_a‖ over the batch:

    W ← W + η (W_LS − W),   W_LS = argmin Σ_n ‖λ_t,n − Σ_i μ̄_i,n W_i e_n‖² / ‖e_n‖² + ρ ‖W − W_old‖²,
    λ_t,n = λ_a,n + (I + (Q + W(x_n)) G_n)⁻¹ (λ_d,n − λ_a,n),   G = J R⁻¹ Jᵀ.

The fit is joint over all rules (neighbouring zones overlap, so rule-by-rule
gradient steps leave their differences nearly unidentified and converge very
slowly); dividing by ‖e_n‖ makes it scale-free (λ is linear in e).  The factor
(I + (Q + W) G)⁻¹ accounts for the target itself moving with W through e(k+1)
(∂λ_d ∋ −(Q + W) G dW e): without it the iteration W ← (Q + W)(I − G W)
overshoots and diverges for stiff costs (with Q = 10·I, (Q + W) G reaches ≈ 7);
with it, it contracts.  Training only: the control path (eq. 13) never solves
or inverts anything.  Operating zones S_i = {‖e‖ < C_i} grow (C_1 < C_2 < …);
each is repeated until the relative change of W over a pass is below `tol`
(step 9), then the next zone (step 10).

In the linear case (constant J) the fixed point is eq. (10): W = P − Q =
(I + P J R⁻¹ Jᵀ)⁻¹ P, with P the DARE solution.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from rigmodel.arm import ArmModel
from rigmodel.kinematics import rotation_exp, rotation_log
from vservo.resolution.arms import as_arm
from vservo.resolution.critic import FuzzyCritic, shoulder_rotations
from vservo.resolution.kernels import position_chain
from vservo.resolution.postures import TRAINING_FAMILIES, sample_postures, uniform_in_box
from vservo.resolution.snac_kernels import posture_transitions
from vservo.resolution.sparse_fit import FuzzyRows, ridge_cg

MAX_POINTS = 10_000_000          # operating points: 20× the paper's 500 000
MAX_STEPS = 1_000                # steps from each point
MAX_TRANSITIONS = 1_000_000_000  # points × steps × passes: hours of training, not weeks
MAX_RADIUS = 5.0                 # m: a zone radius past the arm's reach means nothing
MAX_MEMORY_BYTES = 2 * 1024 ** 3  # the least-squares fit's working set (`training_memory_bytes`)

logger = logging.getLogger(__name__)


def uncompiled_kernels() -> list[str]:
    """The names of the training's numba kernels (those of `rigmodel.kinematics` and
    `vservo.resolution.snac_kernels`) that neither this process nor numba's on-disk cache holds compiled code
    for: they compile on their first call."""
    import numba.core.registry

    import rigmodel.kinematics
    import vservo.resolution.snac_kernels
    missing = []
    for module in (rigmodel.kinematics, vservo.resolution.snac_kernels):
        for name, kernel in vars(module).items():
            if not isinstance(kernel, numba.core.registry.CPUDispatcher) or kernel.overloads:
                continue
            try:  # numba internals: an empty index means no compiled code for the current source
                cached = bool(kernel._cache._cache_file._load_index())
            except (AttributeError, OSError):
                cached = False
            if not cached:
                missing.append(f"{module.__name__}.{name}")
    return missing


def announce_compile() -> None:
    """Warn (before the work) when the training kernels are not compiled yet: the first run after
    installing spends half a minute of CPU (measured: 24 s; 3.5 min of wall time on a loaded 2-core
    machine) in numba's compiler, silently otherwise."""
    missing = uncompiled_kernels()
    if missing:
        logger.warning("compiling %d training kernels with numba: half a minute to a few minutes, once (cached "
                       "afterwards)", len(missing))
        logger.debug("kernels to compile: %s", ", ".join(missing))


def _check_int(name: str, value, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"training: {name} must be an integer in {low}..{high:,}, got {value!r}")


def _check_float(name: str, value, low: float, high: float, *, open_low: bool = False) -> None:
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (low < value if open_low else low <= value) or value > high:
        raise ValueError(f"training: {name} must be a finite number in {'(' if open_low else '['}{low:g}, "
                         f"{high:g}], got {value!r}")


@dataclass
class TrainingConfig:
    points: int = 500_000                      # N_D summed over the zones
    steps: int = 50                            # N, steps from each point
    radii: tuple = (0.05, 0.1, 0.2, 0.4, 0.8)  # C_i, metres
    learning_rate: float = 0.5                 # η
    batch: int = 10_000                        # points simulated together (one fit each)
    max_passes: int = 3                        # repeats of a zone before moving on regardless
    tol: float = 1e-3                          # convergence: relative change of W over a pass
    postures: str = "home"                     # start-posture family (vservo.resolution.postures)
    pool: int = 20_000                         # distinct start postures drawn from the family
    max_step: float = 0.5                      # per-step joint cap, rad (as the resolver)
    fit_samples: int = 20_000                  # transitions per batch that enter the fit (random subset)
    fit_batches: int = 1                       # batches simulated with one W and fitted together
    validation: int = 1_000                    # pairs per zone that safeguard each fit (0: plain SNAC)
    ridge: float = 1e-6                        # ρ relative to the mean diagonal of the normal matrix
    seed: int = 0

    def __post_init__(self):
        """Every setting by its meaning (ValueError naming it); sizes bounded so a run ends."""
        for name, low, high in (("points", 1, MAX_POINTS), ("steps", 1, MAX_STEPS), ("batch", 1, 1_000_000),
                                ("max_passes", 1, 100), ("pool", 1, 1_000_000), ("fit_samples", 1, 1_000_000),
                                ("fit_batches", 1, 1_000), ("validation", 0, 1_000_000),
                                ("seed", 0, 2 ** 63 - 1)):
            _check_int(name, getattr(self, name), low, high)
        try:
            self.radii = tuple(self.radii)
        except TypeError:
            raise ValueError(f"training: radii must be a sequence of numbers, got {self.radii!r}") from None
        if not 1 <= len(self.radii) <= 20:
            raise ValueError(f"training: 1 to 20 zone radii, got {len(self.radii)}")
        for i, c in enumerate(self.radii):
            _check_float(f"radii[{i}]", c, 1e-4, MAX_RADIUS)
        _check_float("learning_rate", self.learning_rate, 0.0, 1.0, open_low=True)
        _check_float("tol", self.tol, 0.0, 1.0)
        _check_float("max_step", self.max_step, 0.0, math.pi, open_low=True)
        _check_float("ridge", self.ridge, 0.0, 1.0)
        if self.postures not in TRAINING_FAMILIES:
            raise ValueError(f"training: postures {self.postures!r}: choose one of {', '.join(TRAINING_FAMILIES)}")
        if self.planned_transitions > MAX_TRANSITIONS:
            raise ValueError(f"training: points × steps × zones × passes = {self.planned_transitions:,} transitions, "
                             f"more than the {MAX_TRANSITIONS:,} allowed")

    @property
    def per_zone(self) -> int:
        return max(1, self.points // len(self.radii))

    @property
    def planned_transitions(self) -> int:
        """Transitions if every zone runs all its passes (the most a run can take)."""
        return self.per_zone * self.steps * len(self.radii) * self.max_passes


def training_memory_bytes(critic: FuzzyCritic, config: TrainingConfig) -> int:
    """Bytes the fit holds at its peak, about: per sample row of a round, its factors (firing rules and
    weights, the batches' and the sorted copy), its rule incidence (`vservo.resolution.sparse_fit.FuzzyRows`)
    and the m×m outer products of a normal product; the CG vectors (a handful of n_rules·m × m arrays) and a
    batch's firing rules (three steps' worth).  Neither φ nor φᵀφ is formed."""
    g, m = critic.grid, critic.Q.shape[0]
    firing = g.firing
    rows = min(config.fit_samples + config.steps, config.batch * config.steps) * config.fit_batches
    return rows * (56 * firing + 32 * m + 16 * m * m) + 8 * 8 * g.n_rules * m * m + 48 * config.batch * firing


#: Arithmetic of one pass of the unrolled chain (`rigmodel.kinematics._position_chain`: ~18 per joint for
#: its axes, the origins, 9 per Jacobian column; the pose task adds the flange frame), sines excluded.
CHAIN_FLOPS = {3: 170, 6: 230}
FIT_ITERATIONS = 30  # CG iterations of each fit (`fit_step`)


def flops_per_transition(critic: FuzzyCritic, config: TrainingConfig) -> float:
    """The floating-point operations one training transition costs, counted from the arithmetic of the
    kernels (m the task's dimension, n the joints, F the rules firing at a point, D the premises):

    - simulating it: the chain, the memberships (6D + 2F), W̄ = Σ μ̄_i W_i (2Fm²), λ̂ = W̄e and its
      shoulder-frame turns (6m²), Δθ = R⁻¹Jᵀλ̂ (2mn + n), the cap and clamp (3n), the cost (2m + 3n);
      the validation runs that safeguard a fit (at least one try per round of batch × fit_batches
      points: validation × steps; the baseline runs once per zone) repeat it;
    - fitting: the fit_samples/(batch × steps) transitions that enter a fit each cost their target
      (G = JR⁻¹Jᵀ: 2m²n, (Q + W̄)G: 2m³, the m×m solve: ~m³, Qe: 2m²) and FIT_ITERATIONS CG
      iterations, each a product with φᵀφ over the sample's row of F·m non-zeros times m columns (its
      prediction φx and its share of φᵀ(φx)): 4Fm².
    """
    g, m, n = critic.grid, critic.Q.shape[0], critic.r.shape[0]
    firing = g.firing
    simulate = (CHAIN_FLOPS[m] + 6 * g.n_premises + 2 * firing + 2 * firing * m * m + 6 * m * m + 2 * m * n + n
                + 3 * n + 2 * m + 3 * n)
    validation = config.validation / (config.batch * config.fit_batches)
    sampled = min(1.0, config.fit_samples / (config.batch * config.steps))
    fit = 2 * m * m * n + 3 * m ** 3 + 2 * m * m + FIT_ITERATIONS * 4 * firing * m * m
    return simulate * (1.0 + validation) + sampled * fit


def check_resources(critic: FuzzyCritic, config: TrainingConfig) -> None:
    """ValueError (saying the bound) if the fit would need more than MAX_MEMORY_BYTES."""
    need = training_memory_bytes(critic, config)
    if need > MAX_MEMORY_BYTES:
        raise ValueError(f"training: {critic.grid.zones} zones on the {critic.Q.shape[0]}-D task need about "
                         f"{need / 1024 ** 3:.1f} GiB for the least-squares fit, more than the "
                         f"{MAX_MEMORY_BYTES / 1024 ** 3:.0f} GiB allowed: use fewer zones")


class ArmPlant:
    """The positioning task of the real arm: e(k+1) = x_d − x(θ(k) + Δθ(k)).

    The step is capped and clamped exactly as the resolver does, so that the
    critic is trained on the motion it will command.
    """

    def __init__(self, arm: ArmModel | None, lower, upper, family: str, pool: int, max_step: float,
                 rng: np.random.Generator):
        self.arm, self.lower, self.upper, self.max_step = as_arm(arm), np.asarray(lower), np.asarray(upper), max_step
        self.pool = sample_postures(self.arm, rng, pool, family, self.lower, self.upper)
        self.pool_x, _ = self.arm.position_jacobian_batch(self.pool)

    def sample(self, rng: np.random.Generator, n: int, radius: float):
        """Start postures from the pool, goals uniform in the ball ‖x_d − x‖ < radius (kept in the box)."""
        idx = rng.integers(len(self.pool), size=n)
        direction = rng.normal(size=(n, 3))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        goal = self.pool_x[idx] + direction * radius * rng.uniform(size=(n, 1)) ** (1 / 3)
        return self.pool[idx].copy(), np.clip(goal, self.lower, self.upper)

    def observe(self, state):
        """(q, x, e, J): postures, tip positions, errors and task Jacobians of a batch."""
        q, goal = state
        x, jac = self.arm.position_jacobian_batch(q)
        return q, x, goal - x, jac

    def apply(self, state, u):
        """θ ← clamp(θ + s Δθ) on the joints u drives (the p position joints here, all n for the pose task), with the cap's
        scale s ≤ 1; returns the new state and, per joint, the scale it really moved by (0 if clamped)."""
        q, *goal = state
        n = u.shape[1]
        peak = np.abs(u).max(axis=1, keepdims=True)
        scale = np.minimum(1.0, self.max_step / np.maximum(peak, 1e-300))
        wanted = q[:, :n] + u * scale
        q = q.copy()
        q[:, :n] = np.clip(wanted, self.arm.limits.lower[:n], self.arm.limits.upper[:n])
        return (q, *goal), np.where(q[:, :n] == wanted, scale, 0.0)


class PosePlant(ArmPlant):
    """The pose task on all n joints: e = [x_d − x; log(R_d Rᵀ)], J = [J_v; J_ω] (6×n).

    Goals: a position in the ball of radius C around the start, and an orientation
    turned from the start's by a roll about the tool axis, uniform in ±`max_roll`, and a
    tilt of at most `tilt_per_metre`·C.  That is the visual servo's motion: the camera
    rolls freely but keeps its tilt, so the arm keeps the postures of its start family
    (the critic is fuzzified on x alone and cannot tell postures of one x apart; goals
    that tilt the tool far would average unlike Jacobians into one rule).
    """

    def __init__(self, *args, max_roll: float = 0.4, tilt_per_metre: float = 0.5, **kwargs):
        super().__init__(*args, **kwargs)
        self.max_roll, self.tilt_per_metre = max_roll, tilt_per_metre

    def sample(self, rng, n, radius):
        q, goal = super().sample(rng, n, radius)
        R = self.arm.fk_batch(q)[:, :3, :3]
        tilt = rng.normal(size=(n, 3))
        tilt -= np.einsum("ni,ni->n", tilt, R[:, :, 2])[:, None] * R[:, :, 2]   # ⊥ tool axis
        tilt *= (self.tilt_per_metre * radius * rng.uniform(size=(n, 1))
                 / np.maximum(np.linalg.norm(tilt, axis=1, keepdims=True), 1e-12))
        roll = R[:, :, 2] * rng.uniform(-self.max_roll, self.max_roll, size=(n, 1))
        return q, goal, rotation_exp(tilt + roll) @ R

    def observe(self, state):
        q, goal, rot = state
        T = self.arm.fk_batch(q)
        e = np.concatenate([goal - T[:, :3, 3], rotation_log(rot @ np.swapaxes(T[:, :3, :3], 1, 2))], axis=1)
        return q, T[:, :3, 3], e, self.arm.jacobian_batch(q)


class LinearPlant:
    """e(k+1) = e(k) − J u with a constant J: the case where SNAC must give eq. (10)."""

    def __init__(self, jac: np.ndarray, lower, upper):
        self.jac, self.lower, self.upper = np.asarray(jac, float), np.asarray(lower), np.asarray(upper)

    def sample(self, rng, n, radius):
        x = uniform_in_box(rng, n, self.lower, self.upper)
        direction = rng.normal(size=(n, self.jac.shape[0]))
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        return x, direction * radius * rng.uniform(0.1, 1.0, size=(n, 1))

    def observe(self, state):
        x, e = state
        postures = np.zeros((len(x), self.jac.shape[1] + 1))  # any posture: J does not depend on it
        return postures, x, e, np.broadcast_to(self.jac, (len(x),) + self.jac.shape)

    def apply(self, state, u):
        x, e = state
        return (x, e - u @ self.jac.T), np.ones_like(u)


def batch_seeds(config: TrainingConfig, zone: int, pass_: int, batches: int) -> list:
    """One independent random stream per batch, derived from (seed, zone, pass, batch): the samples
    a batch draws do not depend on which worker runs it, nor in which order."""
    return [np.random.SeedSequence([config.seed, zone, pass_, b]) for b in range(batches)]


def train(critic: FuzzyCritic, plant, config: TrainingConfig, progress=None, executor=None) -> dict:
    """Run SNAC on `critic` in place; returns a summary (passes, changes, throughput).

    Each pass of a zone runs its batches in rounds of `config.fit_batches`: every batch of a
    round is simulated with the same W (in parallel on `executor`, a `vservo.parallel` executor,
    if given), and their samples make one least-squares fit.  The result depends on the seed and
    this partition only, not on the executor or its worker count.  Each fit is safeguarded on a
    validation set of the zone (`_safe_update`) unless `config.validation` is 0.
    `progress(done_transitions, total_planned, text)` is called after each round; the plan counts
    every pass of every zone and drops the passes a zone skips once it has converged.
    """
    check_resources(critic, config)
    per_zone = config.per_zone
    planned = config.planned_transitions
    done = 0
    history = []
    t0 = time.perf_counter()
    sizes = [min(config.batch, per_zone - start) for start in range(0, per_zone, config.batch)]
    shared = (plant, config.steps, config.fit_samples)   # shipped once per worker; the critic goes with each job
    if executor:
        shared = executor.share(shared)
    rejected = 0
    for zone, radius in enumerate(config.radii):
        validation = plant.sample(np.random.default_rng([config.seed, zone, 2 ** 32]), config.validation, radius) \
            if config.validation else None
        cost = None  # the validation cost of the current weights, once known
        for pass_ in range(config.max_passes):
            before = critic.weights.copy()
            seeds = batch_seeds(config, zone, pass_, len(sizes))
            for first in range(0, len(sizes), config.fit_batches):
                jobs = [(critic, seed, n, radius) for seed, n in zip(seeds[first:first + config.fit_batches],
                                                                     sizes[first:first + config.fit_batches])]
                results = executor.map(simulate_batch, jobs, shared=shared) if executor else \
                    [simulate_batch(shared, job) for job in jobs]
                accepted, cost = _safe_update(critic, plant, config, [r[0] for r in results], validation, cost)
                rejected += accepted == 0.0
                done += sum(n for _, _, n, _ in jobs) * config.steps
                if progress:
                    progress(done, planned, f"zone {zone + 1}/{len(config.radii)} (C={radius:g} m) pass {pass_ + 1}")
            if not np.all(np.isfinite(critic.weights)):
                raise FloatingPointError(f"SNAC diverged in zone {zone + 1} (C={radius} m): lower the learning rate")
            change = float(np.linalg.norm(critic.weights - before) / np.linalg.norm(before))
            history.append({"zone": zone + 1, "radius": radius, "pass": pass_ + 1, "relative_change": change})
            if change < config.tol:
                planned -= (config.max_passes - pass_ - 1) * per_zone * config.steps
                break
    if progress:
        progress(done, planned, "done")
    elapsed = time.perf_counter() - t0
    summary = {"transitions": done, "seconds": elapsed, "transitions_per_s": done / elapsed, "history": history,
               "rejected_fits": int(rejected)}
    critic.settings = {**critic.settings, "training": asdict(config), "summary": {
        k: summary[k] for k in ("transitions", "seconds", "transitions_per_s")}}
    return summary


def simulate_batch(shared, job):
    """One batch: draw its start/goal pairs from its own seed and run the steps (`transitions`)."""
    plant, steps, fit_samples = shared
    critic, seed, n, radius = job
    rng = np.random.default_rng(seed)
    return transitions(critic, plant, plant.sample(rng, n, radius), steps, rng, fit_samples)


def transitions(critic, plant, state, steps, rng, fit_samples):
    """Run `steps` steps (steps 2–8) with the current W; return the fit samples of a random subset
    and the run's cost.

    Returns ((idx, μ̄, ẽ, λ̃), cost): for fit_samples/steps transitions of every step (drawn before the
    run, those with ‖e_n‖ > 0 kept) the firing rules and weights, ẽ_n = e_n/‖e_n‖ and
    λ̃_n = λ_t,n/‖e_n‖, both in the consequents' frame (the shoulder frame for a posture critic), so
    that the regressor is φ_n = μ̄_n ⊗ ẽ_n; and the cost Σ_n Σ_k e(k)ᵀQe(k) + ΔθᵀRΔθ (the joint
    steps the clamp left free).  A posture critic on the arm runs compiled (`vservo.resolution.snac_kernels`,
    the same arithmetic); the numpy loop is the reference.
    """
    n = len(state[0])
    per_step = min(fit_samples // steps if fit_samples else 0, n)
    if fit_samples:
        per_step = max(1, per_step)
    picks = [rng.choice(n, size=per_step, replace=False) for _ in range(steps)]
    if critic.grid.premises == "posture" and isinstance(plant, ArmPlant):
        return _compiled_transitions(critic, plant, state, steps, picks)
    return _numpy_transitions(critic, plant, state, steps, picks)


def _compiled_transitions(critic, plant, state, steps, picks):
    q, goal, *rot = state
    n = len(q)
    slots = np.full((steps, n), -1, dtype=np.int64)
    rows = 0
    for k, pick in enumerate(picks):
        slots[k, pick] = np.arange(rows, rows + len(pick))
        rows += len(pick)
    m, firing = critic.Q.shape[0], critic.grid.firing
    head, weights = critic.kernel_params(guard=False)
    out = (np.zeros((rows, firing), np.int64), np.zeros((rows, firing)), np.zeros((rows, m)), np.zeros((rows, m)),
           np.zeros(rows, bool))
    cost = np.zeros(n)
    goal_rot = rot[0] if rot else np.zeros((n, 3, 3))
    lim, chain = plant.arm.limits, plant.arm.chain
    if m == 3:  # the position task: the chain of the position joints, the rest folded in (they do not move the tip)
        chain = position_chain(chain, len(critic.r))
    posture_transitions(np.ascontiguousarray(q), np.ascontiguousarray(goal), np.ascontiguousarray(goal_rot), steps,
                        slots, chain, lim.lower, lim.upper, plant.max_step, head, weights, critic.Q,
                        1.0 / critic.r, *out, cost)
    ok = out[4]
    return tuple(part[ok] for part in out[:4]), float(cost.sum())


def _numpy_transitions(critic, plant, state, steps, picks):
    Q, r_inv = critic.Q, 1.0 / critic.r
    m = Q.shape[0]
    q, x, e, jac = plant.observe(state)
    active = critic.grid.active(q, x)
    picked = []
    cost = 0.0
    for pick in picks:
        mixed = critic.base_weights(q, active)
        lam_a = np.einsum("nij,nj->ni", mixed, e)
        u = np.einsum("nji,nj->ni", jac, lam_a) * r_inv
        state, free = plant.apply(state, u)
        cost += float(np.einsum("ni,ij,nj->", e, Q, e) + np.sum((u * free) ** 2 * critic.r))
        q1, x1, e1, jac1 = plant.observe(state)
        active1 = critic.grid.active(q1, x1)
        norm = np.linalg.norm(e, axis=1)
        pick = pick[norm[pick] > 1e-12]
        if len(pick):
            lam_d = e1[pick] @ Q.T + critic.costate_batch(q1[pick], x1[pick], e1[pick],
                                                          (active1[0][pick], active1[1][pick]))
            jp = jac[pick]
            gram = np.einsum("nij,nkj->nik", jp * (r_inv * free[pick])[:, None, :], jp)
            stiff = np.eye(m) + (Q + mixed[pick]) @ gram
            lam_t = lam_a[pick] + np.linalg.solve(stiff, (lam_d - lam_a[pick])[..., None])[..., 0]
            scale = 1.0 / norm[pick]
            e_n, lam_n = e[pick] * scale[:, None], lam_t * scale[:, None]
            if critic.grid.shoulder_frame:
                rot = shoulder_rotations(q[pick, 0], m)
                e_n, lam_n = np.einsum("nji,nj->ni", rot, e_n), np.einsum("nji,nj->ni", rot, lam_n)
            picked.append((active[0][pick], active[1][pick], e_n, lam_n))
        q, x, e, jac, active = q1, x1, e1, jac1, active1
    if not picked:
        return (np.zeros((0, 1), np.int64), np.zeros((0, 1)), np.zeros((0, m)), np.zeros((0, m))), cost
    return tuple(np.concatenate(part) for part in zip(*picked)), cost


def _safe_update(critic, plant, config, batches, validation, baseline=None) -> tuple[float, float | None]:
    """W ← W + η δ with δ the least-squares step (`fit_step`); returns the η taken and the validation
    cost of the weights it leaves (None without a validation set).

    With a validation set (`config.validation` start/goal pairs of the zone, fixed for the zone),
    the update is safeguarded: η is halved (up to 4 times) until the validation run's cost
    Σ eᵀQe + ΔθᵀRΔθ is no higher than before, else the fit is dropped (η = 0).  A fit made from
    transitions the model describes badly (clamps, large steps) then cannot make the critic worse
    on the zone it trains.  `baseline` is that cost of the current weights when the previous round
    left it (the run is deterministic), else it is run here."""
    batches = [b for b in batches if len(b[0])]
    if not batches:
        raise ValueError("training: every error of the batch was zero (radii too small to learn from)")
    delta = fit_step(critic, batches, config.ridge)
    old = critic.weights
    if validation is None:
        critic.weights = old + config.learning_rate * delta
        return config.learning_rate, None

    def run_cost(weights):
        critic.weights = weights
        return transitions(critic, plant, validation, config.steps, np.random.default_rng(0), 0)[1]

    critic.weights, eta, cost = safeguarded_step(old, delta, config.learning_rate, run_cost, baseline)
    return eta, cost


def safeguarded_step(old: np.ndarray, delta: np.ndarray, learning_rate: float, run_cost, baseline=None):
    """(weights, η, cost): old + η δ with η = learning_rate halved (up to 4 times) until the validation
    run's cost `run_cost(weights)` is no higher than `baseline` (that of `old`, run here when None);
    else (old, 0, baseline), the fit dropped."""
    if baseline is None:
        baseline = run_cost(old)
    eta = learning_rate
    for _ in range(5):
        weights = old + eta * delta
        cost = run_cost(weights)
        if cost <= baseline:
            return weights, eta, cost
        eta /= 2
    return old, 0.0, baseline


def fit_step(critic, batches, ridge: float, iterations: int = FIT_ITERATIONS) -> np.ndarray:
    """δ = W_LS − W (n_rules, m, m), W_LS the ridge-regularised joint least-squares fit over the samples
    of every batch (stacked in batch order) of the consequents λ̂ = Σ_i μ̄_i W_i e (`least_squares_step`).  For a
    posture critic a rule only meets the rules of neighbouring cells (2^D fire at a sample); the paper's grid
    fires every rule."""
    return least_squares_step(critic.weights, batches, critic.grid.n_rules, ridge, iterations)


def least_squares_step(weights: np.ndarray, batches, n_rules: int, ridge: float,
                       iterations: int = FIT_ITERATIONS) -> np.ndarray:
    """δ (n_rules, m, c) minimising ‖φ δ − (λ̃ − φ X_old)‖² + ρ‖δ‖² over the samples (idx, μ̄, ṽ, λ̃) of every
    batch, X[rule, k, i] = weights[rule, i, k] (consequents λ̂ = Σ_i μ̄_i W_i v) and sample n's row
    φ_n = μ̄_nᵀ ⊗ ṽ_nᵀ (`vservo.resolution.sparse_fit.ridge_cg` on `FuzzyRows`: φ is kept as its factors, the
    samples' firing rules, weights and vectors, and φᵀφ is never formed)."""
    idx, mu, v, target = (np.concatenate([b[i] for b in batches]) for i in range(4))
    rows = FuzzyRows(idx, mu, v, n_rules)
    x_old = weights.transpose(0, 2, 1)
    rhs = rows.transpose_times(target) - rows.normal(x_old)
    return ridge_cg(rows.normal, rows.diagonal(), rhs, ridge, iterations).transpose(0, 2, 1)
