"""The moving target: its path (closed, at the speed and turn rate asked), the simulator's scenario that moves
the target by it, the ground truth carried with it, and `vservo servo --scenario moving` with and without the
feed-forward."""
import json
import math

import numpy as np
import pytest

from hal.sim.target_path import MAX_SWING_DEG, TargetPath
from rigmodel import load_arm
from rigmodel.kinematics import rotation_log
from vservo.cli import main

PATHS = [TargetPath(), TargetPath(0.05, 20.0), TargetPath(0.01, 0.0, radius=0.2)]


def _start() -> np.ndarray:
    """A start pose of the target off the base axes (its table plane tilted), so frames are not confused."""
    T = np.eye(4)
    c, s = math.cos(0.4), math.sin(0.4)
    T[:3, :3] = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T[:3, 3] = (0.45, -0.1, 0.02)
    return T


@pytest.mark.parametrize("path", PATHS)
def test_the_path_is_closed_in_the_table_plane(path):
    """T(0) is the start, T(P) = T(0) after one lap, and every pose keeps the start's normal and plane."""
    start = _start()
    np.testing.assert_allclose(path.pose(start, 0.0), start, atol=1e-15)
    np.testing.assert_allclose(path.pose(start, path.period), start, atol=1e-12)
    for t in np.linspace(0.0, path.period, 37):
        T = path.pose(start, t)
        np.testing.assert_allclose(T[:3, 2], start[:3, 2], atol=1e-12)           # turns about its normal only
        assert abs((T[:3, 3] - start[:3, 3]) @ start[:3, 2]) < 1e-12            # stays in the table plane
        assert np.linalg.norm(T[:3, 3] - start[:3, 3]) <= 2 * path.radius + 1e-12


@pytest.mark.parametrize("path", PATHS)
def test_speed_and_turn_rate_are_those_asked(path):
    """Central differences over a lap: |ṗ| = speed at every instant; |θ̇| never above the turn rate and
    reaching it (the heading's swing peaks at the asked rate)."""
    start, h = _start(), 1e-4
    t = np.linspace(0.0, path.period, 400)
    before, after = [np.array([path.pose(start, x) for x in t + d]) for d in (-h, h)]
    speed = np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1) / (2 * h)
    np.testing.assert_allclose(speed, path.speed, rtol=1e-6)
    relative = np.einsum("nji,njk->nik", before[:, :3, :3], after[:, :3, :3])  # R(t−h)ᵀ R(t+h)
    turn = np.degrees(rotation_log(relative) @ np.array([0.0, 0.0, 1.0])) / (2 * h)
    assert np.max(np.abs(turn)) <= path.turn_deg * (1 + 1e-6) + 1e-9
    np.testing.assert_allclose(np.max(np.abs(turn)), path.turn_deg, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("kwargs, words", [({"speed": 0.0}, "target speed must be in (0, 0.2]"),
                                           ({"speed": 0.3}, "target speed must be in (0, 0.2]"),
                                           ({"turn_deg": -1.0}, "turn rate must be in [0, 45]"),
                                           ({"speed": 0.001, "turn_deg": 5.0}, f"at most ±{MAX_SWING_DEG:g}°"),
                                           ({"radius": 0.0}, "radius must be a positive")])
def test_a_path_that_cannot_be_made_is_refused(kwargs, words):
    with pytest.raises(ValueError) as exc:
        TargetPath(**kwargs)
    assert words in str(exc.value)


@pytest.fixture(scope="module")
def moving():
    """A small scene whose scenario moves the target along a fast path, and its trials."""
    from hal.sim.camera import SimCamera
    from hal.sim.scene import SimScene
    from hal.sim.trials import Scenario, ScenarioCamera, SimTrials
    from rigmodel.camera import CameraIntrinsics
    scenario = Scenario(path=TargetPath(0.05, 20.0))
    with SimScene(intrinsics=CameraIntrinsics(125.0, 125.0, 79.5, 59.5, 160, 120), exact_target=True) as scene:
        camera = ScenarioCamera(SimCamera(scene, grey=True), scenario, dt=0.25)
        yield scene, camera, SimTrials(scene, camera), scenario.path


def test_the_scenario_moves_the_target_by_frame_index_and_carries_the_desired_pose(moving):
    """Frame k shows the target at T(k·dt); the desired camera pose goes with it (its view of the target is the
    desired one), the tracking error is the camera's against it; a restart puts the target back."""
    from hal.sim.trials import pose_errors
    scene, camera, trials, path = moving
    start = scene.target_pose()
    scene.set_configuration(trials.desired_configuration)
    camera.restart()
    for k in range(4):
        camera.grab()
        np.testing.assert_allclose(scene.target_pose(), path.pose(start, 0.25 * k), atol=1e-12)
    desired = trials.desired_pose_now()
    np.testing.assert_allclose(np.linalg.inv(desired) @ scene.target_pose(),
                               np.linalg.inv(trials.desired_pose) @ start, atol=1e-12)
    q = trials.desired_configuration
    scene.set_configuration(q)
    truth = pose_errors(scene.camera_pose(), desired)
    np.testing.assert_allclose(trials.tracking_error(q), truth[:2], rtol=1e-6)
    assert truth[0] > 10.0  # the target has moved away from the still camera
    camera.restart()
    np.testing.assert_allclose(scene.target_pose(), start, atol=0)
    assert trials.desired_pose_now() is trials.desired_pose


def test_a_moving_scenario_needs_the_period(moving):
    from hal.sim.camera import SimCamera
    from hal.sim.trials import SCENARIOS, ScenarioCamera
    with pytest.raises(ValueError, match="needs the control period dt"):
        ScenarioCamera(SimCamera(moving[0], grey=True), SCENARIOS["moving"])


@pytest.mark.parametrize("argv, message", [
    (["--target-speed", "0.02"], "--target-speed applies to --scenario moving only"),
    (["--duration", "10", "--scenario", "clutter"], "--duration applies to --scenario moving only"),
    (["--scenario", "moving", "--target-speed", "0"], "--target-speed must be in (0, 0.2] m/s"),
    (["--scenario", "moving", "--target-turn", "90"], "--target-turn must be in [0, 45] °/s"),
    (["--scenario", "moving", "--target-speed", "0.001"], "swings ±250°: at most ±90°"),
    (["--scenario", "moving", "--duration", "0"], "--duration must be in (0, 86400] s"),
    (["--scenario", "moving", "--duration", "86400"], "is 864000 iterations: at most 100000"),
    (["--scenario", "moving", "--max-iter", "50"], "--max-iter: a moving target's run lasts --duration"),
    (["--camera", "0", "--desired", "d.png", "--target-turn", "5"], "--target-turn applies to --scenario moving"),
])
def test_bad_moving_options_are_one_line_errors(capsys, argv, message):
    assert main(["servo", *argv]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == "" and len(captured.err.strip().splitlines()) == 1


def _track(capsys, *extra):
    assert main(["servo", "--json", "--scenario", "moving", "--duration", "3", "--kinematic", "--resolver", "pinv",
                 "--start-offset", "0.002", "--start-roll", "1", "--target-speed", "0.03", *extra]) == 0
    captured = capsys.readouterr()
    assert "30 iterations tracked" in captured.err
    return json.loads(captured.out)


def test_a_short_tracking_run_reports_its_metrics_and_the_feedforward_cuts_the_lag_to_under_a_third(capsys):
    """3 s (30 iterations, measured from 1.45 s): the tracking keys beside today's; the plain law lags the target
    going round its lap (Ω = v/R) as a first-order loop does, |e| = v/√(K² + Ω²) (9.8 mm at v = 0.03 m/s, K = 3),
    the feed-forward by less than a third of that."""
    plain, ff = _track(capsys), _track(capsys, "--feedforward")
    for r in (plain, ff):
        assert {"trials", "success", "per_trial", "iterations_per_s"} <= r.keys()
        assert r["trials"] == 1 and r["success"] == 1 and r["per_trial"][0]["iterations"] == 30
        tr = r["tracking"]
        assert tr["after_s"] == pytest.approx(1.45) and tr["iterations"] == 15
        for key in ("centroid_px", "area_pct", "alpha_deg", "camera_mm", "camera_deg"):
            assert set(tr[key]) == {"median", "p95"} and tr[key]["median"] <= tr[key]["p95"]
        assert 0 < r["min_joint_margin_rad"] < math.pi and r["min_manipulability"] > 0
        assert r["joints_clamped"] == 0 and set(r["rss_mb"]) == {"start", "end"} and r["rss_mb"]["start"] > 0
        assert r["per_trial"][0]["tracking"] == tr
    assert (plain["feedforward"], ff["feedforward"]) == (False, True)
    omega = 0.03 / TargetPath().radius
    assert plain["tracking"]["camera_mm"]["median"] == pytest.approx(1e3 * 0.03 / math.hypot(3.0, omega), rel=0.03)
    for key in ("camera_mm", "centroid_px"):
        assert ff["tracking"][key]["median"] < plain["tracking"][key]["median"] / 3


def test_a_tracking_run_draws_its_long_run_figure(capsys, tmp_path):
    plot = tmp_path / "long.png"
    r = _track(capsys, "--plot", str(plot))
    assert r["plot"] == str(plot) and plot.stat().st_size > 20_000


def test_the_run_metrics_pool_the_traces_from_the_fifth_second_on():
    """Two runs' traces by hand: the tracking spread over the rows from 5 s on (half-way in the shorter run),
    the smallest margin and manipulability over every row, the clamps summed; NaN (lost, no q) left out."""
    from vservo.loop.servo import ServoResult, joint_margins, manipulability, run_metrics
    arm = load_arm("powercube")
    q = arm.home + 0.3
    np.testing.assert_allclose(joint_margins(arm, q), np.minimum(q - arm.limits.lower, arm.limits.upper - q))
    J = arm.jacobian(q)
    assert manipulability(arm, q) == pytest.approx(np.prod(np.linalg.svd(J, compute_uv=False)), rel=1e-9)
    long, short = ServoResult(limit_clamps=2), ServoResult(limit_clamps=1)
    rng = np.random.default_rng(3)
    rows = {}
    for result, n in ((long, 100), (short, 40)):
        rows[n] = rng.uniform(0.1, 9.0, (n, 8))
        for k, r in enumerate(rows[n]):
            lost = k % 10 == 3
            result.trace.add(0.1 * k, (math.nan,) * 3 if lost else tuple(r[:3]), r[3:5], r[5], tuple(r[6:]))
    m = run_metrics([long, short])
    late = np.concatenate([rows[100][50:], rows[40][20:]])  # from 5 s, and from 1.95 s (half of 3.9 s) on
    seen = np.concatenate([np.arange(50, 100) % 10 != 3, np.arange(20, 40) % 10 != 3])
    tr = m["tracking"]
    assert tr["after_s"] == pytest.approx(1.95) and tr["iterations"] == 70
    for i, key in enumerate(("centroid_px", "area_pct", "alpha_deg")):
        assert tr[key] == {"median": pytest.approx(np.median(late[seen, i])),
                           "p95": pytest.approx(np.percentile(late[seen, i], 95))}
    assert tr["camera_deg"]["median"] == pytest.approx(np.median(late[:, 7]))
    both = np.concatenate([rows[100], rows[40]])
    assert m["min_joint_margin_rad"] == both[:, 3:5].min() and m["min_manipulability"] == both[:, 5].min()
    assert m["joints_clamped"] == 3
    assert run_metrics([ServoResult()]) == {"tracking": None, "min_joint_margin_rad": None,
                                            "min_manipulability": None, "joints_clamped": 0}
