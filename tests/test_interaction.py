"""Interaction matrices against finite differences of the features of a moved camera:
exact (analytic polygon moments) and through the whole rasteriser + extractor."""
import numpy as np
import pytest

from vservo import synthetic as syn
from rigmodel.camera import CameraIntrinsics
from vservo.features import Features, extract_features
from rigmodel.frames import invert_transform, se3_exp
from vservo.interaction import (SERVO_COLUMNS, moment_interaction, normalized_interaction,
                                servo_interaction)

INTR = CameraIntrinsics.from_fov(640, 480, 60.0)
SIZE = (0.12, 0.08)
Z = 0.3
POSE = syn.facing_pose(Z, x=0.012, y=-0.008, yaw=0.35)  # near the desired pose, off-centre
# steps: ~20–40 px of image motion per axis (binary-edge noise vs O(h²) truncation)
STEPS = np.array([0.01, 0.01, 0.02, 0.04, 0.04, 0.04])


def _moved(T, axis, h):
    """T_camera_target after the camera moved by the body twist h·e_axis."""
    tw = np.zeros(6)
    tw[axis] = h
    return invert_transform(se3_exp(tw)) @ T


def _fd(measure, axis, h):
    return (measure(_moved(POSE, axis, h)) - measure(_moved(POSE, axis, -h))) / (2 * h)


def _pixel_scale():
    """Each feature's change as the image motion it implies, in pixels: Δx_g·f_x, Δy_g·f_y,
    Δa·f_x f_y / perimeter (the boundary shift), Δα·√m00 (the motion of the outline's rim)."""
    px = syn.target_pixels(INTR, POSE, SIZE)
    perimeter = np.linalg.norm(px - np.roll(px, -1, axis=0), axis=1).sum()
    a_px = syn.target_features(POSE, SIZE).a * INTR.fx * INTR.fy
    return np.array([INTR.fx, INTR.fy, INTR.fx * INTR.fy / perimeter, np.sqrt(a_px)])


def _column_errors(measure, L, steps):
    """Per twist axis: ‖D(Δs_fd − L e_k)‖ / ‖D L e_k‖, D = _pixel_scale()."""
    D = _pixel_scale()
    return np.array([np.linalg.norm(D * (_fd(measure, k, steps[k]) - L[:, k])) / np.linalg.norm(D * L[:, k])
                     for k in range(6)])


def test_exact_finite_differences():
    f = syn.target_features(POSE, SIZE)
    L = moment_interaction(f, Z)
    fd = np.column_stack([_fd(lambda T: syn.target_features(T, SIZE).vector, k, 1e-6) for k in range(6)])
    np.testing.assert_allclose(fd, L, atol=1e-6 * np.abs(L).max())
    assert abs(L[3, 3]) > 1e-3 and abs(L[3, 4]) > 1e-3  # α does depend on ω_x, ω_y here


def test_rasterised_finite_differences_within_2_percent():
    L = moment_interaction(syn.target_features(POSE, SIZE), Z)
    errors = _column_errors(lambda T: extract_features(syn.render_target(INTR, T, size=SIZE), INTR).vector,
                            L, STEPS)
    assert errors.max() < 0.02, errors


def test_closed_forms_of_chaumette():
    f = syn.target_features(POSE, SIZE)
    L = moment_interaction(f, Z)
    xg, yg, a = f.xg, f.yg, f.a
    n20, n11, n02 = (m / a for m in f.mu[:3])
    np.testing.assert_allclose(L[0], [-1 / Z, 0, xg / Z, xg * yg + 4 * n11, -(1 + xg**2 + 4 * n20), yg], atol=1e-12)
    np.testing.assert_allclose(L[1], [0, -1 / Z, yg / Z, 1 + yg**2 + 4 * n02, -xg * yg - 4 * n11, -xg], atol=1e-12)
    np.testing.assert_allclose(L[2], [0, 0, 2 * a / Z, 3 * a * yg, -3 * a * xg, 0], atol=1e-12)
    np.testing.assert_allclose(L[3, [0, 1, 2, 5]], [0, 0, 0, -1], atol=1e-12)


def test_servo_interaction_is_the_column_subset():
    f = syn.target_features(POSE, SIZE)
    d = syn.target_features(syn.facing_pose(Z), SIZE)
    np.testing.assert_allclose(servo_interaction(f, Z), moment_interaction(f, Z)[:, SERVO_COLUMNS], atol=1e-12)
    Ln = normalized_interaction(f, Z, desired_area=d.a, desired_depth=Z)
    np.testing.assert_allclose(servo_interaction(f, Z, "normalized", desired_area=d.a, desired_depth=Z),
                               Ln[:, SERVO_COLUMNS], atol=1e-12)
    # by-value features (no central moments) still give the servo matrix
    byval = Features.from_values(f.xg, f.yg, f.a, f.alpha)
    np.testing.assert_allclose(servo_interaction(byval, Z), servo_interaction(f, Z))
    with pytest.raises(ValueError, match="central moments"):
        moment_interaction(byval, Z)


def test_normalized_set_finite_differences_and_decoupling():
    d = syn.target_features(syn.facing_pose(Z), SIZE)
    f = syn.target_features(POSE, SIZE)
    L = normalized_interaction(f, Z, desired_area=d.a, desired_depth=Z)

    def s_n(T):
        g = syn.target_features(T, SIZE)
        an = Z * np.sqrt(d.a / g.a)
        return np.array([an * g.xg, an * g.yg, an, g.alpha])

    fd = np.column_stack([_fd(s_n, k, 1e-6) for k in range(6)])
    np.testing.assert_allclose(fd, L, atol=1e-6 * np.abs(L).max())
    # translation block is −I at a parallel pose: x_n, y_n, a_n move only with v_x, v_y, v_z
    np.testing.assert_allclose(L[:3, :3], -np.eye(3), atol=1e-9)


def test_bad_depth_and_invalid_features():
    f = syn.target_features(POSE, SIZE)
    with pytest.raises(ValueError, match="depth"):
        moment_interaction(f, -1.0)
    with pytest.raises(ValueError, match="invalid"):
        servo_interaction(Features.invalid("lost"), Z)
