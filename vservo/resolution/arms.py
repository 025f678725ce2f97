"""The arm a resolution routine works on: an `ArmModel`, the PowerCube's by default.

`as_arm` also takes the former `rigmodel.kinematics.PowerCube` class (its DH offsets and limits), so
that callers still constructing one keep working while they move to `rigmodel.load_arm`.
"""
from __future__ import annotations

from functools import lru_cache

from rigmodel import DEFAULT_ARM, SHIPPED_ARMS
from rigmodel.arm import ArmModel, from_dh
from rigmodel.kinematics import PowerCube


@lru_cache(maxsize=1)
def default_arm() -> ArmModel:
    """`rigmodel.load_arm(DEFAULT_ARM)`, the paper's PowerCube (built once)."""
    from rigmodel.robots import load_arm

    return load_arm(DEFAULT_ARM)


def as_arm(arm: ArmModel | PowerCube | None = None) -> ArmModel:
    """`arm` as a model: None → the default arm; a `PowerCube` → the default arm with its DH table and
    limits (home clamped into them); an `ArmModel` as it is.  TypeError for anything else."""
    if arm is None:
        return default_arm()
    if isinstance(arm, ArmModel):
        return arm
    if isinstance(arm, PowerCube):
        base = default_arm()
        dh = from_dh(arm.d, arm.a, arm.alpha, limits=arm.limits, home=arm.limits.clamp(base.home))
        return base.replace(origins=dh.origins, limits=arm.limits, home=dh.home)
    raise TypeError(f"arm must be a rigmodel ArmModel (rigmodel.load_arm), got {type(arm).__name__}")


def is_paper_arm(arm: ArmModel) -> bool:
    """Whether `arm` is the paper's PowerCube (the default arm, stated by its DH table), whose critics,
    operating region and figures the project ships."""
    return arm.name == DEFAULT_ARM and arm.urdf_path is None


def robot_argument(arm: ArmModel) -> str:
    """What names `arm` on the command line (--robot): its shipped name, else its URDF file."""
    return arm.name if arm.name in SHIPPED_ARMS or arm.urdf_path is None else str(arm.urdf_path)
