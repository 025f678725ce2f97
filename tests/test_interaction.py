"""Interaction matrices against finite differences of the features of a moved camera:
exact (analytic polygon moments, central moments up to order 4, points) and through the whole
rasteriser + extractor."""
import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import invert_transform, se3_exp
from vservo.vision import synthetic as syn
from vservo.vision.features import Features, extract_features
from vservo.vision.interaction import central_array, central_moment_row, moment_interaction, point_rows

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


@pytest.mark.parametrize("yaw", [0.35, 1.4])
def test_central_moment_rows_up_to_order_4(yaw):
    """L_μij (Chaumette's closed form, A = B = 0) against finite differences of exact moments, i + j ≤ 4."""
    pose = syn.facing_pose(Z, x=-0.01, y=0.015, yaw=yaw)
    f = syn.target_features(pose, SIZE, order=5)
    mu = central_array(f, 5)
    for i, j in [(i, s - i) for s in range(2, 5) for i in range(s + 1)]:
        L = central_moment_row(mu, f.xg, f.yg, Z, i, j)
        fd = np.array([(syn.target_features(_moved(pose, k, 1e-6), SIZE, order=5).central[i, j]
                        - syn.target_features(_moved(pose, k, -1e-6), SIZE, order=5).central[i, j]) / 2e-6
                       for k in range(6)])
        np.testing.assert_allclose(L, fd, atol=1e-6 * np.abs(L).max(), err_msg=f"mu{i}{j}")


def test_point_rows_at_a_tilted_pose():
    """The point interaction is exact at any pose given each point's depth."""
    pose = invert_transform(se3_exp([0.01, -0.02, 0.0, 0.3, -0.2, 0.1])) @ POSE
    corners = syn.target_corners(SIZE)
    depths = (corners @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    L = point_rows(syn.project(pose, corners), depths)
    fd = np.column_stack([(syn.project(_moved(pose, k, 1e-6), corners) - syn.project(_moved(pose, k, -1e-6), corners)
                           ).ravel() / 2e-6 for k in range(6)])
    np.testing.assert_allclose(L, fd, atol=1e-6 * np.abs(L).max())
    with pytest.raises(ValueError, match="depths"):
        point_rows(np.zeros((4, 2)), [0.1, 0.1, -0.1, 0.1])


def test_features_by_value_have_unknown_tilt_columns():
    f = syn.target_features(POSE, SIZE)
    byval = Features.from_values(f.xg, f.yg, f.a, f.alpha)
    L, L_full = moment_interaction(byval, Z), moment_interaction(f, Z)
    assert np.isnan(L[[0, 1, 3]][:, [3, 4]]).all()
    cols = [0, 1, 2, 5]
    np.testing.assert_array_equal(L[:, cols], L_full[:, cols])
    np.testing.assert_array_equal(L[2], L_full[2])  # the area needs no central moments


def test_bad_depth_and_invalid_features():
    f = syn.target_features(POSE, SIZE)
    with pytest.raises(ValueError, match="depth"):
        moment_interaction(f, -1.0)
    with pytest.raises(ValueError, match="invalid"):
        moment_interaction(Features.invalid("lost"), Z)
    with pytest.raises(ValueError, match="order 4"):
        central_array(f, 4)
