"""vservo.vision.pbvs: the pose error's interaction matrix against finite differences along each twist axis,
and a free-flying camera converging to the desired pose from random starts (ViSP's PBVS)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import invert_transform, se3_exp
from vservo.loop.servo import Tolerances
from vservo.settings import DEFAULTS
from vservo.vision.features import Features
from vservo.vision.pbvs import VARIANTS, PoseServoLaw, pose_error, pose_interaction, rotation_vector

INTR = CameraIntrinsics(600.0, 600.0, 319.5, 239.5, 640, 480)
FACING = np.diag([1.0, -1.0, -1.0])   # the tag's z towards the camera, its y up in the image


def transform(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


DESIRED = transform(FACING, [0.01, -0.02, 0.3])   # T_cd_o


def random_rotation(rng, max_angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return se3_exp(np.concatenate([np.zeros(3), axis * rng.uniform(0.0, max_angle)]))[:3, :3]


def start_pose(rng, max_angle=1.2, max_offset=0.1) -> np.ndarray:
    """T_o_c: the desired camera pose moved by a random rotation about its centre and a random offset."""
    T_o_cd = invert_transform(DESIRED)
    move = transform(random_rotation(rng, max_angle), rng.uniform(-max_offset, max_offset, 3))
    return T_o_cd @ move


def seen(T_o_c) -> Features:
    """What a tag detector reports: the target's pose T_c_o (features otherwise unused by the law)."""
    return Features(0.0, 0.0, 0.01, 0.0, T_camera_target=invert_transform(T_o_c), tag_id=0)


def test_rotation_vector_is_the_log_map_up_to_a_half_turn():
    rng = np.random.default_rng(0)
    for angle in (0.0, 1e-9, 1e-4, 0.5, 2.0, math.pi - 1e-2, math.pi - 1e-5, math.pi):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R = se3_exp(np.concatenate([np.zeros(3), angle * axis]))[:3, :3]
        tu = rotation_vector(R)
        assert np.linalg.norm(tu) == pytest.approx(angle, abs=1e-9)
        assert se3_exp(np.concatenate([np.zeros(3), tu]))[:3, :3] == pytest.approx(R, abs=1e-9)


@pytest.mark.parametrize("variant", VARIANTS)
def test_interaction_matches_finite_differences_along_each_twist_axis(variant):
    """ė = L v_c: moving the camera by exp(±h e_k) (T_o_c ← T_o_c·exp(h e_k)) changes e by ±h L[:, k]."""
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(5):
        T_o_c = start_pose(rng, max_angle=2.5, max_offset=0.2)
        L = pose_interaction(invert_transform(T_o_c), DESIRED, variant)
        for k in range(6):
            step = np.zeros(6)
            step[k] = h
            e_plus = pose_error(invert_transform(T_o_c @ se3_exp(step)), DESIRED, variant)
            e_minus = pose_error(invert_transform(T_o_c @ se3_exp(-step)), DESIRED, variant)
            assert (e_plus - e_minus) / (2 * h) == pytest.approx(L[:, k], abs=1e-6)


def test_error_is_the_current_camera_in_the_desired_frame():
    """cdMc: e_t = cd_t_c, θu of cdRc; at the desired pose e = 0; cMo: e_t = c_t_o − cd_t_o."""
    offset = transform(np.eye(3), [0.02, 0.0, -0.01])            # T_cd_c
    T_o_c = invert_transform(DESIRED) @ offset
    e = pose_error(invert_transform(T_o_c), DESIRED)
    assert e == pytest.approx([0.02, 0.0, -0.01, 0, 0, 0], abs=1e-12)
    assert pose_error(DESIRED, DESIRED) == pytest.approx(np.zeros(6), abs=1e-12)
    e_cmo = pose_error(invert_transform(T_o_c), DESIRED, "cMo")
    assert e_cmo[:3] == pytest.approx(invert_transform(T_o_c)[:3, 3] - DESIRED[:3, 3])


@pytest.mark.parametrize("variant", VARIANTS)
def test_free_flying_camera_converges_from_20_random_poses(variant):
    """v_c·dt applied to the camera (T_o_c ← T_o_c·exp(v_c dt)), the pose re-computed exactly: every start
    (rotations up to 170°, offsets up to 10 cm) ends within 1e-6 m and 1e-6 rad, saturated at first."""
    rng = np.random.default_rng(2)
    dt = 0.1
    law = PoseServoLaw(DESIRED, gain=4.0, max_linear=0.2, max_angular=1.0, variant=variant)
    for trial in range(20):
        T_o_c = start_pose(rng, max_angle=math.radians(170.0))
        saturated = False
        for _ in range(300):
            out = law.compute(seen(T_o_c))
            assert out.valid
            saturated |= out.saturated
            T_o_c = T_o_c @ se3_exp(out.v_c * dt)
            T_cd_c = DESIRED @ T_o_c
            if np.linalg.norm(T_cd_c[:3, 3]) < 1e-6 and np.linalg.norm(rotation_vector(T_cd_c[:3, :3])) < 1e-6:
                break
        else:
            pytest.fail(f"trial {trial}: not converged, error {pose_error(invert_transform(T_o_c), DESIRED, variant)}")
        assert saturated, f"trial {trial}: the start should saturate the twist"


@pytest.mark.parametrize("variant", VARIANTS)
def test_exact_pose_error_decays_by_one_minus_gain_dt_per_iteration(variant):
    """The servo's K = 3/s, dt = 0.1 s, an exact pose, the camera moved by exp(v_c dt) (unsaturated): θu keeps
    its axis and falls by exactly 1 − K dt = 0.7 per iteration (cdRc·exp(−K dt θu) = exp((1 − K dt) θu));
    with "cdMc", cd_t_c ← (I − K dt V(−K dt θu)) cd_t_c, i.e. 0.7·cd_t_c turned by at most
    K dt (φ/2 + φ²/6)·‖cd_t_c‖, φ = K dt θ (se3_exp's V)."""
    rng = np.random.default_rng(4)
    decay = 1.0 - DEFAULTS.gain * DEFAULTS.dt
    law = PoseServoLaw(DESIRED, variant=variant)
    for _ in range(5):
        T_o_c = start_pose(rng, max_angle=0.2, max_offset=0.02)
        e0 = e = pose_error(invert_transform(T_o_c), DESIRED, variant)
        for k in range(1, 16):
            out = law.compute(seen(T_o_c))
            assert not out.saturated
            T_o_c = T_o_c @ se3_exp(out.v_c * DEFAULTS.dt)
            e, previous = pose_error(invert_transform(T_o_c), DESIRED, variant), e
            assert e[3:] == pytest.approx(decay ** k * e0[3:], abs=1e-12)
            if variant == "cdMc":
                phi = DEFAULTS.gain * DEFAULTS.dt * np.linalg.norm(previous[3:])
                bound = DEFAULTS.gain * DEFAULTS.dt * (phi / 2 + phi ** 2 / 6) * np.linalg.norm(previous[:3])
                assert np.linalg.norm(e[:3] - decay * previous[:3]) <= bound + 1e-15


def test_exact_pose_converges_at_the_iteration_the_decay_predicts():
    """A start whose cd_t_c lies along its rotation axis (20 mm, 10°): with an exact pose e_k = 0.7^k e₀, so the
    law's criterion (‖cd_t_c‖ < 1 px · Z*/f_x = 0.5 mm, θ < 0.5°) first holds at k = max(⌈ln(0.5/20)/ln 0.7⌉,
    ⌈ln(0.5/10)/ln 0.7⌉) = max(11, 9) = 11: the pose law needs no more iterations than its decay."""
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    T_cd_c = transform(se3_exp(np.concatenate([np.zeros(3), math.radians(10.0) * axis]))[:3, :3], 0.02 * axis)
    T_o_c = invert_transform(DESIRED) @ T_cd_c
    law, tol = PoseServoLaw(DESIRED), Tolerances()
    decay = math.log(1.0 - DEFAULTS.gain * DEFAULTS.dt)
    expected = max(math.ceil(math.log(0.5 / 20.0) / decay), math.ceil(math.log(0.5 / 10.0) / decay))
    k = 0
    while not law.converged(out := law.compute(seen(T_o_c)), tol, INTR):
        T_o_c = T_o_c @ se3_exp(out.v_c * DEFAULTS.dt)
        k += 1
        assert k < 30, "not converged"
    assert k == expected == 11
    assert np.linalg.norm(out.error[:3]) == pytest.approx(0.02 * 0.7 ** 11, rel=1e-9)


def test_cdmc_law_moves_the_camera_centre_on_a_straight_line():
    """With "cdMc", v = −K cdRcᵀ cd_t_c: the centre moves straight towards the desired one (no saturation;
    in continuous time: the steps of 1 ms bend it by O(dt))."""
    rng = np.random.default_rng(3)
    T_o_c = start_pose(rng, max_angle=1.0)
    law = PoseServoLaw(DESIRED, gain=1.0, max_linear=math.inf, max_angular=math.inf)
    start = (DESIRED @ T_o_c)[:3, 3]
    for _ in range(100):
        T_o_c = T_o_c @ se3_exp(law.compute(seen(T_o_c)).v_c * 1e-3)
        centre = (DESIRED @ T_o_c)[:3, 3]
        assert np.linalg.norm(np.cross(centre, start)) / np.linalg.norm(start) ** 2 < 5e-5
    assert np.linalg.norm(centre) < 0.91 * np.linalg.norm(start)   # and it came closer: e^(−0.1)


def test_saturation_scales_the_whole_twist():
    T_o_c = invert_transform(DESIRED) @ transform(np.eye(3), [0.1, 0.0, 0.0])
    free = PoseServoLaw(DESIRED, gain=1.0, max_linear=math.inf, max_angular=math.inf).compute(seen(T_o_c))
    capped = PoseServoLaw(DESIRED, gain=1.0, max_linear=0.01, max_angular=math.inf).compute(seen(T_o_c))
    assert not free.saturated and capped.saturated
    assert np.linalg.norm(capped.v_c[:3]) == pytest.approx(0.01)
    assert capped.v_c == pytest.approx(free.v_c * 0.01 / np.linalg.norm(free.v_c[:3]))


def test_no_pose_or_lost_target_gives_zero_velocity_and_a_reason():
    law = PoseServoLaw(DESIRED)
    lost = law.compute(Features.invalid("tag 0 (apriltag:36h11) not in view (seen: none)"))
    assert not lost.valid and not lost.v_c.any() and "not in view" in lost.reason
    assert np.isnan(lost.error).all() and lost.error.shape == (6,)
    blind = law.compute(Features(0.0, 0.0, 0.01, 0.0))
    assert not blind.valid and not blind.v_c.any() and "--tag-size" in blind.reason
    bad = law.compute(Features(0.0, 0.0, 0.01, 0.0, T_camera_target=np.full((4, 4), np.nan)))
    assert not bad.valid and "finite" in bad.reason


def test_converged_by_the_pose_tolerances():
    """θ < α tolerance and ‖cd_t_c‖·f_x/Z* < centroid tolerance (0.5 mm at 0.3 m for 1 px, f = 600)."""
    law = PoseServoLaw(DESIRED)
    tol = Tolerances(centroid_px=1.0, area=0.01, alpha_deg=0.5)
    for variant in VARIANTS:
        law = PoseServoLaw(DESIRED, variant=variant)
        for t, angle, expected in (([0.0004, 0, 0], 0.0, True), ([0.0006, 0, 0], 0.0, False),
                                   ([0, 0, 0], math.radians(0.4), True), ([0, 0, 0], math.radians(0.6), False)):
            T_cd_c = transform(se3_exp([0, 0, 0, 0, angle, 0])[:3, :3], t)
            out = law.compute(seen(invert_transform(DESIRED) @ T_cd_c))
            assert law.converged(out, tol, INTR) is expected, (variant, t, angle)
    assert not law.converged(law.compute(Features.invalid("lost")), tol, INTR)


def test_law_interface_and_checks():
    desired = Features(0.01, -0.02, 0.03, 0.1, T_camera_target=DESIRED, tag_id=0)
    law = PoseServoLaw.from_features(desired, gain=[1, 1, 1, 2, 2, 2])
    assert law.desired is desired and law.feature_set == "pbvs" and not law.tilt_hold
    assert law.order == 3 and law.weights == "binary" and law.features.roll is None
    assert law.depth == pytest.approx(0.3) and law.gain.tolist() == [1, 1, 1, 2, 2, 2]
    out = law.compute(replace_pose(desired, invert_transform(DESIRED) @ transform(np.eye(3), [0.01, 0, 0])))
    assert out.moment_error == pytest.approx([0, 0, 0, 0])    # the features are the desired ones
    law.reset()
    with pytest.raises(ValueError, match="no target pose"):
        PoseServoLaw.from_features(Features(0.0, 0.0, 0.01, 0.0))
    with pytest.raises(ValueError, match="behind the camera"):
        PoseServoLaw(transform(FACING, [0, 0, -0.3]))
    with pytest.raises(ValueError, match="variant"):
        PoseServoLaw(DESIRED, variant="cRcd")
    with pytest.raises(ValueError, match="max_linear"):
        PoseServoLaw(DESIRED, max_linear=0.0)
    with pytest.raises(ValueError, match="gain"):
        PoseServoLaw(DESIRED, gain=-1.0)
    with pytest.raises(ValueError, match="rotation"):
        PoseServoLaw(transform(np.diag([1.0, 1.0, -1.0]), [0, 0, 0.3]))


def replace_pose(f: Features, T_o_c) -> Features:
    from dataclasses import replace
    return replace(f, T_camera_target=invert_transform(T_o_c))


def test_pipeline_takes_the_law_with_a_tag_target():
    """ServoPipeline(PoseServoLaw, target=apriltag:36h11:3): a rendered tag's measured pose drives the law
    as the true pose does (within the pose's accuracy), and the desired view counts as converged."""
    from test_markers import scene

    from vservo.loop.pipeline import ServoPipeline
    from vservo.vision.targets import parse_target

    law = PoseServoLaw(DESIRED, gain=1.0, max_linear=math.inf, max_angular=math.inf)
    pipeline = ServoPipeline(law, INTR, target=parse_target("apriltag:36h11:3", tag_size=0.05))
    T_o_c = invert_transform(DESIRED) @ transform(se3_exp([0, 0, 0, 0.1, -0.05, 0.3])[:3, :3], [0.02, -0.01, 0.03])
    rec = pipeline.step(scene([(3, invert_transform(T_o_c))]))
    assert rec.valid and rec.features.tag_id == 3
    truth = law.compute(seen(T_o_c))
    assert rec.v_c[:3] == pytest.approx(truth.v_c[:3], abs=2e-3)
    assert rec.v_c[3:] == pytest.approx(truth.v_c[3:], abs=1e-2)
    at_goal = pipeline.step(scene([(3, DESIRED)]))
    assert pipeline.converged(at_goal, Tolerances())
    assert not pipeline.converged(rec, Tolerances())
