"""Frames: rotation checks, adjoint, exp map and the camera → flange → base twist chain,
checked against finite displacements of the rigid frames."""
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from rigmodel import frames
from rigmodel.frames import DEFAULT_HAND_EYE


def _random_T(rng, offset=0.3):
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 30)).as_matrix()
    T[:3, 3] = rng.uniform(-offset, offset, 3)
    return T


def test_default_hand_eye_is_proper():
    frames.check_transform(DEFAULT_HAND_EYE)
    np.testing.assert_array_equal(DEFAULT_HAND_EYE[:3, 0], [0, 1, 0])  # camera x = gripper y


@pytest.mark.parametrize("R, match", [(np.diag([1.0, 1.0, -1.0]), "reflection"),
                                      (np.eye(3) * 1.01, "orthonormal"), (np.eye(2), "3×3"),
                                      (np.full((3, 3), np.nan), "NaN"),
                                      (np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, 1]]), "reflection")])
def test_check_rotation_refuses(R, match):
    with pytest.raises(ValueError, match=match):
        frames.check_rotation(R)


def test_check_transform_refuses_bad_last_row():
    T = np.eye(4)
    T[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        frames.camera_twist_to_flange(np.zeros(6), T)


def test_se3_exp_matches_matrix_exponential():
    rng = np.random.default_rng(1)
    for tw in [rng.normal(size=6), np.r_[rng.normal(size=3), 1e-10, 0, 0]]:
        hat = np.zeros((4, 4))
        hat[:3, :3] = frames.skew(tw[3:])
        hat[:3, 3] = tw[:3]
        np.testing.assert_allclose(frames.se3_exp(tw), expm(hat), atol=1e-12)


def test_adjoint_and_inverse_consistency():
    rng = np.random.default_rng(2)
    A, B = _random_T(rng), _random_T(rng)
    np.testing.assert_allclose(frames.adjoint(A @ B), frames.adjoint(A) @ frames.adjoint(B), atol=1e-12)
    np.testing.assert_allclose(frames.invert_transform(A) @ A, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("hand_eye", ["default", "offaxis"])
def test_camera_twist_to_base_moves_the_camera_as_commanded(hand_eye):
    """Move the flange by the base-frame twist (p += v dt, R ← exp([ω] dt) R); the camera, rigidly
    attached, must then have moved by exp(v_c dt) in its own frame (to O(dt²))."""
    rng = np.random.default_rng(3)
    T_fc = DEFAULT_HAND_EYE.copy()
    if hand_eye == "offaxis":
        T_fc = _random_T(rng, offset=0.1)
    for _ in range(5):
        T_bf = _random_T(rng)
        v_c = rng.normal(size=6)
        v_b = frames.camera_twist_to_base(v_c, T_bf, T_fc)
        dt = 1e-6
        T_bf2 = T_bf.copy()
        T_bf2[:3, 3] += v_b[:3] * dt
        T_bf2[:3, :3] = expm(frames.skew(v_b[3:] * dt)) @ T_bf[:3, :3]
        T_bc, T_bc2 = T_bf @ T_fc, T_bf2 @ T_fc
        expected = T_bc @ frames.se3_exp(v_c * dt)
        np.testing.assert_allclose(T_bc2, expected, atol=1e-10)


def test_lever_arm_appears_off_axis():
    T_fc = np.eye(4)
    T_fc[:3, 3] = [0.1, 0.0, 0.0]
    v_f = frames.camera_twist_to_flange([0, 0, 0, 0, 0, 1.0], T_fc)  # camera spins about its own z
    # the flange origin, at −0.1 x from the camera, moves at ω × r = z × (−0.1 x) = −0.1 y
    np.testing.assert_allclose(v_f, [0, -0.1, 0, 0, 0, 1.0])


def test_twist_shape_checked():
    with pytest.raises(ValueError, match="6-vector"):
        frames.camera_twist_to_flange(np.zeros(4))
