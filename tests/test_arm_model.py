"""`rigmodel.arm` / `rigmodel.robots`: the arm models against Pinocchio (shipped URDF arms and generated
URDFs with offsets, rpy origins, tilted and reversed axes, fixed joints, branches), DH tables against an
independent numpy product, Jacobians against finite differences, the shipped PowerCube URDF against the
DH model (Table I itself: tests/test_kinematics.py), the shipped homes, and the refusals."""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from rigmodel.arm import MIN_JOINTS, from_dh, from_urdf
from rigmodel.kinematics import JointLimits, rotation_log
from rigmodel.reference import pinocchio_kinematics
from rigmodel.robots import SHIPPED, load_arm, shipped_urdf

POWERCUBE_URDF = Path(__file__).resolve().parent.parent / "data" / "urdf" / "powercube.urdf"
URDF_ARMS = [name for name, arm in SHIPPED.items() if arm.urdf]
TOL = 1e-12


def random_postures(model, n, seed):
    return np.random.default_rng(seed).uniform(model.limits.lower, model.limits.upper, size=(n, model.n))


def assert_matches_pinocchio(model, urdf_path=None, n=60, seed=0):
    """fk, jacobian and their batched forms equal Pinocchio's on n random postures."""
    one_pass, _ = pinocchio_kinematics(model, urdf_path)
    q = random_postures(model, n, seed)
    T, J = model.fk_jacobian_batch(q)
    for k in range(n):
        Tp, Jp = one_pass(q[k])
        np.testing.assert_allclose(T[k], Tp, rtol=0, atol=TOL)
        np.testing.assert_allclose(J[k], Jp, rtol=0, atol=TOL)
    np.testing.assert_array_equal(model.fk(q[0]), T[0])
    np.testing.assert_array_equal(model.jacobian(q[0]), J[0])
    np.testing.assert_array_equal(model.fk_batch(q), T)
    np.testing.assert_array_equal(model.jacobian_batch(q), J)


# ------------------------------------------------------------------------------------ generated URDFs
def _origin(rng, offsets: bool) -> str:
    xyz = rng.uniform(-0.3, 0.3, 3) if offsets else np.zeros(3)
    rpy = rng.uniform(-math.pi, math.pi, 3)
    return f'<origin xyz="{" ".join(repr(float(v)) for v in xyz)}" rpy="{" ".join(repr(float(v)) for v in rpy)}"/>'


def _axis(rng, i: int) -> str:
    """Cycles through a coordinate axis, a reversed one (0 0 -1, -1 0 0) and a tilted unit axis."""
    kind = i % 4
    if kind == 0:
        return "0 0 1"
    if kind == 1:
        return "0 0 -1"
    if kind == 2:
        return "-1 0 0"
    a = rng.normal(size=3)
    return " ".join(repr(float(v)) for v in a / np.linalg.norm(a))


def write_urdf(path: Path, joints: list[str], branch: bool = False, seed: int = 0) -> Path:
    """A URDF chain link0 → link1 → … with one joint per entry of `joints` ("revolute", "fixed",
    "prismatic", "continuous": random offsets, rpy origins and axes), and with `branch` two fingers
    (finger_a, finger_b on fixed joints) after the last link."""
    rng = np.random.default_rng(seed)
    parts = ['<robot name="generated">', '<link name="link0"/>']
    for i, kind in enumerate(joints, start=1):
        limit = '<limit lower="-2.5" upper="2.5" velocity="1.5" effort="10"/>' if kind != "fixed" else ""
        parts += [f'<link name="link{i}"/>',
                  f'<joint name="j{i}" type="{kind}"><parent link="link{i - 1}"/><child link="link{i}"/>'
                  f'{_origin(rng, True)}<axis xyz="{_axis(rng, i)}"/>{limit}</joint>']
    if branch:
        for finger in ("finger_a", "finger_b"):
            parts += [f'<link name="{finger}"/>',
                      f'<joint name="{finger}_joint" type="fixed"><parent link="link{len(joints)}"/>'
                      f'<child link="{finger}"/>{_origin(rng, True)}</joint>']
    path.write_text("\n".join(parts + ["</robot>"]))
    return path


MIXED = ["fixed", "revolute", "revolute", "fixed", "revolute", "revolute", "fixed", "fixed",
         "revolute", "revolute", "revolute", "fixed"]


@pytest.mark.parametrize("seed", range(4))
def test_generated_urdf_matches_pinocchio(tmp_path, seed):
    """Offsets, rpy origins, coordinate, reversed and tilted axes, fixed joints before, between and after."""
    path = write_urdf(tmp_path / f"arm{seed}.urdf", MIXED, seed=seed)
    model = from_urdf(path)
    assert (model.base_link, model.tip_link, model.n) == ("link0", "link12", 7)
    assert model.joint_names == ("j2", "j3", "j5", "j6", "j9", "j10", "j11")
    assert_matches_pinocchio(model, seed=seed)


def test_a_branching_chain_needs_a_tip_and_ignores_the_other_branch(tmp_path):
    path = write_urdf(tmp_path / "gripper.urdf", ["revolute"] * 7, branch=True)
    with pytest.raises(ValueError, match="branches, ending at finger_a, finger_b: name one as tip_link"):
        from_urdf(path)
    model = from_urdf(path, tip_link="finger_b")
    assert model.tip_link == "finger_b" and model.n == 7
    assert_matches_pinocchio(model)


def test_a_base_inside_the_chain_is_the_models_frame(tmp_path):
    path = write_urdf(tmp_path / "long.urdf", ["revolute"] * 9)
    model = from_urdf(path, base_link="link2", tip_link="link9")
    assert model.joint_names == tuple(f"j{i}" for i in range(3, 10))
    assert_matches_pinocchio(model)
    np.testing.assert_allclose(model.fk(np.zeros(7)), _numpy_chain(model, np.zeros(7)), atol=TOL)


# --------------------------------------------------------------------------------------- shipped arms
@pytest.mark.parametrize("name", URDF_ARMS)
def test_shipped_urdf_arms_match_pinocchio(name):
    model = load_arm(name)
    assert model.urdf_path == shipped_urdf(name) and model.name == name
    assert_matches_pinocchio(model, n=100)


def test_the_shipped_powercube_urdf_is_the_same_arm():
    model = from_urdf(POWERCUBE_URDF, tip_link="flange")
    q = random_postures(model, 100, 4)
    np.testing.assert_allclose(model.fk_batch(q), load_arm().fk_batch(q), rtol=0, atol=TOL)
    assert_matches_pinocchio(model)


def test_the_powercube_camera_and_target_are_the_simulators():
    from hal.sim.scene import DEFAULT_TARGET_POSE
    from rigmodel.frames import DEFAULT_HAND_EYE

    model = load_arm("powercube")
    np.testing.assert_array_equal(model.hand_eye, DEFAULT_HAND_EYE)
    np.testing.assert_array_equal(model.target_pose, DEFAULT_TARGET_POSE)


@pytest.mark.parametrize("name", list(SHIPPED))
def test_home_looks_straight_down_at_the_target_from_10_cm(name):
    model = load_arm(name)
    tool = model.fk(model.home)
    camera = tool @ model.hand_eye
    assert tool[:3, 2] @ [0.0, 0.0, -1.0] >= math.cos(math.radians(1.0))
    np.testing.assert_allclose(camera[:3, 2], tool[:3, 2], atol=1e-12)  # the camera looks along the tool z
    np.testing.assert_allclose(camera[:3, 3], model.target_pose[:3, 3] + [0.0, 0.0, 0.10], atol=1e-3)
    np.testing.assert_allclose(camera[:3, 0], model.target_pose[:3, 0], atol=1e-3)  # image x along the target's x
    margin = np.minimum(model.home - model.limits.lower, model.limits.upper - model.home)
    assert margin.min() > math.radians(20.0)


@pytest.mark.parametrize("name", URDF_ARMS)
def test_published_limits_are_within_the_urdf_limits(name):
    model, urdf = load_arm(name), from_urdf(shipped_urdf(name), SHIPPED[name].base_link, SHIPPED[name].tip_link)
    assert model.joint_names == urdf.joint_names == SHIPPED[name].joint_names
    assert np.all(model.limits.lower >= urdf.limits.lower - 1e-9)
    assert np.all(model.limits.upper <= urdf.limits.upper + 1e-9)
    assert np.all(model.limits.max_velocity > 0)


def test_panda_has_franka_accelerations_and_a_cut_chain_keeps_them_by_name():
    panda = load_arm("panda")
    np.testing.assert_array_equal(panda.limits.max_acceleration, [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0])
    assert load_arm("iiwa14").limits.max_acceleration is None
    upper = load_arm("panda", base_link="panda_link1")
    assert upper.joint_names == panda.joint_names[1:] and upper.target_pose is None
    np.testing.assert_array_equal(upper.limits.max_acceleration, panda.limits.max_acceleration[1:])
    np.testing.assert_array_equal(upper.home, panda.home[1:])


def test_panda_urdf_is_frankas_modified_dh_table():
    """Franka's published (Craig) table, flange 0.107 m along z_7 (the URDF rounds π/2 to 1.57079632679)."""
    h = math.pi / 2
    dh = from_dh(d=[0.333, 0, 0.316, 0, 0.384, 0, 0], a=[0, 0, 0, 0.0825, -0.0825, 0, 0.088],
                 alpha=[0, -h, h, h, -h, h, h], convention="modified", tool=_translate(0, 0, 0.107),
                 limits=load_arm("panda").limits)
    flange = load_arm("panda", tip_link="panda_link8")
    q = random_postures(flange, 50, 5)
    np.testing.assert_allclose(dh.fk_batch(q), flange.fk_batch(q), rtol=0, atol=1e-9)
    np.testing.assert_allclose(dh.jacobian_batch(q), flange.jacobian_batch(q), rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------------ DH tables
def _translate(x, y, z):
    T = np.eye(4)
    T[:3, 3] = x, y, z
    return T


def _rot(axis: str, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    i, j = {"x": (1, 2), "z": (0, 1)}[axis]
    T = np.eye(4)
    T[i, i], T[i, j], T[j, i], T[j, j] = c, -s, s, c
    return T


def _dh_product(convention, d, a, alpha, offset, q, tool):
    T = np.eye(4)
    for qi, di, ai, al, off in zip(q, d, a, alpha, offset):
        if convention == "standard":
            T = T @ _rot("z", qi + off) @ _translate(0, 0, di) @ _translate(ai, 0, 0) @ _rot("x", al)
        else:
            T = T @ _rot("x", al) @ _translate(ai, 0, 0) @ _rot("z", qi + off) @ _translate(0, 0, di)
    return T @ tool


@pytest.mark.parametrize("convention", ["standard", "modified"])
def test_dh_tables_are_the_product_of_their_links(convention):
    rng = np.random.default_rng(7)
    n = 7
    d, a, alpha, offset = rng.uniform(-0.4, 0.4, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-np.pi, np.pi, n), \
        rng.uniform(-1, 1, n)
    tool = _translate(0.01, -0.02, 0.1) @ _rot("x", 0.3) @ _rot("z", -0.7)
    limits = JointLimits(np.full(n, -3.0), np.full(n, 3.0), np.ones(n))
    model = from_dh(d, a, alpha, offset, convention=convention, tool=tool, limits=limits)
    q = random_postures(model, 30, 8)
    T = model.fk_batch(q)
    for k in range(30):
        np.testing.assert_allclose(T[k], _dh_product(convention, d, a, alpha, offset, q[k], tool), rtol=0, atol=TOL)
    _assert_jacobian_is_the_derivative(model, q[:5])


def test_unknown_dh_convention_is_refused():
    with pytest.raises(ValueError, match="'craig'"):
        from_dh(np.zeros(6), np.zeros(6), np.zeros(6), convention="craig", limits=JointLimits(-np.ones(6), np.ones(6), 1.0))


# -------------------------------------------------------------------------------- derivative checks
def _numpy_chain(model, q):
    """T = O_0 R(a_1, q_1) O_1 ⋯ R(a_n, q_n) O_n with Rodrigues' R (independent of the kernels' z form)."""
    T = model.origins[0].copy()
    for qi, a, origin in zip(q, model.axes, model.origins[1:]):
        K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        R = np.eye(4)
        R[:3, :3] = np.eye(3) + math.sin(qi) * K + (1 - math.cos(qi)) * K @ K
        T = T @ R @ origin
    return T


def _assert_jacobian_is_the_derivative(model, qs, h=1e-6):
    """Central differences of fk: J_v = ∂p/∂q, J_ω = log(R(q + h e_i) R(q − h e_i)ᵀ) / 2h."""
    for q in qs:
        J = model.jacobian(q)
        for i in range(model.n):
            dq = np.eye(model.n)[i] * h
            Tp, Tm = model.fk(q + dq), model.fk(q - dq)
            np.testing.assert_allclose(J[:3, i], (Tp[:3, 3] - Tm[:3, 3]) / (2 * h), atol=1e-8)
            np.testing.assert_allclose(J[3:, i], rotation_log(Tp[:3, :3] @ Tm[:3, :3].T) / (2 * h), atol=1e-8)


def test_jacobian_is_the_derivative_of_fk_and_fk_the_rodrigues_product(tmp_path):
    model = from_urdf(write_urdf(tmp_path / "arm.urdf", MIXED, seed=11))
    q = random_postures(model, 5, 12)
    _assert_jacobian_is_the_derivative(model, q)
    for qk in q:
        np.testing.assert_allclose(model.fk(qk), _numpy_chain(model, qk), rtol=0, atol=TOL)


# ------------------------------------------------------------------------------- the positioning task
def test_position_joints_leave_out_a_last_joint_that_only_turns_the_tool(tmp_path):
    assert {name: load_arm(name).position_joints for name in SHIPPED} == {
        "powercube": tuple(range(6)), "panda": tuple(range(6)), "iiwa14": tuple(range(6)), "xarm6": tuple(range(5))}
    offset_tip = from_urdf(write_urdf(tmp_path / "arm.urdf", MIXED, seed=1))
    assert offset_tip.position_joints == tuple(range(7))
    panda = load_arm("panda")
    q = random_postures(panda, 10, 2)
    J = panda.jacobian_batch(q)
    np.testing.assert_allclose(J[:, :3, 6], 0.0, atol=TOL)  # θ7 does not move the hand's origin
    x, Jx = panda.position_jacobian_batch(q[:, :6])
    np.testing.assert_array_equal(Jx, J[:, :3, :6])
    np.testing.assert_array_equal(x, panda.fk_batch(q)[:, :3, 3])


def test_inverse_kinematics_reaches_a_reachable_pose():
    panda = load_arm("panda")
    q = panda.home + np.random.default_rng(9).uniform(-0.3, 0.3, 7)
    goal = panda.fk(q)
    np.testing.assert_allclose(panda.fk(panda.inverse_kinematics(goal)), goal, atol=1e-8)


# ------------------------------------------------------------------------------------------- refusals
@pytest.mark.parametrize("kind, message", [
    ("prismatic", "joint 'j4' is prismatic: only revolute and fixed joints"),
    ("continuous", "joint 'j4' is continuous \\(no position limits\\)"),
])
def test_joints_that_are_not_limited_revolutes_are_refused_by_name(tmp_path, kind, message):
    path = write_urdf(tmp_path / "arm.urdf", ["revolute"] * 3 + [kind] + ["revolute"] * 4)
    with pytest.raises(ValueError, match=f"arm.urdf: {message}"):
        from_urdf(path)


def test_too_few_joints_are_refused_with_the_count(tmp_path):
    path = write_urdf(tmp_path / "short.urdf", ["revolute"] * 5 + ["fixed"])
    with pytest.raises(ValueError, match=f"5 revolute joints between 'link0' and 'link6'; a model needs at least {MIN_JOINTS}"):
        from_urdf(path)


def test_a_revolute_joint_without_limits_is_refused_by_name(tmp_path):
    path = write_urdf(tmp_path / "arm.urdf", ["revolute"] * 7)
    path.write_text(path.read_text().replace('<limit lower="-2.5" upper="2.5" velocity="1.5" effort="10"/></joint>\n'
                                             '<link name="link3"/>', '</joint>\n<link name="link3"/>'))
    with pytest.raises(ValueError, match="joint 'j2' has no position range"):
        from_urdf(path)


def test_links_and_files_are_named_in_the_errors(tmp_path):
    path = write_urdf(tmp_path / "arm.urdf", ["revolute"] * 8)
    with pytest.raises(ValueError, match="arm.urdf: tip_link 'hand' is not a link of the URDF"):
        from_urdf(path, tip_link="hand")
    with pytest.raises(ValueError, match="arm.urdf: tip_link 'link1' is not below base_link 'link3'"):
        from_urdf(path, base_link="link3", tip_link="link1")
    with pytest.raises(FileNotFoundError, match="'nowhere.urdf' is neither a shipped arm \\(powercube, panda"):
        load_arm("nowhere.urdf")
    (tmp_path / "bad.urdf").write_text("<robot name='x'><link name='a'>")
    with pytest.raises(ValueError, match="bad.urdf"):
        from_urdf(tmp_path / "bad.urdf")
    with pytest.raises(ValueError, match="'powercube' is stated by its DH table"):
        load_arm("powercube", tip_link="camera")


def test_an_unreadable_urdf_is_one_error_naming_the_parsers_complaint(tmp_path, caplog):
    """Not XML: the error names the file and the parser's own message; yourdfpy's log lines reach no one."""
    (tmp_path / "text.urdf").write_text("not xml")
    with caplog.at_level("DEBUG"), pytest.raises(ValueError, match=r"text.urdf: not a readable URDF \(Start tag expected"):
        from_urdf(tmp_path / "text.urdf")
    assert not [r for r in caplog.records if r.name.startswith("yourdfpy")]


def test_postures_are_checked_and_converted():
    model = load_arm("xarm6")
    q = model.home
    np.testing.assert_array_equal(model.fk(list(q)), model.fk(q))
    np.testing.assert_array_equal(model.fk(np.repeat(q, 2)[::2]), model.fk(q))  # a strided view
    np.testing.assert_array_equal(model.fk(np.zeros(6, dtype=int)), model.fk(np.zeros(6)))
    with pytest.raises(ValueError, match="must have 6 entries, got shape \\(7,\\)"):
        model.fk(np.zeros(7))
    with pytest.raises(ValueError, match="must have 6 entries, got shape \\(1, 6\\)"):
        model.jacobian(np.zeros((1, 6)))
    with pytest.raises(ValueError, match="non-finite"):
        model.fk_jacobian(np.where(np.arange(6) == 2, np.nan, q))
    with pytest.raises(ValueError, match="non-finite"):
        model.fk_batch(np.full((3, 6), np.inf))
    with pytest.raises(ValueError, match="shape \\(N, 6\\)"):
        model.jacobian_batch(np.zeros((3, 7)))


def test_acceleration_limits_are_optional_and_checked():
    assert JointLimits().max_acceleration is None
    np.testing.assert_array_equal(JointLimits(max_acceleration=2.0).max_acceleration, np.full(7, 2.0))
    with pytest.raises(ValueError, match="max_acceleration must be positive"):
        JointLimits(max_acceleration=[1.0] * 6 + [0.0])


def test_the_arm_modules_import_neither_package_nor_a_urdf_reader_until_asked():
    code = ("import sys, rigmodel, rigmodel.robots, rigmodel.reference; before = set(sys.modules); "
            "rigmodel.load_arm('powercube'); print(' '.join(sys.modules)); print(' '.join(before))")
    after, before = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                   cwd=Path(__file__).resolve().parent.parent).stdout.splitlines()
    assert not {m for m in after.split() if m.split(".")[0] in ("vservo", "hal", "pinocchio")}
    assert "yourdfpy" not in before.split() and "yourdfpy" not in after.split()  # the DH arm reads no URDF


def test_the_light_list_of_shipped_arms_is_the_table():
    import rigmodel
    from rigmodel.robots import SHIPPED
    assert tuple(SHIPPED) == rigmodel.SHIPPED_ARMS and rigmodel.DEFAULT_ARM == "powercube"
