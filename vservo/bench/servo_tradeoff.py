"""Bench section "servo_tradeoff" (on request): the pose critic's Q against iterations, joint travel and accuracy.

The visual servo's step is e(k+1) ≈ (I − G W̄) e(k) per resolver call: with Q = q·I, R = I the Riccati
critic (eq. (10) at home, the paper's initialisation) moves from a cautious step (small q: a fraction
of the error per step) to a dead-beat one (large q: W̄ → G⁻¹, as pinv).  Each q is run on the same
seeded sim trials (`vservo servo --backend sim --features paper`), beside pinv, so the curve is like for like: success,
median iterations (and the ratio to pinv's), median joint travel Σ|Δθ| and the final pose error.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

from rigmodel.robots import load_arm
from vservo.cli import build_parser
from vservo.commands.servo import run as run_servo
from vservo.resolution.critic import FuzzyCritic

Q_VALUES = (10.0, 100.0, 1000.0, 10000.0)


def _servo(extra: list, trials: int) -> dict:
    """The `vservo servo` summary of `trials` sim trials with the paper's feature set (as measured)."""
    args = build_parser().parse_args(["servo", "--backend", "sim", "--features", "paper", "--trials", str(trials),
                                      *extra])
    return run_servo(args)


def run(quick: bool):
    trials = 5 if quick else 20
    arm = load_arm("powercube")
    rows = {"pinv": _servo(["--resolver", "pinv"], trials)}
    with tempfile.TemporaryDirectory() as folder:
        for q in Q_VALUES:
            path = Path(folder) / f"pose_q{q:g}.npz"
            FuzzyCritic.from_riccati(arm.jacobian(arm.home), q=q, settings={"task": "pose"}).save(path)
            rows[f"critic q={q:g}"] = _servo(["--resolver", "critic", "--critic", str(path)], trials)
    base = rows["pinv"]["median_iterations"]
    result, lines = {}, [f"Pose critic Q = q·I (Riccati start at home, R = I) against pinv, {trials} sim trials each:",
                         f"  {'resolver':<16}{'success':>9}{'iterations':>12}{'× pinv':>8}{'joint travel':>14}"
                         f"{'final mm':>10}{'final °':>9}"]
    for name, r in rows.items():
        result[name] = {k: r[k] for k in ("success", "trials", "median_iterations", "median_joint_motion_rad",
                                          "final_position_error_mm", "final_rotation_error_deg")}
        result[name]["iterations_ratio_to_pinv"] = r["median_iterations"] / base
        lines.append(f"  {name:<16}{r['success']:>5}/{r['trials']:<3}{r['median_iterations']:>12.1f}"
                     f"{r['median_iterations'] / base:>8.2f}{r['median_joint_motion_rad']:>11.3f} rad"
                     f"{r['final_position_error_mm']:>10.2f}{r['final_rotation_error_deg']:>9.3f}")
    return result, "\n".join(lines)
