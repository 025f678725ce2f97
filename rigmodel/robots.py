"""The shipped arms by name, and `load_arm` (a shipped name or a URDF path).

| name        | model (pybullet_data file)            | base → tip                        | camera  | target (m)   |
|-------------|---------------------------------------|-----------------------------------|---------|--------------|
| `powercube` | the paper's Table I (standard DH)     | base_link → flange                | 0.050 m | (0.45, 0, 0) |
| `panda`     | `franka_panda/panda.urdf`             | panda_link0 → panda_hand          | 0.116 m | (0.50, 0, 0) |
| `iiwa14`    | `kuka_iiwa/model.urdf`                | lbr_iiwa_link_0 → lbr_iiwa_link_7 | 0.095 m | (0.55, 0, 0) |
| `xarm6`     | `xarm/xarm6_robot.urdf` (6 joints)    | link_base → link6                 | 0.050 m | (0.35, 0, 0) |

Every arm carries the camera the same way (`hand_eye` = `rigmodel.frames.DEFAULT_HAND_EYE` moved to
the offset along the tool z): on the tool axis, looking along it, 5 cm in front of the tip link's own
geometry: the PowerCube's flange, the iiwa's media flange face (0.045 m), the xArm's flange face, the
Panda hand's face (0.066 m, which puts the camera 4 mm past the closed fingertips).  At `home` the
camera is 0.10 m straight above the target (optical axis −z_base, image x along +y_base, as the
simulator's `DEFAULT_TARGET_POSE` for the PowerCube); home postures are elbow-up, found by
`ArmModel.inverse_kinematics` and given to 0.01° (the camera within 0.1 mm, the axis within 0.01°).

Joint limits are the makers' published ones (position, velocity and, where published, acceleration),
each within its URDF's limits.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigmodel import DEFAULT_ARM
from rigmodel.arm import ArmModel, from_dh, from_urdf
from rigmodel.frames import DEFAULT_HAND_EYE
from rigmodel.kinematics import TABLE_I_ALPHA, TABLE_I_D, JointLimits

#: The camera axes at home in the base frame: x along +y_base, y along +x_base, z (optical) along −z_base.
_CAMERA_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: The camera is this far above the target at home (m).
CAMERA_HEIGHT = 0.10


@dataclass(frozen=True)
class ShippedArm:
    """What a shipped name stands for: the URDF (under pybullet_data; None for a DH model), the chain and
    its joints, the published limits, home (degrees), the camera offset along the tool z (m) and the
    target point (base frame, m)."""

    urdf: str | None
    base_link: str
    tip_link: str
    joint_names: tuple[str, ...]
    limits: JointLimits
    home_deg: tuple[float, ...]
    camera_offset: float
    target: tuple[float, float, float]


def hand_eye(offset: float) -> np.ndarray:
    """T_tip_camera: `DEFAULT_HAND_EYE`'s rotation (x_c = y_tool, y_c = −x_tool, z_c = z_tool), `offset` m along z."""
    T = DEFAULT_HAND_EYE.copy()
    T[2, 3] = offset
    return T


def target_pose(point) -> np.ndarray:
    """T_base_target at `point`: z up, x along +y_base (the camera's x at home), as the simulator's target."""
    T = np.eye(4)
    T[:3, :3] = _CAMERA_DOWN @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = point
    return T


def _names(prefix: str, n: int, first: int = 1) -> tuple[str, ...]:
    return tuple(f"{prefix}{i}" for i in range(first, first + n))


_deg = np.radians
SHIPPED: dict[str, ShippedArm] = {
    # The paper's arm: PowerCube PR/PW modules with its links (rigmodel.kinematics.JointLimits(), HOME).
    "powercube": ShippedArm(None, "base_link", "flange", _names("joint", 7), JointLimits(),
                            (0.0, 35.70, 0.0, 89.19, 0.0, 55.11, 0.0), 0.05, (0.45, 0.0, 0.0)),
    # Franka Emika, "Robot and interface specifications" (FCI documentation, Panda): q_min/q_max,
    # dq_max (rad/s) and ddq_max (rad/s²) per joint.
    "panda": ShippedArm(
        "franka_panda/panda.urdf", "panda_link0", "panda_hand", _names("panda_joint", 7),
        JointLimits(lower=[-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973],
                    upper=[2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973],
                    max_velocity=[2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100],
                    max_acceleration=[15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]),
        (0.0, 13.77, 0.0, -137.55, 0.0, 151.32, -135.0), 0.116, (0.50, 0.0, 0.0)),
    # KUKA, "LBR iiwa 7 R800, LBR iiwa 14 R820" specification, LBR iiwa 14 R820: axis ranges
    # ±170/120/170/120/170/120/175°, speeds 85/85/100/75/130/135/135 °/s; no acceleration published.
    "iiwa14": ShippedArm(
        "kuka_iiwa/model.urdf", "lbr_iiwa_link_0", "lbr_iiwa_link_7", _names("lbr_iiwa_joint_", 7),
        JointLimits(lower=-_deg([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0]),
                    upper=_deg([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0]),
                    max_velocity=_deg([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])),
        (0.0, 52.91, 0.0, -94.58, 0.0, 32.51, 0.0), 0.095, (0.55, 0.0, 0.0)),
    # UFactory, xArm 6 specifications: J1 ±360°, J2 −118..120°, J3 −225..11°, J4 ±360°, J5 −97..180°,
    # J6 ±360°, joint speed 180°/s; no acceleration published.  The ranges in radians as UFactory's own
    # xarm_description rounds them (its URDF is the simulator's; −118° = −2.05949 lies 0.0005 rad past it).
    "xarm6": ShippedArm(
        "xarm/xarm6_robot.urdf", "link_base", "link6", _names("joint", 6),
        JointLimits(lower=[-2 * np.pi, -2.059, -3.927, -2 * np.pi, -1.69297, -2 * np.pi],
                    upper=[2 * np.pi, 2.0944, 0.19198, 2 * np.pi, np.pi, 2 * np.pi],
                    max_velocity=_deg([180.0] * 6)),
        (0.0, 6.59, -26.25, 0.0, 19.66, 180.0), 0.05, (0.35, 0.0, 0.0)),
}


def shipped_urdf(name: str) -> Path | None:
    """The URDF file of a shipped arm (from pybullet_data), None for the DH-stated PowerCube."""
    relative = SHIPPED[name].urdf
    if relative is None:
        return None
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / relative


def load_arm(spec: str | Path = DEFAULT_ARM, base_link: str | None = None, tip_link: str | None = None) -> ArmModel:
    """The arm model of `spec`: a shipped name (`SHIPPED`) or a URDF path.

    For a URDF, base_link defaults to the root link and tip_link to the end of the only serial chain
    (`rigmodel.arm.from_urdf`).  A shipped URDF arm may be cut at other links: its published limits
    and home still apply to the joints it lists (the URDF's limits and 0 to others), while the camera
    mount and the target are kept only for its own chain.
    """
    name = str(spec)
    if name not in SHIPPED:
        if not Path(name).is_file():
            raise FileNotFoundError(f"arm {name!r} is neither a shipped arm ({', '.join(SHIPPED)}) nor a URDF file")
        return from_urdf(name, base_link, tip_link)
    arm = SHIPPED[name]
    if arm.urdf is None:
        if base_link not in (None, arm.base_link) or tip_link not in (None, arm.tip_link):
            raise ValueError(f"arm {name!r} is stated by its DH table: its chain is {arm.base_link} → {arm.tip_link}")
        return from_dh(TABLE_I_D, np.zeros(len(TABLE_I_D)), TABLE_I_ALPHA, limits=arm.limits,
                       home=np.radians(arm.home_deg), name=name, joint_names=arm.joint_names, **_mount(arm))
    model = from_urdf(shipped_urdf(name), base_link or arm.base_link, tip_link or arm.tip_link, name=name)
    return _published(model, arm)


def _mount(arm: ShippedArm) -> dict:
    """The shipped chain's fields of a model: its links, camera mount and target."""
    return dict(base_link=arm.base_link, tip_link=arm.tip_link, hand_eye=hand_eye(arm.camera_offset),
                target_pose=target_pose(arm.target))


def _published(model: ArmModel, arm: ShippedArm) -> ArmModel:
    """`model` with the shipped arm's limits and home for the joints it lists, and its camera and target
    when the chain is the shipped one."""
    rows = [arm.joint_names.index(j) if j in arm.joint_names else None for j in model.joint_names]
    pick = lambda published, own: np.array([own[k] if r is None else published[r] for k, r in enumerate(rows)])
    lim, acc = model.limits, arm.limits.max_acceleration
    limits = JointLimits(pick(arm.limits.lower, lim.lower), pick(arm.limits.upper, lim.upper),
                         pick(arm.limits.max_velocity, lim.max_velocity),
                         None if acc is None or None in rows else pick(acc, acc))
    home = limits.clamp(pick(np.radians(arm.home_deg), np.zeros(model.n)))
    own_chain = (model.base_link, model.tip_link) == (arm.base_link, arm.tip_link)
    return model.replace(limits=limits, home=home, **(_mount(arm) if own_chain else {}))
