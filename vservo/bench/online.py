"""Bench section "online" (on request): what bounded online SNAC updates (`vservo.resolution.online`) buy.

Two disjoint sets of random-posture start/goal pairs (10 steps each, the shipped posture critic):
the critic adapts while it runs the first set, then is measured frozen on the second, beside the
untouched critic on both sets.  Fractions within 0.5 mm after 10 steps.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from rigmodel.robots import load_arm
from vservo.resolution.critic import PAPER_REGION, FuzzyCritic
from vservo.resolution.evaluation import TOLERANCE, evaluate_pairs
from vservo.resolution.online import OnlineCritic
from vservo.resolution.postures import sample_pairs
from vservo.resolution.resolver import DEFAULT_CRITIC, CriticResolver

SETTINGS = ((0.2, 0.25), (0.05, 0.1), (0.02, 0.05))  # (learning rate, trust radius)


def _adapting(arm, solver: OnlineCritic, starts, goals) -> float:
    """The fraction within 0.5 mm after 10 steps, `solver` adapting on every transition."""
    reached = 0
    for q, goal in zip(starts, goals):
        q = q.copy()
        e = goal - arm.position_jacobian(q)[0]
        for _ in range(10):
            dq = solver.solve(q, e)
            q_next = q + dq
            e_next = goal - arm.position_jacobian(q_next)[0]
            solver.adapt(q, e, dq, q_next, e_next)
            q, e = q_next, e_next
        reached += np.linalg.norm(e) < TOLERANCE
    return reached / len(goals)


def _frozen(resolver: CriticResolver, starts, goals) -> float:
    return evaluate_pairs(resolver, starts, goals, 10)["within_0.5mm"]


def run(quick: bool):
    arm = load_arm("powercube")
    pairs = 200 if quick else 1000
    rng = np.random.default_rng(0)
    lower, upper = np.array(PAPER_REGION[0]), np.array(PAPER_REGION[1])
    learn, test = sample_pairs(arm, rng, pairs, "random", lower, upper), sample_pairs(arm, rng, pairs, "random",
                                                                                      lower, upper)
    shipped = FuzzyCritic.load(DEFAULT_CRITIC)
    frozen = CriticResolver(shipped)
    result = {"frozen": {"learn_set": _frozen(frozen, *learn), "test_set": _frozen(frozen, *test)}}
    lines = [f"online SNAC, {pairs} random-posture pairs to learn on and {pairs} others to test on:",
             f"  frozen critic              learn set {result['frozen']['learn_set']:.3f}   test set "
             f"{result['frozen']['test_set']:.3f}"]
    for eta, trust in SETTINGS:
        own = dataclasses.replace(shipped, weights=shipped.weights.copy())  # adapt changes the weights in place
        online = OnlineCritic(CriticResolver(own), learning_rate=eta, trust=trust)
        during = _adapting(arm, online, *learn)
        after = _frozen(online.resolver, *test)
        result[f"eta={eta:g},trust={trust:g}"] = {"learn_set_while_adapting": during, "test_set_after": after,
                                                   "updates": online.updates, "skipped": online.skipped}
        lines.append(f"  η = {eta:<5g} trust = {trust:<5g} learn set {during:.3f}   test set {after:.3f}   "
                     f"({online.updates} updates, {online.skipped} transitions skipped)")
    return result, "\n".join(lines)
