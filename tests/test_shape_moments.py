"""The moment set's tilt rows for a target that is not centrally symmetric (`ShapeMoments`): the complex moments
of orders 3 and 4 in the target's frame, checked against direct sums, analytic projections, finite
differences, and a free-flying camera servoed from ±170° with noisy outlines."""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from rigmodel.frames import invert_transform, se3_exp
from rigmodel.kinematics import rotation_exp, rotation_log
from vservo.vision.control import VisualServoLaw
from vservo.vision.features import central_from_raw, features_from_central, mu_tuple
from vservo.vision.synthetic import facing_pose, polygon_moments, project
from vservo.vision.visual_features import ShapeMoments, TiltInvariants, complex_moment_terms

sys.path.insert(0, str(Path(__file__).parent))
from test_integration_targets import ARROW  # noqa: E402

#: An L: not centrally symmetric and, unlike the arrow, without a mirror axis.
ELL = np.array([[-0.03, -0.02], [0.03, -0.02], [0.03, -0.005], [-0.01, -0.005], [-0.01, 0.02], [-0.03, 0.02]])
Z = 0.1


def outline_features(outline, T_camera_target, noise=None):
    """Exact order-5 features of the planar polygon `outline` seen from T_camera_target; `noise` (N, 2) is added
    to its projected vertices (normalized coordinates)."""
    xy = project(T_camera_target, np.hstack([outline, np.zeros((len(outline), 1))]))
    if noise is not None:
        xy = xy + noise
    raw = np.zeros((6, 6))
    for key, v in polygon_moments(xy, 5).items():
        raw[int(key[1]), int(key[2])] = v
    mu = central_from_raw(raw)
    return features_from_central(float(raw[1, 0] / raw[0, 0]), float(raw[0, 1] / raw[0, 0]), float(raw[0, 0]),
                                 mu_tuple(mu), central=mu)


def test_the_complex_moment_expansion_is_the_sum_over_points():
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, 50))
    z = x + 1j * y
    mu = {(i, j): float(np.sum(x ** i * y ** j)) for i in range(6) for j in range(6 - i)}
    for p, q in ((2, 0), (2, 1), (3, 0), (3, 1), (4, 0), (2, 2)):
        direct = np.sum(z ** p * np.conj(z) ** q)
        assert abs(sum(c * mu[ij] for ij, c in complex_moment_terms(p, q).items()) - direct) < 1e-9 * abs(direct)


@pytest.mark.parametrize("outline", [ARROW, ELL], ids=["arrow", "L"])
def test_parallel_views_differ_only_in_tilt(outline):
    """Seen parallel, anywhere in the image, at any depth and turned by any angle, the 8 values are those of the
    desired view; a tilt moves them at first order."""
    desired = outline_features(outline, facing_pose(Z))
    law = VisualServoLaw(desired, Z)
    ft = law.features.tilt
    assert isinstance(ft, ShapeMoments) and law.features.order == 5
    for x, y, depth, yaw in ((0.01, -0.02, 0.14, 2.9), (-0.02, 0.01, 0.08, -1.2), (0.0, 0.0, 0.1, math.pi)):
        f = outline_features(outline, facing_pose(depth, x=x, y=y, yaw=yaw))
        law.features.reset()
        law.features.begin(f)
        np.testing.assert_allclose(ft.value(f), ft.s_star, atol=1e-9)
    tilted = facing_pose(Z)
    tilted[:3, :3] = rotation_exp(np.radians([1.0, 0.0, 0.0]))
    tilted[:3, 3] = (0, 0, Z)
    assert np.abs(ft.value(outline_features(outline, tilted)) - ft.s_star).max() > 1e-3


@pytest.mark.parametrize("outline", [ARROW, ELL], ids=["arrow", "L"])
def test_the_interaction_matrix_is_the_finite_difference(outline):
    """L of the 8 rows against their change when the camera moves by each twist axis for 1e-6 s: every axis at a
    parallel pose off centre and rolled by 140°; the rotation axes (which do not depend on the plane's depth,
    the only place where L assumes the plane parallel) also at a pose tilted by 12°."""
    desired = outline_features(outline, facing_pose(Z))
    ft = VisualServoLaw(desired, Z).features.tilt
    tilted = facing_pose(Z, x=0.008, yaw=math.radians(140))
    tilted[:3, :3] = tilted[:3, :3] @ rotation_exp(np.radians([12.0, -5.0, 0.0]))
    h = 1e-6
    for T0, axes in ((facing_pose(0.12, x=0.01, y=-0.006, yaw=math.radians(140)), range(6)), (tilted, (3, 4, 5))):
        f0 = outline_features(outline, T0)
        L = ft.interaction(f0, float(T0[2, 3]))
        for k in axes:
            moved = outline_features(outline, invert_transform(se3_exp(np.eye(6)[k] * h)) @ T0)
            np.testing.assert_allclose((ft.value(moved) - ft.value(f0)) / h, L[:, k], atol=1e-4 + 1e-4 * np.abs(L).max(),
                                       err_msg=f"twist axis {k}")
    Lp = ft.interaction(outline_features(outline, facing_pose(Z, yaw=0.4)), Z)
    assert np.abs(Lp[:, [0, 1, 2, 5]]).max() < 1e-9 and np.linalg.svd(Lp[:, 3:5], compute_uv=False)[-1] > 0.05


def _start(rng, T_desired, roll_deg):
    T_tc = invert_transform(T_desired)
    T_tc[:3, :3] = T_tc[:3, :3] @ rotation_exp(np.array([0.0, 0.0, math.radians(rng.uniform(-roll_deg, roll_deg))]))
    T_tc[:3, 3] += T_tc[:3, :3] @ rng.uniform(-0.02, 0.02, 3)
    return invert_transform(T_tc)


def _servo_errors(outline, noise_px, runs=12, steps=70):
    """(mm, deg) pose errors of a free-flying camera servoed from rolls up to ±170° with the vertices' noise."""
    T_desired = facing_pose(Z, yaw=math.pi / 2)
    desired = outline_features(outline, T_desired)
    law = VisualServoLaw(desired, Z, gain=3.0, max_linear=0.2, max_angular=math.pi / 4)
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(runs):
        T = _start(rng, T_desired, 170.0)
        law.reset()
        for _ in range(steps):
            out = law.compute(outline_features(outline, T, rng.normal(0, noise_px / 250.0, (len(outline), 2))))
            assert out.valid, out.reason
            T = invert_transform(se3_exp(out.v_c * 0.1)) @ T
        a, b = invert_transform(T), invert_transform(T_desired)
        errors.append((1e3 * np.linalg.norm(a[:3, 3] - b[:3, 3]),
                       math.degrees(np.linalg.norm(rotation_log(b[:3, :3].T @ a[:3, :3])))))
    return np.array(errors)


def test_the_arrow_is_servoed_from_170_degrees_within_1_mm_through_outline_noise():
    """Exact features: every start ends on the desired pose; with 0.05 px of noise on each vertex (f = 250 px)
    every start still ends within 1 mm / 0.5° (measured: at most 0.53 mm / 0.29°; the derotated third-order
    s_x, s_y that these rows replace ended up to 1.27 mm / 0.71° away on the same runs)."""
    assert np.abs(_servo_errors(ARROW, 0.0, runs=4)).max() < 1e-3
    noisy = _servo_errors(ARROW, 0.05)
    assert noisy[:, 0].max() < 1.0 and noisy[:, 1].max() < 0.5, noisy


def test_the_symmetric_rectangle_keeps_s_x_s_y():
    rectangle = np.array([[-0.03, -0.02], [0.03, -0.02], [0.03, 0.02], [-0.03, 0.02]])
    law = VisualServoLaw(outline_features(rectangle, facing_pose(Z)), Z)
    assert isinstance(law.features.tilt, TiltInvariants) and law.features.order == 4
    assert law.features.names == ("x_n", "y_n", "a_n", "s_x", "s_y", "alpha")


def _pose_scatter_ratio(outline, T0=None):
    """The camera pose's scatter (linearized, position and rotation stacked) that white noise on the outline's
    projected vertices causes through the moment set's least-squares step, over the least it can be (the
    vertices themselves as the features: the Gauss–Markov bound)."""
    T0 = facing_pose(Z, yaw=0.3) if T0 is None else T0
    law = VisualServoLaw(outline_features(outline, T0), Z)
    fs = law.features
    fs.begin(outline_features(outline, T0))
    h = 1e-7
    n = 2 * len(outline)
    xy = project(T0, np.hstack([outline, np.zeros((len(outline), 1))]))
    J_pose = np.column_stack([(fs.error(outline_features(outline, invert_transform(se3_exp(np.eye(6)[k] * h)) @ T0))
                               - fs.error(outline_features(outline, T0))) / h for k in range(6)])
    J_noise = np.column_stack([(fs.error(outline_features(outline, T0, np.eye(n)[j].reshape(-1, 2) * h))
                                - fs.error(outline_features(outline, T0))) / h for j in range(n)])
    J_vertices = np.column_stack([(project(invert_transform(se3_exp(np.eye(6)[k] * h)) @ T0,
                                           np.hstack([outline, np.zeros((len(outline), 1))])) - xy).ravel() / h
                                  for k in range(6)])
    spread = np.linalg.pinv(J_pose) @ J_noise
    best = np.linalg.pinv(J_vertices)
    return math.sqrt(np.trace(spread @ spread.T) / np.trace(best @ best.T))


@pytest.mark.parametrize("outline, most", [(ARROW, 1.8), (ELL, 1.6),
                                           (np.array([[-0.03, -0.02], [0.03, -0.02], [0.03, 0.02], [-0.03, 0.02]]), 1.1)],
                         ids=["arrow", "L", "rectangle (s_x, s_y)"])
def test_outline_noise_moves_the_pose_little_more_than_the_least_it_can(outline, most):
    """Measured: the arrow 1.63× the bound, the L 1.42×, the rectangle with its s_x, s_y 1.04×."""
    assert 1.0 <= _pose_scatter_ratio(outline) < most
