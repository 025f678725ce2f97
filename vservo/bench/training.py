"""Bench section "training": SNAC throughput (transitions per second) of both critics, side by side, and
the fraction of the machine's FLOP limit it reaches (the counted arithmetic of
`vservo.resolution.snac.flops_per_transition` against a dense matmul's rate, every BLAS thread, measured here)."""
from __future__ import annotations

import resource
import time

import numpy as np

from vservo.resolution.arms import as_arm
from vservo.resolution.critic import PAPER_REGION, POSTURE_ZONES, FuzzyCritic, FuzzyGrid, PostureGrid
from vservo.resolution.snac import ArmPlant, TrainingConfig, flops_per_transition, train


def matmul_flop_rate(size: int = 1024, repeats: int = 5) -> float:
    """FLOP/s of a dense double-precision n×n matmul (2n³ operations), the best of `repeats`."""
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((size, size)), rng.standard_normal((size, size))
    a @ b
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2.0 * size ** 3 / best


def run(quick: bool, arm=None):
    arm = as_arm(arm)
    lower, upper = np.array(PAPER_REGION[0]), np.array(PAPER_REGION[1])
    critics = {
        "posture (compiled)": (FuzzyCritic.from_riccati_nodes(arm, PostureGrid.uniform(
            arm.limits.lower, arm.limits.upper, POSTURE_ZONES), "position", q=1000.0), "mixed"),
        "paper (numpy)": (FuzzyCritic.from_riccati(arm.position_jacobian(arm.home)[1], FuzzyGrid()), "home"),
    }
    peak = matmul_flop_rate(512 if quick else 1024)
    result, lines = {"matmul_gflop_per_s": peak / 1e9}, [f"  machine: dense matmul {peak / 1e9:.1f} GFLOP/s"]
    for name, (critic, family) in critics.items():
        config = TrainingConfig(points=20_000 if quick else 100_000, pool=2_000, postures=family, max_passes=1)
        plant = ArmPlant(arm, lower, upper, family, config.pool, config.max_step, np.random.default_rng(0))
        summary = train(critic, plant, config)
        rate = summary["transitions_per_s"]
        flops = flops_per_transition(critic, config)
        result[name] = {"transitions": summary["transitions"], "seconds": summary["seconds"],
                        "transitions_per_s": rate, "paper_scale_seconds_per_pass": 500_000 * 50 / rate,
                        "flops_per_transition": flops, "gflop_per_s": rate * flops / 1e9,
                        "fraction_of_flop_limit": rate * flops / peak}
        lines.append(f"  {name:<20} {rate:>12,.0f} transitions/s → one pass of paper scale (500 000 × 50) ≈ "
                     f"{500_000 * 50 / rate:.0f} s; {flops:,.0f} FLOP each: {rate * flops / 1e9:.2f} GFLOP/s, "
                     f"{100 * rate * flops / peak:.1f} % of the matmul rate")
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    text = "SNAC training (fits and safeguard included):\n" + "\n".join(lines) + \
        f"\n  peak RSS {result['peak_rss_mb']:.0f} MB"
    return result, text
