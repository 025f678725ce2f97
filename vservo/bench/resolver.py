"""Bench section "resolver": one resolver step, critic vs pinv vs DLS vs LQR, side by side.

Two tables: the paper's positioning step (3-D, on the arm's position joints, the shipped position
critic) and the visual servo's pose step (6-D, every joint, the shipped pose critic); the PowerCube's
by default (`run(quick, arm)` for another arm with shipped critics).
Targets, with a pass/fail verdict per task: critic ≤ 0.5 × pinv and critic < 1 × DLS
(median µs of `solve(q, e)`, timed interleaved in the same run).  A third table times the pose step with a
null-space objective (posture): the critic from its trained costate, by the gradient law and without one,
beside pinv and DLS with theirs (no verdict).
"""
from __future__ import annotations

import numpy as np

from vservo.bench.timing import compare, format_table
from vservo.resolution.arms import as_arm
from vservo.resolution.postures import operating_region, sample_pairs
from vservo.resolution.resolver import CriticResolver, DLSResolver, LQRResolver, PinvResolver

TARGET_PER_PINV, TARGET_PER_DLS = 0.5, 1.0


def _table(resolvers, q, e, quick):
    fast = compare({n: (lambda r=r: r.solve(q, e)) for n, r in resolvers.items() if n != "lqr"},
                   reference="pinv", rounds=10 if quick else 40, number=200 if quick else 2000)
    slow = compare({"pinv": lambda: resolvers["pinv"].solve(q, e), "lqr": lambda: resolvers["lqr"].solve(q, e)},
                   reference="pinv", rounds=5 if quick else 15, number=20 if quick else 100)
    # LQR is timed in its own (fewer-call) rounds; its ratio is carried over through pinv.
    return {**fast, "lqr": {"median_us": slow["lqr"]["median_us"],
                            "ratio": slow["lqr"]["ratio"] * slow["pinv"]["median_us"] / fast["pinv"]["median_us"]}}


def run(quick: bool, arm=None):
    arm = as_arm(arm)
    q0, goals = sample_pairs(arm, np.random.default_rng(0), 1, "home", *operating_region(arm))
    q = q0[0]
    e3 = goals[0] - arm.position_jacobian(q)[0]
    e6 = np.r_[0.2 * e3, 0.02, -0.01, 0.05]
    baselines = {"pinv": PinvResolver(arm), "dls": DLSResolver(arm), "lqr": LQRResolver(arm)}
    result, texts = {}, []
    for task, critic, e in (("position", CriticResolver.default(arm=arm), e3),
                            ("pose", CriticResolver.default_pose(arm=arm), e6)):
        rows = _table({"pinv": baselines["pinv"], "critic": critic, "dls": baselines["dls"],
                       "lqr": baselines["lqr"]}, q, e, quick)
        per_pinv = rows["critic"]["ratio"]
        per_dls = rows["critic"]["median_us"] / rows["dls"]["median_us"]
        verdict = {"critic_per_pinv": per_pinv, "critic_per_dls": per_dls,
                   "meets_half_pinv": per_pinv <= TARGET_PER_PINV, "meets_below_dls": per_dls < TARGET_PER_DLS}
        verdict["met"] = verdict["meets_half_pinv"] and verdict["meets_below_dls"]
        result[task] = {"rows": rows, **verdict}
        texts.append(format_table(f"one resolver step, {task} task ({len(e)}-D step, solve(q, e)):", rows, "pinv")
                     + f"\n  critic / pinv = {per_pinv:.2f} (target ≤ {TARGET_PER_PINV}): "
                     f"{'pass' if verdict['meets_half_pinv'] else 'FAIL'};  critic / dls = {per_dls:.2f} "
                     f"(target < {TARGET_PER_DLS:g}): {'pass' if verdict['meets_below_dls'] else 'FAIL'}")
    result["met"] = all(result[task]["met"] for task in ("position", "pose"))
    result["secondary"], text = _secondary_table(arm, q, e6, quick)
    texts.append(text)
    return result, "\n".join(texts)


def _secondary_table(arm, q, e, quick, objective: str = "posture"):
    """The pose step with a null-space objective: the critic from its trained costate and by the gradient law
    (`vservo.resolution.costate`; the gradient law when the shipped file has no costate), beside pinv and DLS
    with theirs and the critic without one."""
    trained = CriticResolver.default_pose(arm=arm, secondary=objective)
    resolvers = {"pinv": PinvResolver(arm, secondary=objective), "critic, costate": trained,
                 "critic, gradient law": CriticResolver.default_pose(arm=arm, secondary=objective, costate=False),
                 "critic, none": CriticResolver.default_pose(arm=arm), "dls": DLSResolver(arm, secondary=objective)}
    rows = compare({n: (lambda r=r: r.solve(q, e)) for n, r in resolvers.items()}, reference="pinv",
                   rounds=10 if quick else 40, number=200 if quick else 2000)
    return ({"objective": objective, "trained": trained.costate, "rows": rows},
            format_table(f"one resolver step, pose task with --secondary {objective}:", rows, "pinv"))
