"""Bench section "kinematics": the public fk/Jacobian against the numpy DH product and Pinocchio.

Timed interleaved in one process (`vservo.bench.timing.compare`, medians of rounds):
- one posture: `fk_jacobian(q)`, `fk(q)` + `jacobian(q)`, the numpy reference (`link_frames` +
  `jacobian_from_frames`), and Pinocchio: one pass (`computeFrameJacobian` in LOCAL_WORLD_ALIGNED,
  then `updateFramePlacement`) and separate calls (`framesForwardKinematics`, then
  `computeFrameJacobian`);
- batched, N postures: `fk_jacobian_batch`, `fk_batch` + `jacobian_batch`, the numpy reference
  (`link_frames_batch`), and Pinocchio's one pass looped over the rows (prepared row vectors,
  results kept in a list, not packed into arrays).
Pinocchio (`pip install pin`, optional) gets the same arm from the URDF `hal.sim.urdf` generates;
its flange pose and Jacobian must agree with ours (`AGREEMENT` on random postures) before anything
is timed.  Targets: one posture, fk_jacobian ≤ 2 × Pinocchio's one pass; batched, faster per
posture than Pinocchio looped.
"""
from __future__ import annotations

import logging

import numpy as np

from hal.sim.urdf import generate_urdf
from rigmodel.kinematics import PowerCube, jacobian_from_frames
from vservo.bench.timing import compare, format_table

logger = logging.getLogger(__name__)

#: Largest |difference| allowed between Pinocchio's and our flange pose and Jacobian.
AGREEMENT = 1e-12
TARGET_ONE_POSTURE, TARGET_BATCH = 2.0, 1.0
BATCH_SIZES = (1_000, 100_000)


def pinocchio_kinematics(arm: PowerCube):
    """(one_pass, separate): callables q ↦ (T_0_flange 4×4, [J_v; J_ω] 6×7 in the base frame) on
    Pinocchio's model of `arm` (from `generate_urdf(arm)`, frame "flange").  Raises ImportError
    without pinocchio."""
    import pinocchio as pin

    model = pin.buildModelFromXML(generate_urdf(arm))
    if model.nq != 7:
        raise RuntimeError(f"Pinocchio model of the URDF has {model.nq} coordinates, expected 7")
    data, flange = model.createData(), model.getFrameId("flange")
    frame_jacobian, placement, frames_fk = pin.computeFrameJacobian, pin.updateFramePlacement, pin.framesForwardKinematics
    aligned = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
    poses = data.oMf

    def one_pass(q):
        J = frame_jacobian(model, data, q, flange, aligned)  # runs the forward pass itself
        return placement(model, data, flange).homogeneous, J

    def separate(q):
        frames_fk(model, data, q)
        return poses[flange].homogeneous, frame_jacobian(model, data, q, flange, aligned)

    return one_pass, separate


def _reference(arm: PowerCube, q):
    frames = arm.link_frames(q)
    return frames[-1], jacobian_from_frames(frames)


def _reference_batch(arm: PowerCube, q):
    frames = arm.link_frames_batch(q)
    return frames[:, -1], jacobian_from_frames(frames)


def _disagreement(arm: PowerCube, one_pass, q) -> dict[str, float]:
    T, J = arm.fk_jacobian_batch(q)
    gaps = {"pose": 0.0, "jacobian": 0.0}
    for k, qk in enumerate(q):
        Tp, Jp = one_pass(qk)
        gaps["pose"] = max(gaps["pose"], float(np.abs(Tp - T[k]).max()))
        gaps["jacobian"] = max(gaps["jacobian"], float(np.abs(Jp - J[k]).max()))
    return gaps


def run(quick: bool):
    arm = PowerCube()
    rng = np.random.default_rng(0)
    q_all = rng.uniform(arm.limits.lower, arm.limits.upper, size=(max(BATCH_SIZES), 7))
    q = q_all[0]
    try:
        import pinocchio
        one_pass, separate = pinocchio_kinematics(arm)
    except ImportError:
        logger.warning("kinematics bench: pinocchio is not importable (pip install pin); timing ours only")
        pinocchio, one_pass = None, None
    result = {"pinocchio": pinocchio.__version__ if pinocchio else None}
    lines = []
    if pinocchio:
        gaps = _disagreement(arm, one_pass, q_all[:200])
        result["disagreement"] = gaps
        if max(gaps.values()) > AGREEMENT:
            raise RuntimeError(f"Pinocchio and rigmodel disagree on the flange: {gaps} (allowed {AGREEMENT:g})")
        lines.append(f"Pinocchio {pinocchio.__version__} agrees on 200 postures: |ΔT| ≤ {gaps['pose']:.1e}, "
                     f"|ΔJ| ≤ {gaps['jacobian']:.1e}")
    else:
        lines.append("Pinocchio: missing (pip install pin): ours and the numpy reference only")

    fk, jacobian, fk_jacobian = arm.fk, arm.jacobian, arm.fk_jacobian
    single = {"fk_jacobian": lambda: fk_jacobian(q), "fk + jacobian": lambda: (fk(q), jacobian(q)),
              "numpy link_frames": lambda: _reference(arm, q)}
    if pinocchio:
        single = {"pinocchio one pass": lambda: one_pass(q), "pinocchio fk; jacobian": lambda: separate(q), **single}
    reference = "pinocchio one pass" if pinocchio else "numpy link_frames"
    rows = compare(single, reference=reference, rounds=8 if quick else 30, number=100 if quick else 500)
    result["one_posture"] = {"rows": rows}
    lines.append(format_table("one posture, flange pose + Jacobian (µs per call):", rows, reference))
    if pinocchio:
        ratio = rows["fk_jacobian"]["ratio"]
        result["one_posture"].update(fk_jacobian_per_pinocchio=ratio, meets=ratio <= TARGET_ONE_POSTURE,
                                     fk_plus_jacobian_per_pinocchio=rows["fk + jacobian"]["ratio"])
        lines.append(f"  fk_jacobian / pinocchio one pass = {ratio:.2f} (target ≤ {TARGET_ONE_POSTURE:g}): "
                     f"{'pass' if ratio <= TARGET_ONE_POSTURE else 'FAIL'}")

    result["batch"] = {}
    for n in BATCH_SIZES:
        qb = q_all[:n]
        rows_b = list(qb)
        batch = {"fk_jacobian_batch": lambda qb=qb: arm.fk_jacobian_batch(qb),
                 "fk_batch+jacobian_batch": lambda qb=qb: (arm.fk_batch(qb), arm.jacobian_batch(qb)),
                 "numpy link_frames_batch": lambda qb=qb: _reference_batch(arm, qb)}
        if pinocchio:
            batch = {"pinocchio looped": lambda rows_b=rows_b: [one_pass(r) for r in rows_b], **batch}
        reference = "pinocchio looped" if pinocchio else "numpy link_frames_batch"
        timed = compare(batch, reference=reference, rounds=3 if quick else (15 if n < 10_000 else 5),
                        number=1 if n >= 10_000 else (2 if quick else 10))
        per_posture = {name: {"median_us": r["median_us"] / n, "ratio": r["ratio"]} for name, r in timed.items()}
        entry = {"rows": per_posture}
        lines.append(format_table(f"{n} postures, flange poses + Jacobians (µs per posture):", per_posture, reference))
        if pinocchio:
            ratio = per_posture["fk_jacobian_batch"]["ratio"]
            entry.update(fk_jacobian_batch_per_pinocchio=ratio, meets=ratio < TARGET_BATCH)
            lines.append(f"  fk_jacobian_batch / pinocchio looped = {ratio:.3f} (target < {TARGET_BATCH:g}): "
                         f"{'pass' if ratio < TARGET_BATCH else 'FAIL'}")
        result["batch"][str(n)] = entry
    result["met"] = (result["one_posture"]["meets"] and all(e["meets"] for e in result["batch"].values())
                     if pinocchio else None)
    return result, "\n".join(lines)
