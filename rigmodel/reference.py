"""Pinocchio's kinematics of an arm model's URDF chain: the reference of the tests and of the bench.

Pinocchio (`pip install pin`, the `bench` and `test` extras) reads the same URDF; the joints off the
model's base → tip chain (a gripper's fingers, say) are locked at 0 (`buildReducedModel`), so its
configuration is the model's q.  Its tip frame's pose and its Jacobian in LOCAL_WORLD_ALIGNED
(the tip's linear velocity and the angular velocity in world axes) are then the model's fk and
jacobian; when `base_link` is not the URDF's root both are taken relative to the base frame
(T_base⁻¹ T_tip and Rᵀ_base [J_v; J_ω]: the base does not move with the chain's joints).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from rigmodel.arm import ArmModel

Kinematics = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def pinocchio_kinematics(model: ArmModel, urdf_path: str | Path | None = None) -> tuple[Kinematics, Kinematics]:
    """(one_pass, separate): q ↦ (T_base_tip 4×4, [J_v; J_ω] 6×n) by Pinocchio on the URDF of `model`
    (`urdf_path`, default `model.urdf_path`).  one_pass is `computeFrameJacobian` (which runs the
    forward pass) then `updateFramePlacement`; separate is `framesForwardKinematics` then
    `computeFrameJacobian`.  ImportError without pinocchio; ValueError if its chain is not the model's."""
    import pinocchio as pin

    path = Path(urdf_path or model.urdf_path or "")
    if not path.is_file():
        raise ValueError(f"arm {model.name!r}: no URDF file for Pinocchio ({path})")
    full = pin.buildModelFromUrdf(str(path))
    locked = [j for j in range(1, full.njoints) if full.names[j] not in model.joint_names]
    reduced = pin.buildReducedModel(full, locked, pin.neutral(full))
    if tuple(reduced.names[1:]) != model.joint_names or reduced.nq != model.n:
        raise ValueError(f"{path}: Pinocchio's chain {tuple(reduced.names[1:])} is not the model's {model.joint_names}")
    data, tip = reduced.createData(), reduced.getFrameId(model.tip_link)
    pin.framesForwardKinematics(reduced, data, pin.neutral(reduced))
    base = data.oMf[reduced.getFrameId(model.base_link)].homogeneous.copy()
    frame_jacobian, placement, frames_fk = pin.computeFrameJacobian, pin.updateFramePlacement, pin.framesForwardKinematics
    aligned, poses = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED, data.oMf

    def one_pass(q):
        J = frame_jacobian(reduced, data, q, tip, aligned)
        return placement(reduced, data, tip).homogeneous, J

    def separate(q):
        frames_fk(reduced, data, q)
        return poses[tip].homogeneous, frame_jacobian(reduced, data, q, tip, aligned)

    if np.array_equal(base, np.eye(4)):
        return one_pass, separate
    inverse, R_t = np.linalg.inv(base), base[:3, :3].T
    relative = lambda T, J: (inverse @ T, np.vstack([R_t @ J[:3], R_t @ J[3:]]))
    return (lambda q: relative(*one_pass(q))), (lambda q: relative(*separate(q)))
