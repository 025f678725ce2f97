"""Bench section "training": SNAC throughput (transitions per second) of both critics, side by side."""
from __future__ import annotations

import resource

import numpy as np

from rigmodel.kinematics import HOME, PowerCube
from vservo.critic import PAPER_REGION, POSTURE_ZONES, FuzzyCritic, FuzzyGrid, PostureGrid
from vservo.snac import ArmPlant, TrainingConfig, train


def run(quick: bool):
    arm = PowerCube()
    lower, upper = np.array(PAPER_REGION[0]), np.array(PAPER_REGION[1])
    critics = {
        "posture (compiled)": (FuzzyCritic.from_riccati_nodes(arm, PostureGrid.uniform(
            arm.limits.lower, arm.limits.upper, POSTURE_ZONES), "position", q=1000.0), "mixed"),
        "paper (numpy)": (FuzzyCritic.from_riccati(arm.position_jacobian(HOME)[1], FuzzyGrid()), "home"),
    }
    result, lines = {}, []
    for name, (critic, family) in critics.items():
        config = TrainingConfig(points=20_000 if quick else 100_000, pool=2_000, postures=family, max_passes=1)
        plant = ArmPlant(arm, lower, upper, family, config.pool, config.max_step, np.random.default_rng(0))
        summary = train(critic, plant, config)
        rate = summary["transitions_per_s"]
        result[name] = {"transitions": summary["transitions"], "seconds": summary["seconds"],
                        "transitions_per_s": rate, "paper_scale_seconds_per_pass": 500_000 * 50 / rate}
        lines.append(f"  {name:<20} {rate:>12,.0f} transitions/s → one pass of paper scale (500 000 × 50) ≈ "
                     f"{500_000 * 50 / rate:.0f} s")
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    text = "SNAC training (fits and safeguard included):\n" + "\n".join(lines) + \
        f"\n  peak RSS {result['peak_rss_mb']:.0f} MB"
    return result, text
