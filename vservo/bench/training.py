"""Bench section "training": SNAC throughput (transitions per second) and memory."""
from __future__ import annotations

import resource

import numpy as np

from rigmodel.kinematics import HOME, PowerCube
from vservo.critic import FuzzyCritic, FuzzyGrid
from vservo.snac import ArmPlant, TrainingConfig, train


def run(quick: bool):
    arm = PowerCube()
    grid = FuzzyGrid()
    critic = FuzzyCritic.from_riccati(arm.position_jacobian(HOME)[1], grid)
    config = TrainingConfig(points=20_000 if quick else 100_000, pool=2_000)
    plant = ArmPlant(arm, grid.lower, grid.upper, "home", config.pool, config.max_step, np.random.default_rng(0))
    summary = train(critic, plant, config)
    rate = summary["transitions_per_s"]
    result = {"transitions": summary["transitions"], "seconds": summary["seconds"], "transitions_per_s": rate,
              "paper_scale_seconds_estimate": 500_000 * 50 / rate,
              "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    text = (f"SNAC training: {rate:,.0f} transitions/s → paper scale (500 000 × 50) ≈ "
            f"{result['paper_scale_seconds_estimate']:.0f} s; peak RSS {result['peak_rss_mb']:.0f} MB")
    return result, text
