"""Arm models of any serial chain of revolute joints: `ArmModel`, built from a DH table (`from_dh`) or
from a URDF (`from_urdf`); `rigmodel.robots.load_arm` gives the shipped arms by name.

A model states the tip pose in the base frame as

    T_base_tip(q) = O_0 · R(a_1, q_1) · O_1 · R(a_2, q_2) ⋯ R(a_n, q_n) · O_n,

O_i fixed 4×4 transforms (fixed joints folded in), a_i unit joint axes, R(a, q) the turn by q about a.
`fk`, `jacobian` ([J_v; J_ω], 6×n, the tip's linear and angular velocity in base-frame axes) and
their batched forms run the compiled chain of `rigmodel.chain`, one code path for every model.

URDF (parsed by yourdfpy, geometry not loaded): a joint places its child at parent · origin · R(axis, q).
The model is the path of joints from `base_link` (default: the root link) down to `tip_link`
(default: the end of the only serial chain; several ends, e.g. a gripper's fingers, are refused
with their names); joints off that path are ignored.  Refused, naming the joint: prismatic, planar,
floating and mimic joints on the path, and continuous joints (no position limits: give the joint
`type="revolute"` with its real `<limit lower upper>`); also refused: a revolute joint without
lower < upper or a positive velocity limit, a zero axis, and fewer than `MIN_JOINTS` joints.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigmodel.chain import NO_JACOBIAN, NO_POSE, NOT_FINITE, WRONG_LENGTH, canonical_chain, chain_pose_batch_into, chain_pose_into
from rigmodel.frames import DEFAULT_HAND_EYE, check_transform
from rigmodel.kinematics import JointLimits, PoseBatches, damped_inverse_kinematics

#: The fewest joints a model may have: the arms of this project are redundant or at least 6-DOF.
MIN_JOINTS = 6
#: Largest |‖a‖ − 1| of a joint axis as given (URDF axes are normalised on reading).
_UNIT_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class ArmModel(PoseBatches):
    """A serial revolute arm: T_base_tip(q) = O_0 · R(a_1, q_1) · O_1 ⋯ R(a_n, q_n) · O_n (module doc).

    `origins` (n + 1, 4, 4) are the O_i, `axes` (n, 3) the unit a_i, `limits` n-joint `JointLimits`,
    `home` (n,) a posture within them.  `hand_eye` is T_tip_camera (the camera mount used with this
    arm) and `target_pose` T_base_target, the target the camera looks down at from `home` (None if not
    stated).  `urdf_path` is the file the model was read from (None for a DH model).  Derived: `n`, the
    number of joints, and `chain`, the compiled kernels' form of the arm (`rigmodel.chain.canonical_chain`).
    """

    name: str
    joint_names: tuple[str, ...]
    origins: np.ndarray
    axes: np.ndarray
    limits: JointLimits
    home: np.ndarray
    base_link: str = "base"
    tip_link: str = "tip"
    urdf_path: Path | None = None
    hand_eye: np.ndarray = field(default_factory=lambda: DEFAULT_HAND_EYE.copy())
    target_pose: np.ndarray | None = None
    chain: np.ndarray = field(init=False, repr=False)
    n: int = field(init=False, repr=False)

    def __post_init__(self):
        n = len(self.joint_names)
        who = f"arm {self.name!r}" + (f" ({self.urdf_path})" if self.urdf_path else "")
        origins = np.array(self.origins, dtype=float)
        axes = np.array(self.axes, dtype=float)
        if n < MIN_JOINTS:
            raise ValueError(f"{who}: {n} revolute joints between {self.base_link!r} and "
                             f"{self.tip_link!r}; a model needs at least {MIN_JOINTS}")
        if origins.shape != (n + 1, 4, 4) or axes.shape != (n, 3):
            raise ValueError(f"{who}: {n} joints need origins (n + 1, 4, 4) and axes (n, 3), "
                             f"got {origins.shape} and {axes.shape}")
        for i, origin in enumerate(origins):
            check_transform(origin, f"{who}: origin O_{i}")
        bad = np.flatnonzero(~(np.abs(np.linalg.norm(axes, axis=1) - 1.0) <= _UNIT_TOL))
        if bad.size:
            raise ValueError(f"{who}: the axis of joint {self.joint_names[bad[0]]!r} is not a unit vector")
        if self.limits.lower.shape != (n,):
            raise ValueError(f"{who}: limits for {self.limits.lower.shape[0]} joints, the arm has {n}")
        home = np.array(self.home, dtype=float)
        if home.shape != (n,) or not self.limits.contains(home):
            raise ValueError(f"{who}: home {home.tolist()} is not a posture of {n} joints within the limits")
        _set = lambda name, value: object.__setattr__(self, name, value)
        _set("joint_names", tuple(self.joint_names))
        _set("origins", origins)
        _set("axes", axes)
        _set("home", home)
        _set("hand_eye", check_transform(self.hand_eye, f"{who}: hand_eye").copy())
        if self.target_pose is not None:
            _set("target_pose", check_transform(self.target_pose, f"{who}: target_pose").copy())
        _set("chain", canonical_chain(origins, axes))
        _set("n", n)

    @property
    def position_joints(self) -> tuple[int, ...]:
        """Joints (0-based) of the positioning task: all but a last joint whose axis line holds the tip
        origin (O_n's translation along a_n), which turns the tool without moving it (the PowerCube's θ7)."""
        t = self.origins[-1, :3, 3]
        on_axis = np.linalg.norm(np.cross(self.axes[-1], t)) <= 1e-12 * max(1.0, np.linalg.norm(t))
        return tuple(range(self.n - 1 if on_axis else self.n))

    def replace(self, **changes) -> ArmModel:
        """A copy with some fields changed (dataclasses.replace, checked again)."""
        return dataclasses.replace(self, **changes)

    # ------------------------------------------------------------------ single
    def fk(self, q) -> np.ndarray:
        """4×4 tip pose T_base_tip(q)."""
        T = np.empty((4, 4))
        self._pose(q, T, NO_JACOBIAN)
        return T

    def jacobian(self, q) -> np.ndarray:
        """6×n geometric Jacobian [J_v; J_ω] of the tip in base-frame axes."""
        J = np.empty((6, self.n))
        self._pose(q, NO_POSE, J)
        return J

    def fk_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """(`fk(q)`, `jacobian(q)`) from one pass of the chain."""
        T, J = np.empty((4, 4)), np.empty((6, self.n))
        self._pose(q, T, J)
        return T, J

    def position_jacobian(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Tip position x (3,) and ∂x/∂q over `position_joints` (3×m), for q of n entries (or of m when the
        last joint is not one of them: it does not move the tip)."""
        q = self._task_posture(np.asarray(q, dtype=float)[None])[0]
        T, J = self.fk_jacobian(q)
        return T[:3, 3].copy(), J[:3, : len(self.position_joints)].copy()

    def _pose(self, q, T, J) -> None:
        """`chain_pose_into` at q, converted to a C-contiguous float vector if it is not one."""
        try:
            status = chain_pose_into(q, self.chain, T, J)
        except TypeError:
            v = np.array(q, dtype=float)
            status = chain_pose_into(v, self.chain, T, J) if v.ndim == 1 else WRONG_LENGTH
        if status == WRONG_LENGTH:
            raise ValueError(f"joint vector must have {self.n} entries, got shape {np.shape(q)}")
        if status == NOT_FINITE:
            raise ValueError(f"joint vector has non-finite entries: {q}")

    # ----------------------------------------------------------------- batched
    def position_jacobian_batch(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Tip positions (N, 3) and position Jacobians (N, 3, m) (`position_jacobian` for each row)."""
        T, J = self.fk_jacobian_batch(self._task_posture(np.asarray(q, dtype=float)))
        return T[:, :3, 3].copy(), J[:, :3, : len(self.position_joints)].copy()

    def _task_posture(self, q: np.ndarray) -> np.ndarray:
        """q (N, n), or q (N, m) of the position joints completed with 0 for the last joint."""
        m = len(self.position_joints)
        if q.ndim == 2 and q.shape[1] == m < self.n:
            return np.concatenate([q, np.zeros((len(q), 1))], axis=1)
        return q

    def _pose_batch(self, q, pose: bool, jacobian: bool) -> tuple[np.ndarray, np.ndarray]:
        q = np.ascontiguousarray(q, dtype=float)
        if q.ndim != 2 or q.shape[1] != self.n:
            raise ValueError(f"joint batch must have shape (N, {self.n}), got {q.shape}")
        n = q.shape[0]
        T, J = np.empty((n if pose else 0, 4, 4)), np.empty((n if jacobian else 0, 6, self.n))
        if not chain_pose_batch_into(q, self.chain, T, J):
            raise ValueError("joint batch has non-finite entries")
        return T, J

    # ---------------------------------------------------------------- inverse
    def inverse_kinematics(self, T_base_tip, q_seed=None, tol: float = 1e-9, max_iter: int = 300,
                           damping: float = 1e-3) -> np.ndarray:
        """Joint angles (n,) putting the tip at T_base_tip (full pose): `rigmodel.kinematics.
        damped_inverse_kinematics` from q_seed (default `home`)."""
        T_d = check_transform(T_base_tip, "inverse kinematics target")
        q = np.asarray(self.home if q_seed is None else q_seed, dtype=float)
        return damped_inverse_kinematics(self, T_d, q, tol=tol, max_iter=max_iter, damping=damping,
                                         who=f"arm {self.name!r}: ")


# ---------------------------------------------------------------------- DH tables
def dh_link(convention: str, d: float, a: float, alpha: float) -> tuple[np.ndarray, np.ndarray]:
    """(before, after) of one DH row around its joint's Rz(θ): standard A = Rz(θ)·[Tz(d) Tx(a) Rx(α)],
    modified (Craig) A = [Rx(α) Tx(a)]·Rz(θ)·[Tz(d)], α and a being the row's α_{i−1}, a_{i−1}."""
    ca, sa = math.cos(alpha), math.sin(alpha)
    twist = np.array([[1.0, 0.0, 0.0, a], [0.0, ca, -sa, 0.0], [0.0, sa, ca, 0.0], [0.0, 0.0, 0.0, 1.0]])
    lift = np.eye(4)
    lift[2, 3] = d
    if convention == "standard":
        return np.eye(4), lift @ twist
    if convention == "modified":
        return twist, lift
    raise ValueError(f"DH convention must be 'standard' or 'modified', got {convention!r}")


def from_dh(d, a, alpha, theta_offset=None, *, convention: str = "standard", limits: JointLimits,
            tool=None, name: str = "dh", joint_names=None, home=None, **fields) -> ArmModel:
    """The model of a DH table: row i gives d_i, a_i, α_i (radians) and θ_i = q_i + theta_offset_i.

    standard:  T = Π A_i · tool,  A_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i);
    modified:  T = Π A_i · tool,  A_i = Rx(α_{i−1}) Tx(a_{i−1}) Rz(θ_i) Tz(d_i) (row i holds α_{i−1}, a_{i−1}).
    `tool` (4×4, default identity) is the fixed tip transform after the last link.  Other fields as
    `ArmModel` (home defaults to the posture 0 clamped into the limits).
    """
    rows = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (d, a, alpha)))
    offsets = np.zeros(len(rows[0])) if theta_offset is None else np.asarray(theta_offset, dtype=float)
    n = len(rows[0])
    origins = np.empty((n + 1, 4, 4))
    origins[0] = np.eye(4)
    for i, (d_i, a_i, alpha_i) in enumerate(zip(*rows)):
        before, after = dh_link(convention, d_i, a_i, alpha_i)
        turn = np.eye(4)
        turn[:2, :2] = [[math.cos(offsets[i]), -math.sin(offsets[i])], [math.sin(offsets[i]), math.cos(offsets[i])]]
        origins[i] = origins[i] @ before @ turn
        origins[i + 1] = after
    origins[n] = origins[n] @ (np.eye(4) if tool is None else check_transform(tool, "DH tool"))
    names = tuple(joint_names) if joint_names is not None else tuple(f"joint{i + 1}" for i in range(n))
    home = limits.clamp(np.zeros(n)) if home is None else home
    return ArmModel(name, names, origins, np.tile([0.0, 0.0, 1.0], (n, 1)), limits, home, **fields)


# --------------------------------------------------------------------------- URDF
def from_urdf(path, base_link: str | None = None, tip_link: str | None = None, *, name: str | None = None,
              **fields) -> ArmModel:
    """The model of the chain `base_link` → `tip_link` of the URDF at `path` (module doc for the rules);
    limits are the URDF's (no acceleration), home the posture 0 clamped into them, other fields as `ArmModel`."""
    path = Path(path)
    robot = _read_urdf(path)
    joints = {j.child: j for j in robot.joints}
    links = [link.name for link in robot.links]
    roots = [link for link in links if link not in joints]
    if len(roots) != 1:
        raise ValueError(f"{path}: the URDF must have one root link, found {roots}")
    base = base_link or roots[0]
    for role, link in (("base_link", base), ("tip_link", tip_link)):
        if link is not None and link not in links:
            raise ValueError(f"{path}: {role} {link!r} is not a link of the URDF (links: {', '.join(links)})")
    tip = tip_link or _only_end(path, robot, base)
    path_joints = _joints_between(path, joints, base, tip)
    origins, axes, names, limits = _fold(path, path_joints)
    limits = JointLimits(*np.array(limits).reshape(-1, 3).T)
    model_fields = dict(home=limits.clamp(np.zeros(len(names))), base_link=base, tip_link=tip, urdf_path=path)
    model_fields.update(fields)
    return ArmModel(name or path.stem, tuple(names), origins, axes, limits, **model_fields)


def _read_urdf(path: Path):
    """The parsed URDF (yourdfpy's `Robot`: links and joints, no geometry loaded)."""
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    import yourdfpy  # trimesh comes with it (~1 s): only when a URDF is read

    notes: list[str] = []  # yourdfpy logs the parser's own error, then tries again: keep the first, show none
    parser_log = logging.getLogger("yourdfpy")
    keep = logging.Handler()
    keep.emit = lambda record: notes.append(record.getMessage())
    propagate, parser_log.propagate = parser_log.propagate, False
    parser_log.addHandler(keep)
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False,
                                  build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as exc:  # lxml and yourdfpy raise many kinds; the file is what the caller must fix
        raise ValueError(f"{path}: not a readable URDF ({notes[0] if notes else exc})") from exc
    finally:
        parser_log.removeHandler(keep)
        parser_log.propagate = propagate
    return urdf.robot


def _only_end(path: Path, robot, base: str) -> str:
    """The last link of the single serial chain below `base`; ValueError naming the ends if it branches."""
    children: dict[str, list[str]] = {}
    for j in robot.joints:
        children.setdefault(j.parent, []).append(j.child)
    ends, stack = [], [base]
    while stack:
        link = stack.pop()
        below = children.get(link, [])
        ends.extend([] if below else [link])
        stack.extend(reversed(below))
    if len(ends) > 1:
        raise ValueError(f"{path}: the chain below {base!r} branches, ending at {', '.join(ends)}: "
                         f"name one as tip_link")
    return ends[0]


def _joints_between(path: Path, joints: dict, base: str, tip: str) -> list:
    """The URDF joints from `base` down to `tip`, in order."""
    chain, link = [], tip
    while link != base:
        if link not in joints:
            raise ValueError(f"{path}: tip_link {tip!r} is not below base_link {base!r}")
        chain.append(joints[link])
        link = joints[link].parent
    return chain[::-1]


def _fold(path: Path, path_joints: list):
    """(origins (n + 1, 4, 4), unit axes (n, 3), joint names, [(lower, upper, velocity)] per joint) of the
    joints in order: fixed joints' origins are folded into the O_i around the revolute ones."""
    origins, axes, names, limits = [np.eye(4)], [], [], []
    for j in path_joints:
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        if j.type == "fixed":
            origins[-1] = origins[-1] @ origin
            continue
        _check_joint(path, j)
        origins[-1] = origins[-1] @ origin
        axis = np.asarray(j.axis, dtype=float)
        axes.append(axis / np.linalg.norm(axis))
        names.append(j.name)
        limits.append((j.limit.lower, j.limit.upper, j.limit.velocity))
        origins.append(np.eye(4))
    return np.array(origins), np.array(axes).reshape(-1, 3), names, limits


def _check_joint(path: Path, j) -> None:
    """ValueError naming joint j unless it is a revolute joint with a range, a velocity limit and an axis."""
    what = f"{path}: joint {j.name!r}"
    if j.type == "continuous":
        raise ValueError(f"{what} is continuous (no position limits): make it revolute with its real <limit lower upper>")
    if j.type != "revolute":
        raise ValueError(f"{what} is {j.type}: only revolute and fixed joints can be on the arm's chain")
    if j.mimic is not None:
        raise ValueError(f"{what} mimics {j.mimic.joint!r}: mimic joints are not supported on the arm's chain")
    lim = j.limit
    if lim is None or lim.lower is None or lim.upper is None or not lim.lower < lim.upper:
        raise ValueError(f"{what} has no position range (<limit lower upper>, lower < upper)")
    if lim.velocity is None or not lim.velocity > 0:
        raise ValueError(f"{what} has no positive velocity limit (<limit velocity>)")
    if not np.linalg.norm(np.asarray(j.axis, dtype=float)) > 0:
        raise ValueError(f"{what} has a zero axis")
