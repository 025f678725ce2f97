"""Bench section "kinematics": an arm model's fk/Jacobian against the numpy chain product and Pinocchio.

Timed interleaved in one process (`vservo.bench.timing.compare`, medians of rounds):
- one posture: `fk_jacobian(q)`, `fk(q)` + `jacobian(q)`, the numpy reference (`chain_frames` +
  `jacobian_from_chain`), and Pinocchio: one pass (`computeFrameJacobian` in LOCAL_WORLD_ALIGNED,
  then `updateFramePlacement`) and separate calls (`framesForwardKinematics`, then
  `computeFrameJacobian`);
- batched, N postures: `fk_jacobian_batch`, `fk_batch` + `jacobian_batch`, the numpy reference
  (the same products over the batch), and Pinocchio's one pass looped over the rows (prepared row vectors,
  results kept in a list, not packed into arrays).
Pinocchio (`pip install pin`, optional) reads the model's URDF (the PowerCube's: the one `hal.sim.urdf`
generates; `rigmodel.reference.pinocchio_kinematics`); its tip pose and Jacobian must agree with ours
(`AGREEMENT` on random postures) before anything
is timed.  Targets: one posture, fk_jacobian ≤ 2 × Pinocchio's one pass; batched, faster per
posture than Pinocchio looped.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from rigmodel.arm import ArmModel
from rigmodel.kinematics import rotation_exp
from vservo.bench.timing import compare, format_table
from vservo.resolution.arms import as_arm

logger = logging.getLogger(__name__)

#: Largest |difference| allowed between Pinocchio's and our tip pose and Jacobian.
AGREEMENT = 1e-12
TARGET_ONE_POSTURE, TARGET_BATCH = 2.0, 1.0
BATCH_SIZES = (1_000, 100_000)


def pinocchio_kinematics(arm: ArmModel | None = None):
    """(one_pass, separate): callables q ↦ (T_base_tip 4×4, [J_v; J_ω] 6×n in the base frame) by Pinocchio
    on the arm's URDF (a DH model's: `hal.sim.urdf.generate_urdf`, written to a temporary file).  Raises
    ImportError without pinocchio."""
    from rigmodel.reference import pinocchio_kinematics as reference

    arm = as_arm(arm)
    if arm.urdf_path is not None:
        return reference(arm)
    import tempfile

    from hal.sim.urdf import generate_urdf
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / f"{arm.name}.urdf"
        path.write_text(generate_urdf(arm))
        return reference(arm, path)


def chain_frames(arm: ArmModel, q: np.ndarray) -> np.ndarray:
    """The joint frames F_i = O_0 R(a_1, q_1) O_1 ⋯ O_{i−1} (joint i at F_i's origin, axis F_i a_i) and the tip
    O_0 ⋯ R(a_n, q_n) O_n, for postures q (N, n): (N, n + 1, 4, 4), by plain numpy 4×4 products."""
    q = np.atleast_2d(q)
    turn = np.tile(np.eye(4), (len(q), arm.n, 1, 1))
    turn[..., :3, :3] = rotation_exp(q[..., None] * arm.axes)
    frames = np.empty((len(q), arm.n + 1, 4, 4))
    F = np.broadcast_to(arm.origins[0], (len(q), 4, 4))
    for i in range(arm.n):
        frames[:, i] = F
        F = F @ turn[:, i] @ arm.origins[i + 1]
    frames[:, arm.n] = F
    return frames


def jacobian_from_chain(arm: ArmModel, frames: np.ndarray) -> np.ndarray:
    """[J_v; J_ω] (N, 6, n) from `chain_frames`: column i is [z_i × (p_tip − p_i); z_i], z_i = R_i a_i."""
    z = np.einsum("nijk,ik->nij", frames[:, :-1, :3, :3], arm.axes)
    jv = np.cross(z, frames[:, -1:, :3, 3] - frames[:, :-1, :3, 3])
    return np.concatenate([np.swapaxes(jv, 1, 2), np.swapaxes(z, 1, 2)], axis=1)


def _reference(arm: ArmModel, q):
    frames = chain_frames(arm, q)
    return frames[0, -1], jacobian_from_chain(arm, frames)[0]


def _reference_batch(arm: ArmModel, q):
    frames = chain_frames(arm, q)
    return frames[:, -1], jacobian_from_chain(arm, frames)


def _disagreement(arm: ArmModel, one_pass, q) -> dict[str, float]:
    T, J = arm.fk_jacobian_batch(q)
    gaps = {"pose": 0.0, "jacobian": 0.0}
    for k, qk in enumerate(q):
        Tp, Jp = one_pass(qk)
        gaps["pose"] = max(gaps["pose"], float(np.abs(Tp - T[k]).max()))
        gaps["jacobian"] = max(gaps["jacobian"], float(np.abs(Jp - J[k]).max()))
    return gaps


def run(quick: bool, arm=None):
    arm = as_arm(arm)
    rng = np.random.default_rng(0)
    q_all = rng.uniform(arm.limits.lower, arm.limits.upper, size=(max(BATCH_SIZES), arm.n))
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
            raise RuntimeError(f"Pinocchio and rigmodel disagree on the tip of {arm.name}: {gaps} (allowed {AGREEMENT:g})")
        lines.append(f"Pinocchio {pinocchio.__version__} agrees on 200 postures: |ΔT| ≤ {gaps['pose']:.1e}, "
                     f"|ΔJ| ≤ {gaps['jacobian']:.1e}")
    else:
        lines.append("Pinocchio: missing (pip install pin): ours and the numpy reference only")

    fk, jacobian, fk_jacobian = arm.fk, arm.jacobian, arm.fk_jacobian
    single = {"fk_jacobian": lambda: fk_jacobian(q), "fk + jacobian": lambda: (fk(q), jacobian(q)),
              "numpy chain_frames": lambda: _reference(arm, q)}
    if pinocchio:
        single = {"pinocchio one pass": lambda: one_pass(q), "pinocchio fk; jacobian": lambda: separate(q), **single}
    reference = "pinocchio one pass" if pinocchio else "numpy chain_frames"
    rows = compare(single, reference=reference, rounds=8 if quick else 30, number=100 if quick else 500)
    result["one_posture"] = {"rows": rows}
    lines.append(format_table(f"{arm.name}, one posture, tip pose + Jacobian (µs per call):", rows, reference))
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
                 "numpy chain_frames batch": lambda qb=qb: _reference_batch(arm, qb)}
        if pinocchio:
            batch = {"pinocchio looped": lambda rows_b=rows_b: [one_pass(r) for r in rows_b], **batch}
        reference = "pinocchio looped" if pinocchio else "numpy chain_frames batch"
        timed = compare(batch, reference=reference, rounds=3 if quick else (15 if n < 10_000 else 5),
                        number=1 if n >= 10_000 else (2 if quick else 10))
        per_posture = {name: {"median_us": r["median_us"] / n, "ratio": r["ratio"]} for name, r in timed.items()}
        entry = {"rows": per_posture}
        lines.append(format_table(f"{arm.name}, {n} postures, tip poses + Jacobians (µs per posture):", per_posture, reference))
        if pinocchio:
            ratio = per_posture["fk_jacobian_batch"]["ratio"]
            entry.update(fk_jacobian_batch_per_pinocchio=ratio, meets=ratio < TARGET_BATCH)
            lines.append(f"  fk_jacobian_batch / pinocchio looped = {ratio:.3f} (target < {TARGET_BATCH:g}): "
                         f"{'pass' if ratio < TARGET_BATCH else 'FAIL'}")
        result["batch"][str(n)] = entry
    result["met"] = (result["one_posture"]["meets"] and all(e["meets"] for e in result["batch"].values())
                     if pinocchio else None)
    return result, "\n".join(lines)
