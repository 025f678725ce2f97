"""Closed-loop positioning runs: the paper's Fig. 2–5 experiments and many-pair statistics.

A run applies a resolver for `steps` steps, e(k) = x_d − x(θ(k)), θ(k+1) = θ(k) + solve(θ(k), e(k)),
and records the flange error after every step.  Every resolver is driven through
its public `solve` on the same pairs, so the figures compare like for like.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from rigmodel.kinematics import PowerCube
from vservo.resolver import Resolver

TOLERANCE = 0.5e-3  # the paper's 0.5 mm
MAX_STEPS = 10_000


def _check_steps(steps) -> int:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or not 1 <= steps <= MAX_STEPS:
        raise ValueError(f"steps must be an integer in 1..{MAX_STEPS}, got {steps!r}")
    return int(steps)


@dataclass
class Run:
    q: np.ndarray          # (steps + 1, 7) joint angles
    x: np.ndarray          # (steps + 1, 3) flange positions
    dq: np.ndarray         # (steps, 7) joint steps
    error: np.ndarray      # (steps + 1,) ‖x_d − x‖, metres
    violations: int        # joints commanded past a limit (before clamping)
    solve_seconds: float   # time spent inside resolver.solve


def run_to_goal(resolver: Resolver, q_start, x_goal, steps: int = 10, arm: PowerCube | None = None) -> Run:
    steps = _check_steps(steps)
    arm = arm or resolver.arm
    q = np.asarray(q_start, float).copy()
    x_goal = np.asarray(x_goal, float)
    if q.shape != (7,) or x_goal.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(x_goal))):
        raise ValueError(f"run_to_goal: a start posture of 7 and a goal of 3 finite numbers, got shapes "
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


def evaluate_pairs(resolver: Resolver, q_starts: np.ndarray, goals: np.ndarray, steps: int = 10,
                   progress=None) -> dict:
    """Statistics over start/goal pairs: fraction within 0.5 mm, median/p99/max error (mm),
    limit violations, µs per step, and how many runs ever grew past their start error."""
    steps = _check_steps(steps)
    if len(goals) < 1 or len(q_starts) != len(goals):
        raise ValueError(f"evaluate_pairs: as many start postures as goals, at least one; got {len(q_starts)} "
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
        if progress and ((i + 1) % 100 == 0 or i + 1 == len(goals)):
            progress(i + 1)
    mm = final * 1e3
    return {
        "pairs": int(len(goals)),
        "within_0.5mm": float(np.mean(final < TOLERANCE)),
        "median_mm": float(np.median(mm)),
        "p99_mm": float(np.percentile(mm, 99)),
        "max_mm": float(mm.max()),
        "limit_violations": int(violations),
        "diverged": int(grew),
        "us_per_step": spent / (len(goals) * steps) * 1e6,
    }
