"""Control law: conventions, target loss, saturation, gains, the stacked 6-DOF and point laws, the
paper's law unchanged to the bit, and a free-flying camera that converges (apply v_c to the camera,
re-render, re-extract) from 40 seeded random initial poses."""
import math

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import invert_transform, se3_exp
from vservo.vision import synthetic as syn
from vservo.vision.control import VisualServoLaw
from vservo.vision.features import Features, extract_features, wrap_half_pi

INTR = CameraIntrinsics.from_fov(640, 480, 60.0)
PAPER = {"feature_set": "paper"}  # DESIRED is extracted at the paper's order (the servo's default set is moments)
SIZE = (0.08, 0.05)
Z = 0.25
# desired edges off the pixel grid: an axis-aligned edge flips a whole pixel row at once (a dither)
DESIRED = extract_features(syn.render_target(INTR, syn.facing_pose(Z, yaw=0.2), size=SIZE), INTR)
EXACT = syn.target_features(syn.facing_pose(Z, yaw=0.2), SIZE, order=4)
TILTED = syn.target_features(invert_transform(se3_exp([0.004, -0.003, 0.01, 0.08, -0.05, 0.1]))
                             @ syn.facing_pose(Z, yaw=0.2), SIZE, order=4)


def _extract(T):
    return extract_features(syn.render_target(INTR, T, size=SIZE), INTR)


def test_lost_target_gives_zero_velocity_and_reason():
    out = VisualServoLaw(DESIRED, Z, **PAPER).compute(Features.invalid("uniform image"))
    assert not out.valid and "target lost" in out.reason and "uniform" in out.reason
    np.testing.assert_array_equal(out.v_c, np.zeros(6))


def test_error_convention_alpha_wrap_and_no_wx_wy():
    law = VisualServoLaw(DESIRED, Z, max_linear=math.inf, max_angular=math.inf, **PAPER)
    cur = Features.from_values(DESIRED.xg + 0.01, DESIRED.yg, DESIRED.a, DESIRED.alpha + math.pi - 0.1)
    out = law.compute(cur)
    np.testing.assert_allclose(out.error, [0.01, 0, 0, -0.1], atol=1e-12)
    assert out.v_c[3] == 0 and out.v_c[4] == 0
    assert out.v_c[0] > 0 and out.v_c[5] < 0  # x_g too large → move +x (L_xg,vx = −1/Z); α → ω_z = −λ·(−e)/−1


def test_saturation_keeps_direction():
    free = VisualServoLaw(DESIRED, Z, gain=5.0, max_linear=math.inf, max_angular=math.inf, **PAPER)
    sat = VisualServoLaw(DESIRED, Z, gain=5.0, max_linear=0.01, max_angular=0.1, **PAPER)
    cur = Features.from_values(0.1, -0.05, DESIRED.a * 0.7, 0.3)
    a, b = free.compute(cur), sat.compute(cur)
    assert b.saturated and np.linalg.norm(b.v_c[:3]) <= 0.01 + 1e-12 and abs(b.v_c[5]) <= 0.1 + 1e-12
    np.testing.assert_allclose(b.v_c / np.linalg.norm(b.v_c), a.v_c / np.linalg.norm(a.v_c), atol=1e-12)


def test_per_axis_gain_and_bad_arguments():
    cur = Features.from_values(0.05, 0.02, DESIRED.a * 0.9, 0.2)
    one = VisualServoLaw(DESIRED, Z, gain=0.5, max_linear=math.inf, max_angular=math.inf, **PAPER).compute(cur)
    per = VisualServoLaw(DESIRED, Z, gain=[0.5, 0.5, 0.5, 1.0], max_linear=math.inf,
                         max_angular=math.inf, **PAPER).compute(cur)
    np.testing.assert_allclose(per.v_c[5], 2 * one.v_c[5])
    np.testing.assert_allclose(per.v_c[:3], one.v_c[:3])
    for kw, match in [({"gain": -1}, "gain"), ({"interaction": "x"}, "interaction"),
                      ({"feature_set": "x"}, "feature set"), ({"max_linear": 0}, "max_linear"),
                      ({"gain": [1, 2, 3]}, "gain")]:
        with pytest.raises(ValueError, match=match):
            VisualServoLaw(DESIRED, Z, **{**PAPER, **kw})
    with pytest.raises(ValueError, match="desired"):
        VisualServoLaw(Features.invalid("x"), Z, **PAPER)


def test_the_paper_law_is_unchanged_to_the_bit():
    """v = −K L⁻¹ e with the paper's closed-form 4×4 L* on [v_x, v_y, v_z, ω_z], e[3] wrapped."""
    law = VisualServoLaw(DESIRED, Z, gain=[3.0, 2.0, 1.5, 3.0], max_linear=0.2, max_angular=math.pi / 4, **PAPER)
    d, iz = DESIRED, 1.0 / Z
    L = np.array([[-iz, 0.0, d.xg * iz, d.yg], [0.0, -iz, d.yg * iz, -d.xg], [0.0, 0.0, 2 * d.a * iz, 0.0],
                  [0.0, 0.0, 0.0, -1.0]])
    for cur in (Features.from_values(0.05, -0.02, d.a * 0.8, 1.4), _extract(syn.facing_pose(0.3, x=0.02, yaw=-0.4))):
        e = cur.vector - d.vector
        e[3] = wrap_half_pi(e[3])
        v = -np.array([3.0, 2.0, 1.5, 3.0]) * np.linalg.solve(L, e)
        scale = min(1.0, 0.2 / max(float(np.linalg.norm(v[:3])), 1e-300), (math.pi / 4) / max(abs(float(v[3])), 1e-300))
        out = law.compute(cur)
        np.testing.assert_array_equal(out.v_c[[0, 1, 2, 5]], v * scale)
        np.testing.assert_array_equal(out.error, e)
        assert out.v_c[3] == out.v_c[4] == 0.0 and law.tilt_hold


def test_gains_per_twist_axis():
    """Four gains [vx, vy, vz, wz] give ω_x, ω_y the ω_z gain; six set each axis."""
    kw = {"max_linear": math.inf, "max_angular": math.inf, "feature_set": "moments"}
    four = VisualServoLaw(EXACT, Z, gain=[1, 1, 1, 2], **kw)
    six = VisualServoLaw(EXACT, Z, gain=[1, 1, 1, 2, 2, 2], **kw)
    one = VisualServoLaw(EXACT, Z, gain=1.0, **kw)
    np.testing.assert_array_equal(four.gain, six.gain)
    a, b = one.compute(TILTED).v_c, six.compute(TILTED).v_c
    np.testing.assert_allclose(b, a * [1, 1, 1, 2, 2, 2])


def test_six_dof_law_solves_the_stacked_matrix():
    """moments: v_c = −K L*⁻¹ e over all six axes (6×6); points: least squares over 8 rows; both tilt."""
    for name, rows in (("moments", 6), ("points", 8)):
        law = VisualServoLaw(EXACT, Z, gain=0.7, max_linear=math.inf, max_angular=math.inf, feature_set=name)
        out = law.compute(TILTED)
        assert out.valid and out.error.shape == (rows,) and out.moment_error.shape == (4,)
        L = law.features.interaction(EXACT, "desired")
        np.testing.assert_allclose(out.v_c, -0.7 * np.linalg.pinv(L) @ out.error, atol=1e-12)
        assert abs(out.v_c[3]) > 1e-3 and abs(out.v_c[4]) > 1e-3 and not law.tilt_hold
        np.testing.assert_allclose(out.moment_error[:3], [TILTED.xg - EXACT.xg, TILTED.yg - EXACT.yg,
                                                          TILTED.a - EXACT.a])


def test_saturation_bounds_the_angular_rate_norm():
    law = VisualServoLaw(EXACT, Z, gain=50.0, max_linear=math.inf, max_angular=0.1, feature_set="moments")
    out = law.compute(TILTED)
    assert out.saturated and np.linalg.norm(out.v_c[3:]) == pytest.approx(0.1)


def test_point_law_without_corners_is_a_lost_target():
    law = VisualServoLaw(EXACT, Z, feature_set="points")
    out = law.compute(Features.from_values(TILTED.xg, TILTED.yg, TILTED.a, TILTED.alpha))
    assert not out.valid and "corners" in out.reason and not out.v_c.any() and np.isnan(out.error).all()
    with pytest.raises(ValueError, match="order 4"):
        VisualServoLaw(DESIRED, Z, feature_set="moments")  # extracted at order 3


def _random_start(rng):
    """A start pose keeping the target in view; parallel to the image (the law has no ω_x, ω_y)."""
    return syn.facing_pose(rng.uniform(0.2, 0.4), x=rng.uniform(-0.03, 0.03), y=rng.uniform(-0.02, 0.02),
                           yaw=rng.uniform(-1.2, 1.2))


@pytest.mark.parametrize("interaction, feature_set", [("desired", "paper"), ("mean", "paper"),
                                                      ("current", "paper")])
def test_free_flying_camera_converges(interaction, feature_set):
    gain, steps = 0.5, 25
    law = VisualServoLaw(DESIRED, Z, gain=gain, interaction=interaction, feature_set=feature_set,
                         max_linear=math.inf, max_angular=math.inf)
    rng = np.random.default_rng(42)
    n_runs = 40 if interaction == "desired" else 15
    finals, rates = [], []
    scale = np.array([INTR.fx, INTR.fy, 1.0 / DESIRED.a, 1.0])  # px, px, relative area, rad
    for _ in range(n_runs):
        T = _random_start(rng)
        norms = []
        for _ in range(steps):
            f = _extract(T)
            out = law.compute(f)
            assert out.valid, out.reason
            norms.append(np.linalg.norm(scale * (f.vector - DESIRED.vector)))
            T = invert_transform(se3_exp(out.v_c)) @ T  # the camera moves by v_c·(1 step)
        f = _extract(T)
        d = f.vector - DESIRED.vector
        finals.append([math.hypot(d[0] * INTR.fx, d[1] * INTR.fy), 100 * abs(d[2]) / DESIRED.a,
                       math.degrees(abs(d[3]))])
        k = np.arange(6)  # decay over the first steps, before pixel quantisation: ‖e_k‖ ≈ (1 − λ)^k ‖e_0‖
        rates.append(np.exp(np.polyfit(k, np.log(norms[:6]), 1)[0]))
    finals = np.array(finals)
    ok = (finals[:, 0] < 0.5) & (finals[:, 1] < 0.5) & (finals[:, 2] < 0.2)
    assert ok.all(), finals[~ok]
    assert abs(np.median(rates) - (1 - gain)) < 0.1 and max(rates) < 0.75, (np.median(rates), max(rates))
