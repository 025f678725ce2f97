"""`vservo capture` in the simulator: views + flange poses in the layout `vservo calibrate` reads, the
desired image with its depth estimate, and the whole chain capture → calibrate against the sim's truth."""
import contextlib
import io
import json

import cv2
import numpy as np
import pytest

from hal.sim.scene import DEFAULT_INTRINSICS
from rigmodel import load_arm
from rigmodel.calibration_files import load_flange_poses, load_hand_eye, load_intrinsics, save_hand_eye
from rigmodel.frames import DEFAULT_HAND_EYE
from rigmodel.kinematics import HOME, rotation_exp, rotation_log
from vservo.cli import main

PATTERN = "chessboard:8x5:0.008"     # 88 × 64 mm with its border: most of the view from HOME (10 cm above)


def run_json(argv, capsys) -> dict:
    assert main([*argv, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def mount(tmp_path_factory):
    """The simulated camera's true mount: the built-in one turned by ~2°, shifted by ~5 mm."""
    rng = np.random.default_rng(7)
    X = DEFAULT_HAND_EYE.copy()
    X[:3, :3] = X[:3, :3] @ rotation_exp(rng.normal(0.0, 0.03, 3))
    X[:3, 3] += rng.normal(0.0, 0.005, 3)
    path = tmp_path_factory.mktemp("mount") / "true_mount.json"
    save_hand_eye(path, X)
    return X, path


@pytest.fixture(scope="module")
def calibrated(mount, tmp_path_factory):
    """capture (12 planned views of a distorted camera on an unknown mount) → calibrate camera → hand-eye."""
    X, mount_file = mount
    root = tmp_path_factory.mktemp("chain")
    views, cam, he = root / "views", root / "camera.yaml", root / "hand_eye.json"
    results = []
    for argv in (["capture", "--out", str(views), "--pattern", PATTERN, "--views", "12", "--kinematic",
                  "--sim-distortion=-0.2,0.05", "--sim-hand-eye", str(mount_file), "--sim-noise", "1"],
                 ["calibrate", "camera", "--images", str(views), "--pattern", PATTERN, "--out", str(cam)],
                 ["calibrate", "hand-eye", "--images", str(views), "--pattern", PATTERN, "--intrinsics", str(cam),
                  "--out", str(he)]):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main([*argv, "--json"]) == 0
        results.append(json.loads(out.getvalue()))
    return views, cam, he, results


def test_capture_writes_the_layout_calibrate_reads(calibrated):
    views, _, _, (r, _, _) = calibrated
    assert r["views"] == r["board_found"] == 12 and not r["not_found"]
    images = sorted(views.glob("view_*.png"))
    assert [p.name for p in images] == [f"view_{i:03d}.png" for i in range(12)]
    poses = load_flange_poses(views / "poses.json")
    meta = json.loads((views / "capture.json").read_text())
    assert len(poses) == len(meta["q"]) == 12
    arm = load_arm("powercube")
    for T, q in zip(poses, meta["q"], strict=True):
        np.testing.assert_allclose(T, arm.fk(q), atol=1e-12)


def test_capture_calibrate_chain_finds_the_simulated_camera(mount, calibrated):
    X, _ = mount
    _, cam, he, _ = calibrated
    k = load_intrinsics(cam)
    assert abs(k.fx / DEFAULT_INTRINSICS.fx - 1) < 0.005 and abs(k.fy / DEFAULT_INTRINSICS.fy - 1) < 0.005
    assert abs(k.cx - DEFAULT_INTRINSICS.cx) < 1.0 and abs(k.cy - DEFAULT_INTRINSICS.cy) < 1.0
    assert abs(k.dist[0] + 0.2) < 0.02
    dX = np.linalg.inv(X) @ load_hand_eye(he)
    assert np.linalg.norm(dX[:3, 3]) < 1e-3 and np.degrees(np.linalg.norm(rotation_log(dX[:3, :3]))) < 0.2


def test_capture_and_hand_eye_name_the_arm_and_the_offset_from_its_mount(mount, calibrated):
    X, _ = mount
    views, _, _, (captured, _, hand_eye) = calibrated
    assert captured["robot"] == hand_eye["robot"] == json.loads((views / "capture.json").read_text())["robot"]
    assert captured["robot"] == "powercube"
    true_offset = X[:3, 3] - DEFAULT_HAND_EYE[:3, 3]  # the built-in mount is the PowerCube's own
    true_turn = np.degrees(np.linalg.norm(rotation_log(DEFAULT_HAND_EYE[:3, :3].T @ X[:3, :3])))
    assert abs(hand_eye["from_nominal"]["mm"] - 1e3 * np.linalg.norm(true_offset)) < 1.0
    assert abs(hand_eye["from_nominal"]["deg"] - true_turn) < 0.2


def test_calibration_files_drive_a_servo_on_the_true_camera(mount, calibrated):
    """The loop closed: the simulated camera as it really is (distorted, on the true mount), the servo
    pipeline built from the calibrated files only; it reaches the desired pose (ground truth)."""
    from hal.sim import SimCamera, SimRobot, SimScene
    from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials
    from vservo.loop.pipeline import build_pipeline
    from vservo.loop.servo import Servo, ServoConfig
    X, _ = mount
    _, cam, he, _ = calibrated
    with SimScene(distortion=(-0.2, 0.05, 0.0, 0.0), hand_eye=X) as scene:
        camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
        trials = SimTrials(scene, camera, seed=3)
        desired = trials.desired_image().image
        pipeline = build_pipeline({"hand_eye": load_hand_eye(he).tolist()}, load_intrinsics(cam), 0.10,
                                  desired_image=desired)
        robot = SimRobot(scene, kinematic=True)
        trials.place(robot, trials.draw_start())
        result = Servo(pipeline, camera, robot, ServoConfig(max_iter=80)).run()
        truth = trials.outcome(robot.joint_positions())
    assert result.converged
    assert truth["position_error_mm"] < 1.0 and truth["rotation_error_deg"] < 0.5


def test_capture_at_given_joint_angles(tmp_path, capsys):
    qs = [HOME + d for d in (np.zeros(7), np.radians([0, 0, 0, 0, 0, 4, 10]), np.radians([3, 0, -3, 2, 0, 0, -5]))]
    given = tmp_path / "q.json"
    given.write_text(json.dumps({"q": [q.tolist() for q in qs]}))
    views = tmp_path / "views"
    r = run_json(["capture", "--out", str(views), "--pattern", PATTERN, "--poses", str(given), "--kinematic"],
                 capsys)
    assert r["views"] == 3
    poses = load_flange_poses(views / "poses.json")
    for T, q in zip(poses, qs, strict=True):
        np.testing.assert_allclose(T, load_arm("powercube").fk(q), atol=1e-9)
    again = tmp_path / "again"                                  # flange poses given: solved by IK, same poses
    run_json(["capture", "--out", str(again), "--pattern", PATTERN, "--poses", str(views / "poses.json"),
              "--kinematic"], capsys)
    for T, U in zip(poses, load_flange_poses(again / "poses.json"), strict=True):
        np.testing.assert_allclose(U, T, atol=1e-8)


def test_desired_image_with_depth_estimate(tmp_path, capsys):
    """At HOME the camera is 10 cm above the 6 × 4 cm target: Z = sqrt(W·H / a) ≈ 0.100 m."""
    out = tmp_path / "desired.png"
    r = run_json(["capture", "--desired", str(out), "--target-size", "0.06,0.04", "--kinematic"], capsys)
    image = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert image.shape[:2] == (240, 320)
    assert r["features"]["valid"] and abs(r["features"]["xg"]) < 0.01
    assert r["depth_m"] == pytest.approx(0.10, abs=0.001)
    assert main(["capture", "--desired", str(out), "--kinematic"]) == 2     # exists: not overwritten
    assert "--force" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    ([], "either --out DIR"),
    (["--out", "{tmp}/v"], "--out needs --pattern"),
    (["--out", "{tmp}/v", "--desired", "{tmp}/d.png", "--pattern", PATTERN], "either --out DIR"),
    (["--out", "{tmp}/v", "--pattern", "chessboard:8x5:0.03"], "not found in the present frame"),
    (["--desired", "{tmp}/d.png", "--camera", "0", "--sim-noise", "2"], "only with --camera sim"),
    (["--desired", "{tmp}/d.png", "--pattern", PATTERN], "are for calibration views"),
    (["--out", "{tmp}/v", "--pattern", PATTERN, "--sim-distortion=0.1,0,0"], "--sim-distortion"),
])
def test_bad_capture_options_are_one_clear_line(argv, message, tmp_path, capsys):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(["capture", "--kinematic", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err


def test_capture_does_not_write_into_a_used_folder(tmp_path, capsys):
    used = tmp_path / "views"
    used.mkdir()
    (used / "old.png").write_bytes(b"")
    assert main(["capture", "--out", str(used), "--pattern", PATTERN, "--kinematic"]) == 2
    assert "not an empty folder" in capsys.readouterr().err
