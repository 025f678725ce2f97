"""Closed-loop positioning runs: the paper's Fig. 2–5 experiments and many-pair statistics.

A run applies a resolver for `steps` steps, e(k) = x_d − x(θ(k)), θ(k+1) = θ(k) + solve(θ(k), e(k)),
and records the tip's position error after every step (any arm: the resolver's model).  Every resolver is driven through
its public `solve` on the same pairs, so the figures compare like for like.

Many pairs: `run_pairs` keeps the raw outcome (`PairResults`: final errors in pair order, counts,
solve time), parts of it merge exactly, and the statistics are taken of the whole; `PairsJob` (drawn by
`build_job`) cuts every resolver × family into fixed chunks of pairs that run anywhere (`vservo.parallel`).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigmodel.arm import ArmModel
from vservo.resolution.arms import as_arm
from vservo.resolution.critic import FuzzyCritic
from vservo.resolution.postures import FAMILIES, operating_region, sample_pairs
from vservo.resolution.resolver import Resolver, check_critic_fits, load_critic, make_resolver
from vservo.resolution.secondary import check_secondary

TOLERANCE = 0.5e-3  # the paper's 0.5 mm
MAX_STEPS = 10_000


def _check_steps(steps) -> int:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not 1 <= steps <= MAX_STEPS:
        raise ValueError(f"steps must be an integer in 1..{MAX_STEPS}, got {steps!r}")
    return int(steps)


@dataclass
class Run:
    q: np.ndarray          # (steps + 1, n) joint angles
    x: np.ndarray          # (steps + 1, 3) tip positions
    dq: np.ndarray         # (steps, n) joint steps
    error: np.ndarray      # (steps + 1,) ‖x_d − x‖, metres
    violations: int        # joints commanded past a limit (before clamping)
    solve_seconds: float   # time spent inside resolver.solve


def run_to_goal(resolver: Resolver, q_start, x_goal, steps: int = 10, arm: ArmModel | None = None) -> Run:
    """`steps` steps of `resolver` from posture q_start toward the tip position x_goal, the tip measured on
    `arm` (default: the resolver's)."""
    steps = _check_steps(steps)
    arm = resolver.arm if arm is None else as_arm(arm)
    q = np.asarray(q_start, float).copy()
    x_goal = np.asarray(x_goal, float)
    if q.shape != (arm.n,) or x_goal.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(x_goal))):
        raise ValueError(f"run_to_goal: a start posture of {arm.n} and a goal of 3 finite numbers, got shapes "
                         f"{q.shape} and {x_goal.shape}")
    qs, xs, dqs, errs = [q.copy()], [], [], []
    violations, spent = 0, 0.0
    x, _ = arm.position_jacobian(q)
    xs.append(x)
    errs.append(np.linalg.norm(x_goal - x))
    clock = time.perf_counter
    for _ in range(steps):
        t0 = clock()
        dq = resolver.solve(q, x_goal - x)
        spent += clock() - t0
        violations += resolver.last_violations
        q = q + dq
        x, _ = arm.position_jacobian(q)
        qs.append(q.copy())
        xs.append(x)
        dqs.append(dq)
        errs.append(np.linalg.norm(x_goal - x))
    return Run(np.array(qs), np.array(xs), np.array(dqs), np.array(errs), violations, spent)


@dataclass
class PairResults:
    """The raw outcome of runs over start/goal pairs, kept so that parts merge exactly: the
    statistics are taken only of the merged whole (`statistics`), from the same final errors in the
    same order as one serial run would have them."""

    final: np.ndarray      # (n,) ‖x_d − x‖ after the last step, metres, in pair order
    violations: int        # joints commanded past a limit, summed over the runs
    diverged: int          # runs whose error ever grew past their start error
    solve_seconds: float   # time spent inside resolver.solve
    steps: int

    @classmethod
    def merge(cls, parts) -> PairResults:
        """The parts of consecutive pair ranges, in order, as one."""
        parts = list(parts)
        if not parts or len({p.steps for p in parts}) != 1:
            raise ValueError("PairResults.merge: at least one part, all of the same number of steps")
        return cls(np.concatenate([p.final for p in parts]), sum(p.violations for p in parts),
                   sum(p.diverged for p in parts), sum(p.solve_seconds for p in parts), parts[0].steps)

    def statistics(self) -> dict:
        """Fraction within 0.5 mm, median/p99/max error (mm), limit violations, runs that diverged, µs per step."""
        mm = self.final * 1e3
        return {
            "pairs": int(len(self.final)),
            "within_0.5mm": float(np.mean(self.final < TOLERANCE)),
            "median_mm": float(np.median(mm)),
            "p99_mm": float(np.percentile(mm, 99)),
            "max_mm": float(mm.max()),
            "limit_violations": int(self.violations),
            "diverged": int(self.diverged),
            "us_per_step": self.solve_seconds / (len(self.final) * self.steps) * 1e6,
        }


def run_pairs(resolver: Resolver, q_starts: np.ndarray, goals: np.ndarray, steps: int = 10) -> PairResults:
    """`run_to_goal` from every start to its goal."""
    steps = _check_steps(steps)
    if len(goals) < 1 or len(q_starts) != len(goals):
        raise ValueError(f"run_pairs: as many start postures as goals, at least one; got {len(q_starts)} "
                         f"and {len(goals)}")
    resolver.solve(q_starts[0], np.zeros(3))  # load/compile the kernel outside the timed steps
    final = np.empty(len(goals))
    grew = 0
    violations = 0
    spent = 0.0
    for i, (q0, xg) in enumerate(zip(q_starts, goals)):
        run = run_to_goal(resolver, q0, xg, steps)
        final[i] = run.error[-1]
        grew += bool(np.any(run.error[1:] > run.error[0] * (1 + 1e-9)))
        violations += run.violations
        spent += run.solve_seconds
    return PairResults(final, violations, grew, spent, steps)


def evaluate_pairs(resolver: Resolver, q_starts: np.ndarray, goals: np.ndarray, steps: int = 10) -> dict:
    """Statistics over start/goal pairs (`PairResults.statistics`)."""
    return run_pairs(resolver, q_starts, goals, steps).statistics()


# ---------------------------------------------------------------------------- scale-out
CHUNK_PAIRS = 100  # pairs per task: fixed, so that the chunks (and the results) do not depend on the workers


@dataclass
class PairsJob:
    """Every resolver on the pairs of every posture family, as tasks for `vservo.parallel` executors.

    Shipped once to each worker, which builds its own resolvers from their names and the critic
    file on first use (compiled kernels are never pickled).  Each pair's run depends on the pair
    and the resolver only, so chunks evaluated anywhere, merged in pair order, give the serial
    statistics exactly (`us_per_step`, a timing, aside)."""

    pairs: dict          # posture family → (q_starts (n, joints), goals (n, 3))
    resolvers: tuple     # resolver names
    critic: str          # critic file (an absolute path: workers may run elsewhere)
    q_weight: float      # the LQR reference's Q = q·I
    steps: int = 10
    arm: ArmModel | None = None  # the arm (None: the PowerCube)
    secondary: str = "none"      # every resolver's null-space objective (`vservo.resolution.secondary`)

    def __post_init__(self):
        self._built = {}

    def __getstate__(self):
        return {**self.__dict__, "_built": {}}

    def __setstate__(self, state):
        """As shipped, with the arm rebuilt from its fields (`ArmModel.replace`): an object store may hand
        its arrays back read-only, which the compiled chain does not take."""
        self.__dict__.update(state)
        if self.arm is not None:
            self.arm = self.arm.replace()

    def resolver(self, name: str) -> Resolver:
        """The resolver `name`, built in this process on first use."""
        if name not in self._built:
            self._built[name] = make_resolver(name, self.critic, q_weight=self.q_weight, arm=self.arm,
                                              secondary=self.secondary)
        return self._built[name]

    def chunks(self, size: int = CHUNK_PAIRS) -> list[tuple[str, str, int, int]]:
        """(family, resolver, first pair, end) of every task, family by family, resolver by resolver."""
        return [(family, name, lo, min(lo + size, len(goals)))
                for family, (_, goals) in self.pairs.items() for name in self.resolvers
                for lo in range(0, len(goals), size)]


def build_job(critic_path, postures: str, pairs: int, steps: int, seed: int, resolvers,
              arm: ArmModel | None = None, secondary: str = "none") -> tuple[PairsJob, FuzzyCritic]:
    """The pairs of every posture family (`postures`: a family or "both") in the arm's operating region
    (`operating_region`), drawn in order from one seeded generator, and the job of evaluating `resolvers`
    (each with the null-space objective `secondary`) on them; also the critic (its Q and R are reported),
    checked to fit the arm before the pairs are drawn when it is evaluated."""
    arm = as_arm(arm)
    critic = load_critic(critic_path, "position", arm)
    if "critic" in resolvers:
        check_critic_fits(critic, arm)
    rng = np.random.default_rng(seed)
    families = FAMILIES if postures == "both" else (postures,)
    drawn = {family: sample_pairs(arm, rng, pairs, family, *operating_region(arm)) for family in families}
    return PairsJob(drawn, tuple(resolvers), str(Path(critic_path).resolve()), float(critic.Q[0, 0]), steps,
                    arm, check_secondary(secondary, "evaluate")), critic


def run_chunk(job: PairsJob, chunk: tuple[str, str, int, int]) -> PairResults:
    """One task: a resolver on a range of one family's pairs."""
    family, name, lo, hi = chunk
    q_starts, goals = job.pairs[family]
    return run_pairs(job.resolver(name), q_starts[lo:hi], goals[lo:hi], job.steps)


def evaluate_job(job: PairsJob, executor, progress=None, chunk: int = CHUNK_PAIRS) -> dict:
    """{family: {resolver: statistics}} of `job` run on `executor` (a `vservo.parallel` executor);
    `progress(family, resolver, pairs)` after every finished chunk (they finish in order)."""
    tasks = job.chunks(chunk)
    parts: dict = {}
    for (family, name, lo, hi), part in zip(tasks, executor.imap(run_chunk, tasks, shared=job)):
        parts.setdefault((family, name), []).append(part)
        if progress:
            progress(family, name, hi - lo)
    return {family: {name: PairResults.merge(parts[family, name]).statistics() for name in job.resolvers}
            for family in job.pairs}
