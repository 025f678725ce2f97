import numpy as np
import pytest

from rigmodel.kinematics import HOME, JointLimits, PowerCube, dh_transform
from vservo import kernels
from vservo.postures import reach_from

ARM = PowerCube()
RNG = np.random.default_rng(42)
QS = RNG.uniform(ARM.limits.lower, ARM.limits.upper, size=(20, 7))


def test_home_is_above_the_workspace_pointing_down():
    T = ARM.fk(HOME)
    np.testing.assert_allclose(T[:3, 3], [0.45, 0.0, 0.15], atol=1e-4)
    np.testing.assert_allclose(T[:3, 2], [0, 0, -1], atol=1e-4)


def test_zero_posture_is_straight_up():
    T = ARM.fk(np.zeros(7))
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.318 + 0.3375 + 0.3085 + 0.2656], atol=1e-12)


def test_dh_transform_is_rigid():
    A = dh_transform(0.3, 0.1, 0.2, -np.pi / 2)
    np.testing.assert_allclose(A[:3, :3] @ A[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(A[:3, :3]), 1.0)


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


def test_bad_joint_vectors_are_refused():
    with pytest.raises(ValueError, match="7 entries"):
        ARM.fk(np.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        ARM.fk(np.array([0, 0, np.nan, 0, 0, 0, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        ARM.fk_batch(np.zeros(7))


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
