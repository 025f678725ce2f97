"""URDF of the PowerCube arm generated from its DH model (`rigmodel.load_arm("powercube")`).

Standard DH gives T_0_7 = Π Rz(θ_i)·Tz(d_i)·Rx(α_i) (a_i = 0).  A URDF joint places its
child at parent · origin · Rot(axis, q), i.e. the variable rotation comes *after* the
fixed part, so the URDF frame of `link{i}` is taken as the DH frame i−1 turned by θ_i:

    F'_1 = Rz(θ1),    F'_i = F'_{i−1} · [Tz(d_{i−1}) Rx(α_{i−1})] · Rz(θ_i),

joint i has origin Tz(d_{i−1}) Rx(α_{i−1}) (identity for i = 1) and axis z.  Then
`flange` = F'_7 · Tz(d7) Rx(α7) is exactly the DH flange frame T_0_7, and `camera` =
flange · T_flange_camera (default the model's mount, `ArmModel.hand_eye`; OpenCV camera axes:
x right, y down, z forward).  The DH rows are read back from the model's fixed transforms:
O_i = Tz(d_i) Rx(α_i), so d_i = O_i[2, 3] and α_i = atan2(O_i[2, 1], O_i[2, 2]) (exact for Table I).
Arms stated by a URDF are simulated from their own file (`hal.sim.scene`), not generated.

Geometry (PowerCube-like, visual = collision): a link with d_i > 0 is a rotary module
(box) at its joint plus a tube of length d_i along its z; a link with d_i = 0 is a pivot
module, a cylinder along its joint axis.  Masses are of the order of the real modules;
inertias are those of the solid cylinder/box that carries the mass (about its centre).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING
from xml.sax.saxutils import quoteattr

import numpy as np

from rigmodel.frames import check_transform

if TYPE_CHECKING:
    from rigmodel.arm import ArmModel

#: Link names in URDF (and pybullet link index) order after the base.
LINK_NAMES = ("link1", "link2", "link3", "link4", "link5", "link6", "link7", "flange", "camera")
FLANGE_LINK = LINK_NAMES.index("flange")   # pybullet link index 7
CAMERA_LINK = LINK_NAMES.index("camera")   # pybullet link index 8
#: The generated URDF's root link and joints, whatever the DH model names its own.
BASE_LINK = "base_link"
JOINT_NAMES = tuple(f"joint{i}" for i in range(1, 8))

# Module sizes (m) and masses (kg), proximal to distal, PowerCube PR/PW-like.
_MODULE_SIZE = (0.11, 0.11, 0.09, 0.09, 0.07, 0.07, 0.06)
_TUBE_RADIUS = (0.040, None, 0.035, None, 0.030, None, 0.025)
_MASS = (3.5, 3.0, 2.5, 2.0, 1.5, 1.2, 0.8)
_EFFORT = (220.0, 220.0, 110.0, 110.0, 40.0, 40.0, 20.0)  # N·m
_GRIPPER = dict(radius=0.03, length=0.04, mass=0.4)         # body between flange and camera
_BASE = dict(radius=0.08, height=0.06, mass=5.0)

_COLOURS = {"module": (0.2, 0.2, 0.22, 1.0), "tube": (0.55, 0.58, 0.62, 1.0)}


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a proper rotation."""
    pitch = math.asin(-max(-1.0, min(1.0, R[2, 0])))
    if abs(math.cos(pitch)) < 1e-12:  # gimbal lock: put the whole turn in yaw
        return 0.0, pitch, math.atan2(-R[0, 1], R[1, 1])
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def _num(*values) -> str:
    """Space-separated shortest round-trip decimal forms of the values (exact doubles)."""
    return " ".join(repr(float(v)) for v in values)


def _origin(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> str:
    return f'<origin xyz="{_num(*xyz)}" rpy="{_num(*rpy)}"/>'


def _cylinder_inertia(m, r, h):
    ixx = m * (3 * r * r + h * h) / 12.0
    return ixx, ixx, m * r * r / 2.0


def _inertial(mass, com, diag) -> str:
    ixx, iyy, izz = diag
    return (f'<inertial>{_origin(com)}<mass value="{_num(mass)}"/>'
            f'<inertia ixx="{_num(ixx)}" ixy="0" ixz="0" iyy="{_num(iyy)}" iyz="0" izz="{_num(izz)}"/></inertial>')


def _shape(geometry: str, xyz, colour: str) -> str:
    """The same geometry as visual and collision; colour is a key of _COLOURS."""
    c = _num(*_COLOURS[colour])
    return (f"<visual>{_origin(xyz)}<geometry>{geometry}</geometry>"
            f'<material name="{colour}"><color rgba="{c}"/></material></visual>'
            f"<collision>{_origin(xyz)}<geometry>{geometry}</geometry></collision>")


def _cyl(r, h):
    return f'<cylinder radius="{_num(r)}" length="{_num(h)}"/>'


def _box(sx, sy, sz):
    return f'<box size="{_num(sx)} {_num(sy)} {_num(sz)}"/>'


def _link_body(i: int, d: float) -> tuple[str, str]:
    """(shapes, inertial) of arm link i (0-based) with DH offset d."""
    s, m = _MODULE_SIZE[i], _MASS[i]
    if d > 0.0:  # rotary module at the joint + tube to the next joint
        r = _TUBE_RADIUS[i]
        shapes = _shape(_box(s, s, s), (0.0, 0.0, s / 2), "module") + _shape(_cyl(r, d), (0.0, 0.0, d / 2), "tube")
        return shapes, _inertial(m, (0.0, 0.0, d / 2), _cylinder_inertia(m, r, d))
    # pivot module: a cylinder along the joint axis, centred on it
    shapes = _shape(_cyl(s / 2, 1.1 * s), (0.0, 0.0, 0.0), "module")
    return shapes, _inertial(m, (0.0, 0.0, 0.0), _cylinder_inertia(m, s / 2, 1.1 * s))


def _dh_rows(arm: ArmModel) -> tuple[np.ndarray, np.ndarray]:
    """(d, α) of the 7 rows of a DH model with a_i = 0 whose O_i are Tz(d_i) Rx(α_i) (module doc);
    ValueError for any other model."""
    rows = arm.origins[1:]
    d, alpha = rows[:, 2, 3], np.arctan2(rows[:, 2, 1], rows[:, 2, 2])
    rebuilt = np.array([[[1.0, 0.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a), 0.0],
                         [0.0, math.sin(a), math.cos(a), z], [0.0, 0.0, 0.0, 1.0]] for z, a in zip(d, alpha, strict=True)])
    pure = (arm.n == len(_MASS) and np.array_equal(arm.origins[0], np.eye(4))
            and np.allclose(rows, rebuilt, atol=1e-12, rtol=0)
            and np.array_equal(arm.axes, np.tile([0.0, 0.0, 1.0], (arm.n, 1))))
    if arm.urdf_path is not None or not pure:
        raise ValueError(f"generate_urdf: arm {arm.name!r} is not a 7-joint DH model with a_i = 0 (the PowerCube's "
                         "form); an arm stated by a URDF is simulated from its own file")
    return d, alpha


def generate_urdf(arm: ArmModel | None = None, hand_eye=None, name: str = "powercube") -> str:
    """URDF text of the DH model `arm` (default `load_arm("powercube")`) with a flange and a camera link
    `hand_eye` (default the model's mount) from it (see module doc)."""
    if arm is None:
        from rigmodel.robots import load_arm
        arm = load_arm("powercube")
    hand_eye = check_transform(arm.hand_eye if hand_eye is None else hand_eye, "hand-eye transform T_flange_camera")
    d, alpha = _dh_rows(arm)
    lim = arm.limits
    b = _BASE
    parts = [f'<?xml version="1.0"?>\n<robot name={quoteattr(name)}>',
             f'<link name="{BASE_LINK}">{_shape(_cyl(b["radius"], b["height"]), (0.0, 0.0, b["height"] / 2), "module")}'
             f'{_inertial(b["mass"], (0.0, 0.0, 0.0), _cylinder_inertia(b["mass"], b["radius"], b["height"]))}</link>']
    parent = BASE_LINK
    for i in range(arm.n):
        shapes, inertial = _link_body(i, float(d[i]))
        xyz = (0.0, 0.0, float(d[i - 1])) if i else (0.0, 0.0, 0.0)
        rpy = (float(alpha[i - 1]), 0.0, 0.0) if i else (0.0, 0.0, 0.0)
        child = LINK_NAMES[i]
        parts.append(f'<link name="{child}">{shapes}{inertial}</link>')
        parts.append(f'<joint name="{JOINT_NAMES[i]}" type="revolute"><parent link="{parent}"/><child link="{child}"/>'
                     f'{_origin(xyz, rpy)}<axis xyz="0 0 1"/>'
                     f'<limit lower="{_num(lim.lower[i])}" upper="{_num(lim.upper[i])}" effort="{_num(_EFFORT[i])}" '
                     f'velocity="{_num(lim.max_velocity[i])}"/><dynamics damping="0.5" friction="0.0"/></joint>')
        parent = child
    g = _GRIPPER
    centre = (0.0, 0.0, g["length"] / 2)
    inertia = _cylinder_inertia(g["mass"], g["radius"], g["length"])
    parts.append(f'<link name="flange">{_shape(_cyl(g["radius"], g["length"]), centre, "tube")}'
                 f'{_inertial(g["mass"], centre, inertia)}</link>')
    parts.append(f'<joint name="flange_joint" type="fixed"><parent link="link7"/><child link="flange"/>'
                 f'{_origin((0.0, 0.0, float(d[6])), (float(alpha[6]), 0.0, 0.0))}</joint>')
    parts.append(f'<link name="camera">{_inertial(0.05, (0.0, 0.0, 0.0), (1e-5, 1e-5, 1e-5))}</link>')
    parts.append(f'<joint name="camera_joint" type="fixed"><parent link="flange"/><child link="camera"/>'
                 f'{_origin(hand_eye[:3, 3], _rpy(hand_eye[:3, :3]))}</joint>')
    parts.append("</robot>\n")
    return "\n".join(parts)


def write_urdf(path, arm: ArmModel | None = None, hand_eye=None) -> Path:
    """Write `generate_urdf(arm, hand_eye)` to path (its folder must exist); returns the path."""
    path = Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"{path}: folder {path.parent} does not exist")
    path.write_text(generate_urdf(arm, hand_eye))
    return path
