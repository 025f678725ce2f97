"""The PowerCube's model (`rigmodel.load_arm("powercube")`, the paper's Table I) against the plain numpy DH
product of the table stated here by hand, finite differences and Pinocchio; its home, limits, batched forms
and refusals."""
import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.arm import from_dh
from rigmodel.kinematics import HOME, JointLimits
from vservo.resolution import kernels
from vservo.resolution.postures import reach_from

#: The paper's Table I (standard DH, a_i = 0): offsets d_i (m) and twists α_i (degrees).
TABLE_D = (0.318, 0.0, 0.3375, 0.0, 0.3085, 0.0, 0.2656)
TABLE_ALPHA = (-90.0, 90.0, -90.0, 90.0, -90.0, 90.0, 0.0)
OTHER_D = (0.25, 0.0, 0.4, 0.0, 0.2, 0.0, 0.1)

ARM = load_arm("powercube")
RNG = np.random.default_rng(42)
QS = RNG.uniform(ARM.limits.lower, ARM.limits.upper, size=(20, 7))
WIDE = RNG.uniform(-2 * np.pi, 2 * np.pi, size=(50, 7))  # past the limits too: fk checks none


def reference(d, q):
    """Flange pose and Jacobian of Table I with offsets d from the plain numpy DH product
    A_i = Rz(θ_i) Tz(d_i) Rx(α_i): column i is [z_{i−1} × (p_7 − p_{i−1}); z_{i−1}]."""
    frames = [np.eye(4)]
    for theta, d_i, alpha in zip(q, d, np.radians(TABLE_ALPHA)):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        frames.append(frames[-1] @ np.array([[ct, -st * ca, st * sa, 0.0], [st, ct * ca, -ct * sa, 0.0],
                                             [0.0, sa, ca, d_i], [0.0, 0.0, 0.0, 1.0]]))
    z, p = np.array([F[:3, 2] for F in frames[:7]]), np.array([F[:3, 3] for F in frames[:7]])
    return frames[7], np.vstack([np.cross(z, frames[7][:3, 3] - p).T, z.T])


def test_the_model_is_table_one_with_the_modules_limits_and_home():
    """±160° rotary (θ1, θ3, θ5, θ7) and ±115° pivot modules, 60°/s, no acceleration limit; the home posture."""
    np.testing.assert_array_equal(ARM.limits.upper, np.radians([160.0, 115.0] * 3 + [160.0]))
    np.testing.assert_array_equal(ARM.limits.lower, -ARM.limits.upper)
    np.testing.assert_array_equal(ARM.limits.max_velocity, np.full(7, np.radians(60.0)))
    assert ARM.limits.max_acceleration is None
    np.testing.assert_array_equal(ARM.home, np.radians([0.0, 35.70, 0.0, 89.19, 0.0, 55.11, 0.0]))
    np.testing.assert_array_equal(ARM.home, HOME)
    assert ARM.urdf_path is None and (ARM.base_link, ARM.tip_link, ARM.n) == ("base_link", "flange", 7)
    assert ARM.joint_names == tuple(f"joint{i}" for i in range(1, 8))


def test_home_is_above_the_workspace_pointing_down():
    T = ARM.fk(HOME)
    np.testing.assert_allclose(T[:3, 3], [0.45, 0.0, 0.15], atol=1e-4)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-4)


def test_zero_posture_is_straight_up():
    T = ARM.fk(np.zeros(7))
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.318 + 0.3375 + 0.3085 + 0.2656], atol=1e-12)


@pytest.mark.parametrize("q", QS[:8])
def test_jacobian_matches_finite_differences(q):
    h = 1e-6
    J = ARM.jacobian(q)
    T0 = ARM.fk(q)
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        Tp, Tm = ARM.fk(q + dq), ARM.fk(q - dq)
        np.testing.assert_allclose((Tp[:3, 3] - Tm[:3, 3]) / (2 * h), J[:3, i], atol=1e-8)
        dR = (Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ T0[:3, :3].T   # = [ω]×
        np.testing.assert_allclose([dR[2, 1], dR[0, 2], dR[1, 0]], J[3:, i], atol=1e-8)


@pytest.mark.parametrize("d", [TABLE_D, OTHER_D], ids=["table-1", "other-offsets"])
def test_compiled_kinematics_equal_the_numpy_dh_product(d):
    arm = ARM if d == TABLE_D else from_dh(d, np.zeros(7), np.radians(TABLE_ALPHA), limits=JointLimits())
    for q in np.vstack([WIDE, np.zeros(7), HOME]):
        T_ref, J_ref = reference(d, q)
        np.testing.assert_allclose(arm.fk(q), T_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(arm.jacobian(q), J_ref, rtol=0, atol=1e-12)
        T, J = arm.fk_jacobian(q)
        np.testing.assert_array_equal(T, arm.fk(q))
        np.testing.assert_array_equal(J, arm.jacobian(q))
        x, Jp = arm.position_jacobian(q)
        np.testing.assert_allclose(x, T_ref[:3, 3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(Jp, J_ref[:3, :6], rtol=0, atol=1e-12)
    T, J = arm.fk_jacobian_batch(WIDE)
    x, Jp = arm.position_jacobian_batch(WIDE)
    for k, q in enumerate(WIDE):
        T_ref, J_ref = reference(d, q)
        np.testing.assert_allclose(T[k], T_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(J[k], J_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x[k], T_ref[:3, 3], rtol=0, atol=1e-12)
        np.testing.assert_allclose(Jp[k], J_ref[:3, :6], rtol=0, atol=1e-12)


def test_flange_pose_is_a_rigid_transform():
    T = ARM.fk_batch(WIDE)
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (len(T), 4)))


def test_batched_jacobian_matches_finite_differences():
    h = 1e-6
    T0, J = ARM.fk_jacobian_batch(WIDE)
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        Tp, Tm = ARM.fk_batch(WIDE + dq), ARM.fk_batch(WIDE - dq)
        np.testing.assert_allclose((Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * h), J[:, :3, i], atol=1e-8)
        W = (Tp[:, :3, :3] - Tm[:, :3, :3]) / (2 * h) @ T0[:, :3, :3].transpose(0, 2, 1)   # = [ω]×
        np.testing.assert_allclose(np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), J[:, 3:, i], atol=1e-8)


def test_any_array_like_joint_vector_gives_the_same_result():
    q = WIDE[3]
    wide = np.tile(q, (3, 1)).T                      # q is a strided column of it
    frozen = q.copy()
    frozen.flags.writeable = False
    for variant in (q.tolist(), tuple(q), wide[:, 1], frozen):
        np.testing.assert_array_equal(ARM.fk(variant), ARM.fk(q))
        np.testing.assert_array_equal(ARM.jacobian(variant), ARM.jacobian(q))
    np.testing.assert_array_equal(ARM.fk([1, 0, 0, 0, 0, 0, 0]), ARM.fk(np.array([1.0, 0, 0, 0, 0, 0, 0])))
    np.testing.assert_array_equal(ARM.fk_batch(np.asfortranarray(WIDE)), ARM.fk_batch(WIDE))
    np.testing.assert_array_equal(ARM.position_jacobian_batch(np.hstack([WIDE, WIDE])[:, :7])[1],
                                  ARM.position_jacobian_batch(WIDE)[1])


def test_pinocchio_agrees_on_the_flange_pose_and_jacobian():
    pytest.importorskip("pinocchio")
    from vservo.bench.kinematics import pinocchio_kinematics

    one_pass, separate = pinocchio_kinematics()  # the PowerCube's model
    for q in WIDE[:20]:
        T, J = ARM.fk_jacobian(q)
        for pin_fk_jacobian in (one_pass, separate):
            T_pin, J_pin = pin_fk_jacobian(q)
            np.testing.assert_allclose(T_pin, T, rtol=0, atol=1e-12)
            np.testing.assert_allclose(J_pin, J, rtol=0, atol=1e-12)


def test_theta7_does_not_move_the_flange_origin():
    q = QS[0].copy()
    p0 = ARM.fk(q)[:3, 3]
    q[6] += 1.0
    np.testing.assert_allclose(ARM.fk(q)[:3, 3], p0, atol=1e-12)


def test_lean_position_chain_equals_full_model():
    for q in QS:
        x, J = ARM.position_jacobian(q)
        np.testing.assert_allclose(x, ARM.fk(q)[:3, 3], atol=1e-12)
        np.testing.assert_allclose(J, ARM.jacobian(q)[:3, :6], atol=1e-12)
        packed = kernels.pack_arm(ARM, 1.0)
        np.testing.assert_allclose(kernels.task_jacobian(q, packed, 3), ARM.jacobian(q)[:3, :6], atol=1e-12)
        full = ARM.jacobian(q)
        full[:3, 6] = 0.0  # θ7 does not move the flange origin
        np.testing.assert_allclose(kernels.task_jacobian(q, packed, 6), full, atol=1e-12)


def test_batched_equals_looped():
    T = ARM.fk_batch(QS)
    J = ARM.jacobian_batch(QS)
    x, Jp = ARM.position_jacobian_batch(QS)
    for k, q in enumerate(QS):
        np.testing.assert_allclose(T[k], ARM.fk(q), atol=1e-12)
        np.testing.assert_allclose(J[k], ARM.jacobian(q), atol=1e-12)
        np.testing.assert_allclose(x[k], ARM.fk(q)[:3, 3], atol=1e-12)
        np.testing.assert_allclose(Jp[k], ARM.jacobian(q)[:3, :6], atol=1e-12)
    Tb, Jb = ARM.fk_jacobian_batch(QS)
    np.testing.assert_array_equal(Tb, T)
    np.testing.assert_array_equal(Jb, J)
    x6, Jp6 = ARM.position_jacobian_batch(QS[:, :6])   # θ7 is not needed for the position
    np.testing.assert_array_equal(x6, x)
    np.testing.assert_array_equal(Jp6, Jp)
    np.testing.assert_array_equal(ARM.position_jacobian(QS[0, :6])[1], Jp[0])


def test_empty_batches_have_the_right_shapes():
    none = np.zeros((0, 7))
    assert ARM.fk_batch(none).shape == (0, 4, 4) and ARM.jacobian_batch(none).shape == (0, 6, 7)
    x, Jp = ARM.position_jacobian_batch(none)
    assert x.shape == (0, 3) and Jp.shape == (0, 3, 6)


def test_bad_joint_vectors_are_refused():
    with pytest.raises(ValueError, match="7 entries"):
        ARM.fk(np.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        ARM.fk(np.array([0, 0, np.nan, 0, 0, 0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        ARM.fk_batch(np.zeros(7))
    bad = np.array([0, 0, 0, 0, 0, np.inf, 0.0])
    for call in (ARM.fk, ARM.jacobian, ARM.fk_jacobian, ARM.position_jacobian):
        with pytest.raises(ValueError, match="non-finite"):
            call(bad)
        with pytest.raises(ValueError, match=r"entries, got shape \(2, 7\)"):
            call(np.zeros((2, 7)))
        with pytest.raises(ValueError, match=r"got shape \(\)"):
            call(0.5)
    with pytest.raises(ValueError, match=r"7 entries, got shape \(5,\)"):
        ARM.position_jacobian(np.zeros(5))
    for call in (ARM.fk_batch, ARM.jacobian_batch, ARM.fk_jacobian_batch):
        with pytest.raises(ValueError, match=r"\(N, 7\), got \(3, 6\)"):
            call(np.zeros((3, 6)))
    with pytest.raises(ValueError, match=r"got \(3, 5\)"):
        ARM.position_jacobian_batch(np.zeros((3, 5)))


def test_limits_validate_and_clamp():
    with pytest.raises(ValueError, match="joint 2"):
        JointLimits(lower=[-1, 1, -1], upper=[1, 0, 1], max_velocity=1.0)
    lim = JointLimits()
    q = np.full(7, 10.0)
    assert lim.violations(q).all()
    assert lim.contains(lim.clamp(q))


def test_reach_from_home_reaches_the_cube():
    x = np.array([[0.6, -0.2, 0.05], [0.25, 0.2, 0.28]])
    q, ok = reach_from(ARM, x)
    assert ok.all()
    np.testing.assert_allclose(ARM.fk_batch(q)[:, :3, 3], x, atol=1e-6)
    assert ARM.limits.contains(q)
