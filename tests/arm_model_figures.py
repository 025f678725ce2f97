"""Side by side, one process: FK + Jacobian of the compiled chain (`rigmodel.arm.ArmModel`) against Pinocchio
on the same URDF, per shipped arm, as ratios (ours / Pinocchio's; below 1 is faster).

    python tests/arm_model_figures.py [--quick]

Per arm, interleaved (`vservo.bench.timing.compare`, medians of rounds): one posture, `fk_jacobian(q)`
against Pinocchio's one pass (`computeFrameJacobian` in LOCAL_WORLD_ALIGNED, then
`updateFramePlacement`), and `fk(q)` + `jacobian(q)` against `framesForwardKinematics` then
`computeFrameJacobian`; N postures, `fk_jacobian_batch` against Pinocchio's one pass looped over the
rows.
Pinocchio runs on the arm's URDF with the joints off the chain locked (`rigmodel.reference`); both
must agree to 1e-12 on 200 postures before anything is timed.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from rigmodel.reference import pinocchio_kinematics
from rigmodel.robots import SHIPPED, load_arm
from vservo.bench.timing import compare

POWERCUBE_URDF = Path(__file__).resolve().parent.parent / "data" / "urdf" / "powercube.urdf"
AGREEMENT = 1e-12


def _agree(model, one_pass, q) -> float:
    T, J = model.fk_jacobian_batch(q)
    return max(max(np.abs(Tp - T[k]).max(), np.abs(Jp - J[k]).max()) for k, (Tp, Jp) in enumerate(map(one_pass, q)))


def pinocchio_ratios(names=tuple(SHIPPED), rounds: int = 20, number: int = 2000, batch: int = 1000) -> dict:
    """{arm: {"one_pass": fk_jacobian / Pinocchio one pass, "separate": (fk + jacobian) / Pinocchio's two
    calls, "batch": fk_jacobian_batch per posture / Pinocchio looped, "us": the medians in µs}}."""
    return {name: arm_ratios(name, rounds, number, batch) for name in names}


def arm_ratios(name: str, rounds: int, number: int, batch: int) -> dict:
    """`pinocchio_ratios` of one shipped arm."""
    model = load_arm(name)
    one_pass, separate = pinocchio_kinematics(model, model.urdf_path or POWERCUBE_URDF)
    qs = np.random.default_rng(0).uniform(model.limits.lower, model.limits.upper, size=(max(batch, 200), model.n))
    gap = _agree(model, one_pass, qs[:200])
    if gap > AGREEMENT:
        raise RuntimeError(f"{name}: Pinocchio and the model disagree by {gap:.3g}")
    q, rows, qb = qs[0], list(qs[:batch]), qs[:batch]
    fk, jacobian, fk_jacobian = model.fk, model.jacobian, model.fk_jacobian
    single = {"pinocchio one pass": lambda: one_pass(q), "fk_jacobian": lambda: fk_jacobian(q),
              "pinocchio fk; jacobian": lambda: separate(q), "fk + jacobian": lambda: (fk(q), jacobian(q))}
    batched = {"pinocchio looped": lambda: [one_pass(r) for r in rows],
               "fk_jacobian_batch": lambda: model.fk_jacobian_batch(qb)}
    t = compare(single, reference="pinocchio one pass", rounds=rounds, number=number)
    tb = compare(batched, reference="pinocchio looped", rounds=max(3, rounds // 4), number=max(1, number // 1000))
    return {"one_pass": t["fk_jacobian"]["ratio"],
            "separate": t["fk + jacobian"]["median_us"] / t["pinocchio fk; jacobian"]["median_us"],
            "batch": tb["fk_jacobian_batch"]["ratio"],
            "us": {k: v["median_us"] for k, v in t.items()} | {
                f"{k} per posture": v["median_us"] / batch for k, v in tb.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer rounds (noisier)")
    quick = parser.parse_args().quick
    ratios = pinocchio_ratios(rounds=6 if quick else 20, number=500 if quick else 2000)
    print(f"{'arm':<10}{'n':>3}{'fk_jacobian/pin':>17}{'fk+jac/pin 2 calls':>20}{'batch/pin looped':>18}   µs")
    for name, r in ratios.items():
        us = ", ".join(f"{k} {v:.2f}" for k, v in r["us"].items())
        print(f"{name:<10}{load_arm(name).n:>3}{r['one_pass']:>17.2f}{r['separate']:>20.2f}{r['batch']:>18.3f}   {us}")


if __name__ == "__main__":
    main()
