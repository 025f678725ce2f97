"""Control law: conventions, target loss, saturation, and a free-flying camera that converges
(apply v_c to the camera, re-render, re-extract) from 100 seeded random initial poses."""
import math

import numpy as np
import pytest

from vservo import synthetic as syn
from rigmodel.camera import CameraIntrinsics
from vservo.control import VisualServoLaw
from vservo.features import Features, extract_features
from rigmodel.frames import invert_transform, se3_exp

INTR = CameraIntrinsics.from_fov(640, 480, 60.0)
SIZE = (0.08, 0.05)
Z = 0.25
# desired edges off the pixel grid: an axis-aligned edge flips a whole pixel row at once (a dither)
DESIRED = extract_features(syn.render_target(INTR, syn.facing_pose(Z, yaw=0.2), size=SIZE), INTR)


def _extract(T):
    return extract_features(syn.render_target(INTR, T, size=SIZE), INTR)


def test_lost_target_gives_zero_velocity_and_reason():
    out = VisualServoLaw(DESIRED, Z).compute(Features.invalid("uniform image"))
    assert not out.valid and "target lost" in out.reason and "uniform" in out.reason
    np.testing.assert_array_equal(out.v_c, np.zeros(6))


def test_error_convention_alpha_wrap_and_no_wx_wy():
    law = VisualServoLaw(DESIRED, Z, max_linear=math.inf, max_angular=math.inf)
    cur = Features.from_values(DESIRED.xg + 0.01, DESIRED.yg, DESIRED.a, DESIRED.alpha + math.pi - 0.1)
    out = law.compute(cur)
    np.testing.assert_allclose(out.error, [0.01, 0, 0, -0.1], atol=1e-12)
    assert out.v_c[3] == 0 and out.v_c[4] == 0
    assert out.v_c[0] > 0 and out.v_c[5] < 0  # x_g too large → move +x (L_xg,vx = −1/Z); α → ω_z = −λ·(−e)/−1


def test_saturation_keeps_direction():
    free = VisualServoLaw(DESIRED, Z, gain=5.0, max_linear=math.inf, max_angular=math.inf)
    sat = VisualServoLaw(DESIRED, Z, gain=5.0, max_linear=0.01, max_angular=0.1)
    cur = Features.from_values(0.1, -0.05, DESIRED.a * 0.7, 0.3)
    a, b = free.compute(cur), sat.compute(cur)
    assert b.saturated and np.linalg.norm(b.v_c[:3]) <= 0.01 + 1e-12 and abs(b.v_c[5]) <= 0.1 + 1e-12
    np.testing.assert_allclose(b.v_c / np.linalg.norm(b.v_c), a.v_c / np.linalg.norm(a.v_c), atol=1e-12)


def test_per_axis_gain_and_bad_arguments():
    cur = Features.from_values(0.05, 0.02, DESIRED.a * 0.9, 0.2)
    one = VisualServoLaw(DESIRED, Z, gain=0.5, max_linear=math.inf, max_angular=math.inf).compute(cur)
    per = VisualServoLaw(DESIRED, Z, gain=[0.5, 0.5, 0.5, 1.0], max_linear=math.inf,
                         max_angular=math.inf).compute(cur)
    np.testing.assert_allclose(per.v_c[5], 2 * one.v_c[5])
    np.testing.assert_allclose(per.v_c[:3], one.v_c[:3])
    for kw, match in [({"gain": -1}, "gain"), ({"interaction": "x"}, "interaction"),
                      ({"feature_set": "x"}, "feature_set"), ({"max_linear": 0}, "max_linear")]:
        with pytest.raises(ValueError, match=match):
            VisualServoLaw(DESIRED, Z, **kw)
    with pytest.raises(ValueError, match="desired"):
        VisualServoLaw(Features.invalid("x"), Z)


def _random_start(rng):
    """A start pose keeping the target in view; parallel to the image (the law has no ω_x, ω_y)."""
    return syn.facing_pose(rng.uniform(0.2, 0.4), x=rng.uniform(-0.03, 0.03), y=rng.uniform(-0.02, 0.02),
                           yaw=rng.uniform(-1.2, 1.2))


@pytest.mark.parametrize("interaction, feature_set", [("desired", "moments"), ("mean", "moments"),
                                                      ("current", "normalized")])
def test_free_flying_camera_converges(interaction, feature_set):
    gain, steps = 0.5, 40
    law = VisualServoLaw(DESIRED, Z, gain=gain, interaction=interaction, feature_set=feature_set,
                         max_linear=math.inf, max_angular=math.inf)
    rng = np.random.default_rng(42)
    n_runs = 100 if interaction == "desired" else 30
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
