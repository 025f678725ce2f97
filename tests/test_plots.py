"""Figures show every feature of the set in use, by its names, one axis per unit (item 23 of issue 17)."""
import math
from types import SimpleNamespace

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from vservo.loop.pipeline import build_pipeline
from vservo.outputs.plots import FEATURE_UNITS, plt, run_figure, save_figure, unit_groups
from vservo.outputs.servo_plots import servo_run_figure
from vservo.vision.synthetic import facing_pose, render_target
from vservo.vision.visual_features import FEATURE_SETS, make_feature_set

MOMENTS = ("x_n", "y_n", "a_n", "s_x", "s_y", "alpha")
INTR = CameraIntrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=80, height=60)


def labels(ax) -> list[str]:
    return [line.get_label() for line in ax.get_lines() if not line.get_label().startswith("_")]


def fake_records(n_features: int, n: int = 5):
    rng = np.random.default_rng(1)
    recs = [SimpleNamespace(feature_error=rng.normal(size=n_features) * 0.01, dq=rng.normal(size=7) * 0.01)
            for _ in range(n)]
    recs[2].feature_error = np.full(n_features, np.nan)  # a lost frame: a gap
    recs[3].dq = None
    return recs


def test_every_shipped_feature_has_a_unit():
    desired = render_target(INTR, facing_pose(0.2), size=(0.06, 0.04))
    from vservo.vision.features import extract_features
    f = extract_features(desired, INTR, order=4, corners=True)
    for name in FEATURE_SETS:
        names = make_feature_set(name, f, 0.2).names
        assert all(n in FEATURE_UNITS for n in names), name
    assert unit_groups(MOMENTS) == [("metre", [0, 1, 2]), ("ratio", [3, 4]), ("angle", [5])]
    assert unit_groups(("x_g", "y_g", "a", "alpha")) == [("coordinate", [0, 1]), ("area", [2]), ("angle", [3])]


def test_servo_plot_shows_every_feature_of_the_moment_set_one_unit_per_axis():
    """Before: x_g, y_g, a, α on one axis (px, %, ° mixed), s_x and s_y missing."""
    recs = fake_records(6)
    fig, axes = run_figure(recs, MOMENTS, dt=0.1)
    try:
        assert [labels(ax) for ax in axes] == [["x_n", "y_n", "a_n"], ["s_x", "s_y"], ["alpha"],
                                                [f"θ{j}" for j in range(1, 8)]]
        assert [ax.get_ylabel() for ax in axes] == ["s − s* (m)", "s − s* (dimensionless)", "s − s* (°)", "°/s"]
        alpha = axes[2].get_lines()[0].get_ydata()
        expected = [math.degrees(r.feature_error[5]) for r in recs]
        np.testing.assert_allclose(alpha, expected)                 # α in degrees, the lost frame a gap
        assert np.isnan(alpha[2])
        theta1 = axes[3].get_lines()[0].get_ydata()
        assert theta1[0] == pytest.approx(math.degrees(recs[0].dq[0] / 0.1)) and theta1[3] == 0.0
    finally:
        plt.close(fig)


def test_run_figure_is_written(tmp_path):
    from vservo.outputs.plots import plot_run
    plot_run(fake_records(4), ("x_g", "y_g", "a", "alpha"), 0.1, tmp_path / "run.png")
    assert (tmp_path / "run.png").stat().st_size > 10_000
    with pytest.raises(ValueError, match="no records"):
        plot_run([], MOMENTS, 0.1, tmp_path / "none.png")


def test_a_figure_that_cannot_be_written_names_its_path():
    fig, axes = run_figure(fake_records(6), MOMENTS, dt=0.1)
    with pytest.raises(OSError, match="/dev/full: could not write the figure"):
        save_figure(fig, axes, "/dev/full")


def test_the_servo_run_figure_groups_the_set_by_unit_and_splits_the_twist():
    """The 4-panel figure: the feature panel one axis per unit with the set's names; without ground
    truth, v_c as 3 linear (m/s) and 3 angular (°/s) components on their own axes."""
    desired = render_target(INTR, facing_pose(0.2), size=(0.06, 0.04))
    pipe = build_pipeline({"resolver": "pinv", "features": "moments"}, INTR, 0.2, desired_image=desired)
    frames = [render_target(INTR, facing_pose(0.2, x=x), size=(0.06, 0.04)) for x in (0.01, 0.005)]
    records = [pipe.step(f) for f in frames] + [pipe.step(np.full_like(desired, 255))]
    fig, axes = servo_run_figure(records, pipe.law.desired, INTR, feature_names=pipe.law.features.names)
    try:
        feature_axes, twist = axes[2:5], axes[5:]
        assert [labels(ax) for ax in feature_axes] == [["x_n", "y_n", "a_n"], ["s_x", "s_y"], ["alpha"]]
        assert [labels(ax) for ax in twist] == [["v_x", "v_y", "v_z"], ["ω_x", "ω_y", "ω_z"]]
        assert [ax.get_ylabel() for ax in twist] == ["m/s", "°/s"]
        np.testing.assert_allclose(twist[1].get_lines()[2].get_ydata(), [math.degrees(r.v_c[5]) for r in records])
    finally:
        plt.close(fig)


def test_run_figure_plots_one_velocity_per_joint_of_the_arm():
    """A 6-joint arm's run: six joint-velocity lines, zero where no step was made."""
    recs = fake_records(len(MOMENTS))
    for r in recs:
        r.dq = None if r.dq is None else np.asarray(r.dq)[:6]
    fig, axes = run_figure(recs, MOMENTS, dt=0.1)
    assert len(axes[-1].lines) == 6
    plt.close(fig)
