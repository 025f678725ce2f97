"""Visual features as objects: every interaction matrix against finite differences of exact polygon
moments, the tilt invariants' properties and conditioning, the roll from the corners' homography,
the α branch followed through ±90°, and the feature sets."""
import math

import numpy as np
import pytest

from rigmodel.frames import invert_transform, se3_exp
from rigmodel.kinematics import rotation_exp
from vservo.vision import synthetic as syn
from vservo.vision.features import Features, wrap_half_pi
from vservo.vision.visual_features import (
    FEATURE_SETS,
    Alpha,
    Area,
    Centroid,
    Corners,
    NormalizedArea,
    NormalizedCentroid,
    TiltInvariants,
    homography,
    make_feature_set,
    roll_estimate,
)

SIZE = (0.06, 0.04)
Z = 0.10
DESIRED = syn.target_features(syn.facing_pose(Z, yaw=math.pi / 2), SIZE, order=5)
FEATURES = (Centroid, Area, Alpha, NormalizedCentroid, NormalizedArea, TiltInvariants, Corners)


def _moved(T, axis, h):
    tw = np.zeros(6)
    tw[axis] = h
    return invert_transform(se3_exp(tw)) @ T


def _exact(T):
    return syn.target_features(T, SIZE, order=5)


def _tilted(tilt, beta, roll=0.0, depth=Z, x=0.0, y=0.0):
    """T_camera_target of the desired camera moved to (x, y, depth), then turned about its own centre: rolled
    by `roll` about the optical axis and tilted by `tilt` about the in-plane axis at angle `beta`."""
    R = rotation_exp(np.array([0.0, 0.0, roll])) @ rotation_exp(tilt * np.array([math.cos(beta), math.sin(beta), 0]))
    T_tc = invert_transform(syn.facing_pose(depth, x=x, y=y, yaw=math.pi / 2))
    T_tc[:3, :3] = T_tc[:3, :3] @ R
    return invert_transform(T_tc)


@pytest.mark.parametrize("cls", FEATURES, ids=lambda c: c.__name__)
@pytest.mark.parametrize("pose", [syn.facing_pose(0.12, x=0.01, y=-0.006, yaw=0.4),
                                  syn.facing_pose(0.09, x=-0.012, y=0.004, yaw=2.0)], ids=["yaw0.4", "yaw2.0"])
def test_interaction_matrix_matches_finite_differences(cls, pose):
    """At poses parallel to the target (the matrices' model), every column within 1e-6 of the largest entry."""
    feature = cls(DESIRED, Z)
    f = _exact(pose)
    if cls is Corners:
        feature.begin(f, None)
        feature.error(f)  # matches the corners to the desired ones; the same matching below

    def value(T):
        g = _exact(T)
        return feature.value(g) if cls is not Corners else feature._match(g).ravel()

    L = feature.interaction(f, pose[2, 3])
    fd = np.column_stack([(value(_moved(pose, k, 1e-6)) - value(_moved(pose, k, -1e-6))) / 2e-6 for k in range(6)])
    np.testing.assert_allclose(L, fd, atol=1e-6 * np.abs(L).max())
    assert L.shape == (len(feature.names), 6)


def test_interaction_at_current_desired_and_mean():
    f = _exact(syn.facing_pose(0.13, x=0.01, yaw=1.9))
    ft = TiltInvariants(DESIRED, Z)
    L = ft.interaction(f, Z * math.sqrt(DESIRED.a / f.a))  # the area's depth estimate: exact here
    np.testing.assert_allclose(L, ft.interaction(f, 0.13), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(ft.interaction_at(f, "current"), L)
    np.testing.assert_array_equal(ft.interaction_at(f, "desired"), ft.L_star)
    np.testing.assert_allclose(ft.interaction_at(f, "mean"), 0.5 * (L + ft.L_star))


def test_normalized_translation_block_is_minus_identity():
    f = _exact(syn.facing_pose(0.13, x=0.01, y=0.02, yaw=0.7))
    L = np.vstack([NormalizedCentroid(DESIRED, Z).interaction(f, 0.13),
                   NormalizedArea(DESIRED, Z).interaction(f, 0.13)])
    np.testing.assert_allclose(L[:, :3], -np.eye(3), atol=1e-12)


def test_tilt_invariants_vanish_parallel_and_grow_with_tilt():
    """s_x = s_y = 0 for the rectangle seen parallel, wherever and however turned; a tilt makes them
    grow linearly; at the desired pose ∂(s_x, s_y)/∂(ω_x, ω_y) has singular values 0.39 and 0.29."""
    ft = TiltInvariants(DESIRED, Z)
    for T in (syn.facing_pose(0.07, x=0.02, yaw=0.3), syn.facing_pose(0.2, y=-0.03, yaw=-1.2)):
        np.testing.assert_allclose(ft.value(_exact(T)), 0.0, atol=1e-12)
    sv = np.linalg.svd(ft.L_star[:, 3:5], compute_uv=False)
    np.testing.assert_allclose(sv, [0.386, 0.290], atol=2e-3)
    np.testing.assert_allclose(ft.L_star[:, [0, 1, 2, 5]], 0.0, atol=1e-12)
    small, double = (ft.value(_exact(_tilted(t, 0.7))) for t in (0.01, 0.02))
    np.testing.assert_allclose(double, 2 * small, rtol=0.02)


def test_tilt_invariants_stay_positive_definite_over_the_roll():
    """L(θ) L*⁻¹ on (ω_x, ω_y) keeps eigenvalues with positive real part for rolls up to ±90°, so the
    constant L* of the desired pose drives the tilt the right way from any roll."""
    ft = TiltInvariants(DESIRED, Z)
    C_inv = np.linalg.inv(ft.L_star[:, 3:5])
    for roll in np.radians(np.linspace(-90, 90, 19)):
        f = _exact(syn.facing_pose(Z, yaw=math.pi / 2 + roll))
        eig = np.linalg.eigvals(ft.interaction(f, Z)[:, 3:5] @ C_inv)
        assert eig.real.min() > 0.5, (math.degrees(roll), eig)


def test_homography_maps_the_points():
    rng = np.random.default_rng(0)
    src = rng.uniform(-1, 1, (4, 2))
    H_true = np.array([[1.1, 0.1, 0.2], [-0.2, 0.9, 0.1], [0.05, -0.1, 1.0]])
    dst = (np.c_[src, np.ones(4)] @ H_true.T)
    dst = dst[:, :2] / dst[:, 2:]
    np.testing.assert_allclose(homography(src, dst), H_true, atol=1e-12)


def test_roll_estimate_is_the_twist_of_the_camera_rotation():
    """From exact corners of tilted, rolled, shifted views: φ = −roll exactly (the twist about the optical
    axis of R_desired→current; tilts have none), the matching's shift puts each corner on its desired one,
    and a roll within 2° of ±90° is flagged ambiguous."""
    rng = np.random.default_rng(1)
    for _ in range(40):
        roll, tilt, beta = math.radians(rng.uniform(-89, 89)), math.radians(rng.uniform(0, 20)), rng.uniform(0, 6.3)
        T = _tilted(tilt, beta, roll, depth=rng.uniform(0.08, 0.14), x=rng.uniform(-0.02, 0.02))
        f = _exact(T)
        est = roll_estimate(DESIRED.corners, f.corners)
        assert est.phi == pytest.approx(-roll, abs=1e-9)
        assert est.ambiguous == (abs(math.degrees(roll)) > 88.0)
        # the matched corners are the images of the same physical corners
        matched = np.roll(f.corners, -est.shift, axis=0)
        order = syn.project(T, syn.target_corners(SIZE))
        i = int(np.argmin(np.sum((order - matched[0]) ** 2, axis=1)))
        j = int(np.argmin(np.sum((syn.project(syn.facing_pose(Z, yaw=math.pi / 2), syn.target_corners(SIZE))
                                  - DESIRED.corners[0]) ** 2, axis=1)))
        assert i == j
    square = syn.target_features(syn.facing_pose(Z), (0.05, 0.05)).corners
    assert roll_estimate(square, square) is None  # a square's quarter turns are all rigid: no half turn to pick


def test_alpha_follows_its_branch_through_ninety_degrees():
    """A camera rolled 86° and tilted 20° sees the image turned past 90° (the plain wrap would pick the
    mirror, a turn of −88°): the error starts on the branch of φ = 86° and stays continuous as the roll
    grows past 90°."""
    fs = make_feature_set("moments", DESIRED, Z)
    fs.reset()
    views = [_exact(_tilted(math.radians(20), 2.4, -math.radians(r))) for r in (86.0, 88.0, 92.0, 96.0)]
    assert wrap_half_pi(views[0].alpha - DESIRED.alpha) < -math.radians(85)
    errors = [fs.error(views[0])[-1]] + [fs.moment_error(f)[3] for f in views[1:]]
    assert fs.roll.phi == pytest.approx(math.radians(86.0), abs=1e-9) and not fs.roll.ambiguous
    assert errors[0] > math.pi / 2 and np.all(np.diff(errors) > 0)


def test_feature_sets_and_their_needs():
    sets = {name: make_feature_set(name, DESIRED, Z) for name in FEATURE_SETS}
    assert sets["moments"].names == ("x_n", "y_n", "a_n", "s_x", "s_y", "alpha") and sets["moments"].order == 4
    assert sets["paper"].names == ("x_g", "y_g", "a", "alpha") and sets["paper"].columns == (0, 1, 2, 5)
    assert len(sets["points"].names) == 8 and sets["points"].needs_corners
    assert [s.tilt_hold for s in sets.values()] == [False, True, False]
    byval = Features.from_values(DESIRED.xg, DESIRED.yg, DESIRED.a, DESIRED.alpha)
    make_feature_set("paper", byval, Z)
    with pytest.raises(ValueError, match="by value support only 'paper'"):
        make_feature_set("moments", byval, Z)
    with pytest.raises(ValueError, match="corners"):
        make_feature_set("points", byval, Z)
    with pytest.raises(ValueError, match="choose one of moments, paper, points"):
        make_feature_set("sift", DESIRED, Z)


def test_converged_adds_the_tilt_and_the_corners():
    from types import SimpleNamespace

    from rigmodel.camera import CameraIntrinsics
    intr = CameraIntrinsics(fx=250.0, fy=250.0, cx=159.5, cy=119.5, width=320, height=240)
    tol = SimpleNamespace(centroid_px=1.0, area=0.01, alpha_deg=0.5)
    for name, tilt_deg, expected in (("moments", 0.3, True), ("moments", 1.0, False), ("points", 0.3, True),
                                     ("points", 3.0, False)):
        fs = make_feature_set(name, DESIRED, Z)
        fs.reset()
        T = invert_transform(se3_exp([0, 0, 0, math.radians(tilt_deg), 0, 0])) @ syn.facing_pose(Z, yaw=math.pi / 2)
        T[:3, 3] = [0.0, 0.0, Z]  # keep the centroid put: only the tilt differs
        f = _exact(T)
        e = fs.error(f)
        assert fs.converged(np.zeros(4), e, tol, intr) == expected, (name, tilt_deg)
    assert not fs.converged(np.array([0.0, 0.0, 0.02 * DESIRED.a, 0.0]), np.zeros(8), tol, intr)
