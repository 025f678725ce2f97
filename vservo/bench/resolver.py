"""Bench section "resolver": one resolver step, critic vs pinv vs DLS vs LQR, side by side."""
from __future__ import annotations

import numpy as np

from vservo.bench.timing import compare, format_table
from vservo.critic import PAPER_REGION
from vservo.kinematics import PowerCube
from vservo.postures import sample_pairs
from vservo.resolver import CriticResolver, DLSResolver, LQRResolver, PinvResolver


def run(quick: bool):
    arm = PowerCube()
    q0, goals = sample_pairs(arm, np.random.default_rng(0), 1, "home", *PAPER_REGION)
    q, e = q0[0], goals[0] - arm.position_jacobian(q0[0])[0]
    resolvers = {"pinv": PinvResolver(arm), "critic": CriticResolver.default(arm=arm), "dls": DLSResolver(arm),
                 "lqr": LQRResolver(arm)}
    fast = compare({n: (lambda r=r: r.solve(q, e)) for n, r in resolvers.items() if n != "lqr"},
                   reference="pinv", rounds=10 if quick else 40, number=200 if quick else 2000)
    slow = compare({"pinv": lambda: resolvers["pinv"].solve(q, e), "lqr": lambda: resolvers["lqr"].solve(q, e)},
                   reference="pinv", rounds=5 if quick else 15, number=20 if quick else 100)
    rows = {**fast, "lqr": {"median_us": slow["lqr"]["median_us"],
                            "ratio": slow["lqr"]["ratio"] * slow["pinv"]["median_us"] / fast["pinv"]["median_us"]}}
    text = format_table("one resolver step (solve(q, e), 3-D step):", rows, "pinv")
    text += f"\n  critic / dls = {rows['critic']['median_us'] / rows['dls']['median_us']:.2f}"
    return rows, text
