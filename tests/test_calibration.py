"""Camera and hand–eye calibration (vservo.vision.calibration, vservo calibrate) against the simulator's truth."""
import dataclasses
import json
import re

import cv2
import numpy as np
import pybullet as p
import pytest
import yaml

from hal.sim.scene import DEFAULT_INTRINSICS, SimScene
from rigmodel.calibration_files import load_hand_eye, load_intrinsics, save_flange_poses, save_intrinsics
from rigmodel.frames import DEFAULT_HAND_EYE
from rigmodel.kinematics import rotation_exp, rotation_log
from vservo.cli import main
from vservo.vision import calibration as C

PATTERN = C.Pattern.parse("chessboard:8x5:0.01")
DISTORTION = (-0.2, 0.05, 0.0, 0.0)
HEIGHT = 0.12          # m: the board fills most of the image from here


def true_mount(rng) -> np.ndarray:
    """The built-in mount turned by ~2° and shifted by ~5 mm: what the hand–eye calibration must find."""
    X = DEFAULT_HAND_EYE.copy()
    X[:3, :3] = X[:3, :3] @ rotation_exp(rng.normal(0.0, 0.03, 3))
    X[:3, 3] += rng.normal(0.0, 0.005, 3)
    return X


def board_scene(seed: int, *, distortion=DISTORTION, pattern=PATTERN, **kw) -> SimScene:
    """A scene with the board on the target, the arm hidden (views are rendered from free camera poses)."""
    s = SimScene(board_image=pattern.board_image(), board_size=pattern.board_size(), distortion=distortion,
                 seed=seed, supersample=2, **kw)
    s.set_effects(noise_std=1.0)
    for link in range(-1, p.getNumJoints(s.robot_id, physicsClientId=s.client)):
        p.changeVisualShape(s.robot_id, link, rgbaColor=[1, 1, 1, 0], physicsClientId=s.client)
    return s


def object_frame(scene: SimScene, pattern=PATTERN) -> np.ndarray:
    return scene.board_pose() @ pattern.object_frame_on_board()


def capture(scene: SimScene, n: int, rng, pattern=PATTERN):
    """n views planned around the camera HEIGHT above the board: [(name, BGR image)], [T_base_camera]."""
    T0 = scene.camera_pose_above_target(HEIGHT, 0.0)
    T_cb = np.linalg.inv(T0) @ object_frame(scene, pattern)
    poses = [T for T, _ in C.plan_views(T0, T_cb, pattern, scene.intrinsics, n, rng)]
    assert len(poses) == n
    images = [(f"view_{i:03d}.png", cv2.cvtColor(scene.render(T), cv2.COLOR_RGB2BGR)) for i, T in enumerate(poses)]
    return images, poses


def truth_pixels(scene: SimScene, T_base_camera, pattern=PATTERN) -> np.ndarray:
    pts = np.c_[pattern.object_points, np.ones(pattern.n_corners)] @ object_frame(scene, pattern).T
    return scene.project(pts[:, :3], T_base_camera)


# ---------------------------------------------------------------------------- the board
def test_pattern_parses_and_refuses_with_the_syntax():
    pat = C.Pattern.parse("chessboard:9x6:0.025")
    assert (pat.kind, pat.cols, pat.rows, pat.square, pat.n_corners) == ("chessboard", 9, 6, 0.025, 54)
    assert str(pat) == "chessboard:9x6:0.025" and pat.unambiguous
    assert not C.Pattern.parse("chessboard:8x6:0.02").unambiguous
    for bad in ("chess:9x6:0.02", "chessboard:9by6:0.02", "chessboard:9x6", "chessboard:9x6:abc",
                "chessboard:1x6:0.02", "chessboard:9x6:-0.02", "charuco:9x6:0.02", "charuco:9x6:0.02:0.03"):
        with pytest.raises(ValueError, match="pattern"):
            C.Pattern.parse(bad)


def test_object_points_and_board_image_agree():
    """Corner (i, j) at ((i+1)s, (j+1)s, 0), index j·cols + i; the printed image has (cols+1)×(rows+1)
    squares, the top-left black, and its object frame sits where the squares start."""
    pts = PATTERN.object_points
    assert pts.shape == (40, 3)
    np.testing.assert_allclose(pts[0], [0.01, 0.01, 0])
    np.testing.assert_allclose(pts[9], [0.02, 0.02, 0])
    img = PATTERN.board_image(px_per_square=20, margin=1.0)
    assert img.shape == (6 * 20 + 40, 9 * 20 + 40)
    assert img[30, 30] == 0 and img[30, 50] == 255 and img[5, 5] == 255     # first square black, border white
    w, h = PATTERN.board_size()
    assert (w, h) == pytest.approx((0.11, 0.08))
    T = PATTERN.object_frame_on_board()
    np.testing.assert_allclose(T[:3, 3], [-0.045, 0.03, 0.0], atol=1e-12)   # top-left of the squares
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_corners_are_found_in_canonical_order_under_roll_and_tilt():
    """Views rolled through ±180° (where OpenCV may hand the grid back turned) and tilted: the detected
    corners are the projected truth, corner for corner, to a fraction of a pixel."""
    with board_scene(0) as s:
        T0 = s.camera_pose_above_target(HEIGHT, 0.0)
        for roll_deg, tilt in ((0, (0, 0)), (90, (0.3, 0)), (179, (0, 0.3)), (-120, (-0.4, 0.2)), (60, (0.5, -0.3))):
            T = T0.copy()
            centre = object_frame(s)[:3, :3] @ PATTERN.object_points.mean(axis=0) + object_frame(s)[:3, 3]
            T[:3, :3] = T0[:3, :3] @ rotation_exp(np.array([*tilt, np.radians(roll_deg)]))
            T[:3, 3] = centre - HEIGHT * T[:3, 2]
            d = C.detect(cv2.cvtColor(s.render(T), cv2.COLOR_RGB2BGR), PATTERN, f"roll {roll_deg}")
            assert d is not None
            err = np.linalg.norm(d.corners - truth_pixels(s, T), axis=1)
            assert err.max() < 0.6, (roll_deg, err.max())


def test_mirrored_and_turned_grids_are_put_back_in_order():
    grid = np.stack(np.meshgrid(np.arange(8) * 15.0 + 40, np.arange(5) * 15.0 + 60), axis=-1)  # (rows, cols, 2)
    grey = np.full((240, 320), 255, np.uint8)
    grey[60 - 15:60, 40 - 15:40] = 0                                    # the black square outside corner 0
    canonical = grid.reshape(-1, 2).astype(np.float32)
    for given in (grid, grid[:, ::-1], grid[::-1, ::-1], grid[::-1]):
        out = C._canonical_chessboard(np.ascontiguousarray(given.reshape(-1, 2), np.float32), grey, PATTERN)
        np.testing.assert_array_equal(out, canonical)


def test_a_misplaced_corner_is_refused():
    grid = np.stack(np.meshgrid(np.arange(8) * 15.0, np.arange(5) * 15.0), axis=-1).reshape(-1, 2)
    assert C._regular_grid(grid, PATTERN)
    grid[20] += (6.0, 6.0)
    assert not C._regular_grid(grid, PATTERN)


# ---------------------------------------------------------------------------- accuracy
@pytest.fixture(scope="module")
def runs():
    """Five seeds: 15 planned views each of a distorted camera on a mount ~2°/5 mm off the default;
    (images, flange poses, true mount, true intrinsics, detections, names not found, calibration)."""
    out = []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        X = true_mount(rng)
        with board_scene(seed, hand_eye=X) as s:
            images, cams = capture(s, 15, rng)
            truth = s.true_intrinsics
        dets, missing = C.detect_all(images, PATTERN)
        out.append((images, [T @ np.linalg.inv(X) for T in cams], X, truth, dets, missing,
                    C.calibrate_camera(dets, (320, 240))))
    return out


def test_intrinsics_from_15_views_within_the_targets(runs):
    """f_x, f_y within 0.5 %, principal point within 3σ (OpenCV's standard deviation: free p1, p2 trade
    off against it, σ ≈ 0.4–0.6 px here) and 1.5 px, k1 within 0.02 (truth −0.2), over 5 seeds."""
    for _, _, _, truth, _, missing, calib in runs:
        assert not missing
        k = calib.intrinsics
        assert abs(k.fx / truth.fx - 1) < 0.005 and abs(k.fy / truth.fy - 1) < 0.005
        for n in ("cx", "cy"):
            assert abs(getattr(k, n) - getattr(truth, n)) < min(3 * calib.std[n], 1.5), n
        assert abs(k.dist[0] - truth.dist[0]) < 0.02
        assert calib.rms_px < 0.3 and not calib.outliers and calib.model == ("k1", "k2", "p1", "p2")
        assert set(calib.std) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"} and not calib.unidentified


TANGENTIAL = (-0.2, 0.05, 0.001, -0.0008)


@pytest.fixture(scope="module")
def tangential_views():
    """Three seeds of 15 views of a lens with tangential distortion: [(detections, true intrinsics)]."""
    out = []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        with board_scene(seed, distortion=TANGENTIAL) as s:
            images, _ = capture(s, 15, rng)
            truth = s.true_intrinsics
        dets, missing = C.detect_all(images, PATTERN)
        assert not missing
        out.append((dets, truth))
    return out


def test_tangential_distortion_is_estimated_by_default(tangential_views):
    """p1 = 0.001, p2 = −0.0008: the default (k1, k2, p1, p2) puts the principal point within 0.75 px
    (fixing p1 = p2 = 0 puts it 1–1.5 px off on the same detections) and finds p1, p2 within 0.0004."""
    for dets, truth in tangential_views:
        calib = C.calibrate_camera(dets, (320, 240))
        k = calib.intrinsics
        assert calib.model == ("k1", "k2", "p1", "p2")
        assert np.hypot(k.cx - truth.cx, k.cy - truth.cy) < 0.75
        np.testing.assert_allclose(k.dist[2:4], TANGENTIAL[2:4], atol=4e-4)
        assert not calib.unidentified
        fixed = C.calibrate_camera(dets, (320, 240), tangential=False).intrinsics
        assert np.hypot(fixed.cx - truth.cx, fixed.cy - truth.cy) > 0.75
        assert fixed.dist[2:4] == (0.0, 0.0)


def test_a_term_the_views_cannot_tell_apart_is_named(tangential_views):
    """Freeing k3 on views that keep 15 px inside the image: k2 and k3 trade off (variance inflation
    above MAX_VIF, or not told from 0 with a 1σ of pixels at the image corners); fx..p2 stay identified."""
    dets, _ = tangential_views[0]
    calib = C.calibrate_camera(dets, (320, 240), k3=True)
    assert calib.model == ("k1", "k2", "p1", "p2", "k3")
    assert "k2" in calib.unidentified and set(calib.unidentified) <= {"k1", "k2", "k3"}
    assert calib.terms["k2"]["vif"] > C.MAX_VIF > max(calib.terms[n]["vif"] for n in ("fx", "fy", "cx", "cy"))
    assert calib.to_dict()["unidentified"] == calib.unidentified
    k = C.calibrate_camera(dets, (320, 240))
    assert set(k.terms) == set(k.std) and all(1 <= t["vif"] < C.MAX_VIF for t in k.terms.values())


@pytest.mark.parametrize("method", list(C.HAND_EYE_METHODS))
def test_hand_eye_from_10_poses_within_1mm_and_0_35deg(runs, method):
    """Each OpenCV method, board poses from the calibrated intrinsics, first 10 views, 5 seeds (the
    rotation error follows the principal point's: 1 px off is 0.23° at f = 250 px)."""
    for _, flanges, X, _, dets, _, calib in runs:
        he = C.calibrate_hand_eye(flanges[:10], [C.board_pose(d, calib.intrinsics) for d in dets[:10]],
                                  method=method)
        dX = np.linalg.inv(X) @ he.T_flange_camera
        assert np.linalg.norm(dX[:3, 3]) < 1e-3
        assert np.degrees(np.linalg.norm(rotation_log(dX[:3, :3]))) < 0.35
        d = he.to_dict()["consistency"]
        assert d["rms_mm"] < 1.0 and d["rms_deg"] < 0.5


def test_consistency_residuals_name_a_bad_pose():
    """Exact board poses give X back and no spread; one flange pose off by 5 mm shows in its own view."""
    rng = np.random.default_rng(3)
    X = true_mount(rng)
    T_base_board = np.eye(4)
    T_base_board[:3, 3] = (0.45, 0.0, 0.0)
    flanges, boards = [], []
    for _ in range(8):
        F = np.eye(4)
        F[:3, :3] = rotation_exp(rng.normal(0, 0.5, 3))
        F[:3, 3] = (0.4, 0.0, 0.2) + rng.normal(0, 0.05, 3)
        flanges.append(F)
        boards.append(np.linalg.inv(F @ X) @ T_base_board)
    he = C.calibrate_hand_eye(flanges, boards, method="park")
    np.testing.assert_allclose(he.T_flange_camera, X, atol=1e-9)
    assert he.spread_mm.max() < 1e-6
    flanges[4] = flanges[4].copy()
    flanges[4][:3, 3] += (0.005, 0.0, 0.0)
    he = C.calibrate_hand_eye(flanges, boards, method="park", names=[f"v{i}" for i in range(8)])
    assert int(np.argmax(he.spread_mm)) == 4 and he.spread_mm[4] > 2.0


# ---------------------------------------------------------------------------- bad input
def test_too_few_views_and_mismatched_poses_are_clear_errors(runs):
    dets = runs[0][4][:3]
    with pytest.raises(ValueError, match=r"at least 5 views.*got 3; board not found in blank.png"):
        C.calibrate_camera(dets, (320, 240), missing=["blank.png"])
    with pytest.raises(ValueError, match="3 flange poses but 2 board poses"):
        C.calibrate_hand_eye([np.eye(4)] * 3, [np.eye(4)] * 2)
    with pytest.raises(ValueError, match="at least 3 views"):
        C.calibrate_hand_eye([np.eye(4)] * 2, [np.eye(4)] * 2)
    with pytest.raises(ValueError, match="choose one of tsai, park"):
        C.calibrate_hand_eye([np.eye(4)] * 3, [np.eye(4)] * 3, method="svd")


def test_an_outlier_view_is_flagged(runs):
    dets = list(runs[1][4])
    noisy = np.random.default_rng(0).normal(0.0, 2.0, dets[6].corners.shape).astype(np.float32)
    dets[6] = C.Detection(dets[6].name, dets[6].corners + noisy, dets[6].object_points)
    calib = C.calibrate_camera(dets, (320, 240))
    assert calib.outliers == [dets[6].name]


def test_charuco_board_calibrates_where_opencv_has_it():
    if not hasattr(cv2, "aruco") or not hasattr(cv2.aruco, "CharucoDetector"):
        pytest.skip("this OpenCV has no ChArUco detector")
    pat = C.Pattern.parse("charuco:8x5:0.01:0.007")
    rng = np.random.default_rng(11)
    with board_scene(11, pattern=pat, distortion=()) as s:
        images, _ = capture(s, 8, rng, pattern=pat)
        truth = s.true_intrinsics
    dets, missing = C.detect_all(images, pat)
    assert len(dets) >= 6
    k = C.calibrate_camera(dets, (320, 240)).intrinsics
    assert abs(k.fx / truth.fx - 1) < 0.01 and abs(k.cx - truth.cx) < 2.0


# ---------------------------------------------------------------------------- the command
def _write(folder, images):
    folder.mkdir()
    for name, image in images:
        cv2.imwrite(str(folder / name), image)


def test_calibrate_commands_write_what_intrinsics_and_hand_eye_read(runs, tmp_path, capsys):
    images, flanges, X, truth = runs[2][:4]
    views = tmp_path / "views"
    _write(views, images[:12] + [("view_999.png", np.full((240, 320, 3), 255, np.uint8))])
    save_flange_poses(views / "poses.json", flanges[:12] + [flanges[0]])
    pattern = "chessboard:8x5:0.01"
    cam, plot, he = tmp_path / "camera.yaml", tmp_path / "residuals.png", tmp_path / "hand_eye.json"
    assert main(["calibrate", "camera", "--images", str(views), "--pattern", pattern, "--out", str(cam),
                 "--plot", str(plot), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["used"] == 12 and r["not_found"] == ["view_999.png"] and len(r["views"]) == 12
    k = load_intrinsics(cam)
    assert abs(k.fx / truth.fx - 1) < 0.005 and k.dist[0] == pytest.approx(r["distortion"][0])
    assert cv2.imread(str(plot)) is not None
    he_plot = tmp_path / "consistency.png"
    assert main(["calibrate", "hand-eye", "--images", str(views), "--pattern", pattern, "--intrinsics", str(cam),
                 "--method", "park", "--out", str(he), "--plot", str(he_plot), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["used"] == 12 and r["not_found"] == ["view_999.png"] and r["method"] == "park"
    assert cv2.imread(str(he_plot)).shape[1] > 500
    dX = np.linalg.inv(X) @ load_hand_eye(he)
    assert np.linalg.norm(dX[:3, 3]) < 1e-3 and np.degrees(np.linalg.norm(rotation_log(dX[:3, :3]))) < 0.35
    assert len(r["consistency"]["per_view"]) == 12


def test_calibrate_command_errors_are_one_clear_line(runs, tmp_path, capsys):
    images, flanges = runs[0][:2]
    views = tmp_path / "views"
    _write(views, images[:6])
    save_flange_poses(views / "poses.json", flanges[:5])
    cam = tmp_path / "camera.yaml"
    save_intrinsics(cam, DEFAULT_INTRINSICS)
    cases = [
        (["hand-eye", "--intrinsics", str(cam)], "5 flange poses but .* 6 images"),
        (["hand-eye", "--intrinsics", str(cam), "--pattern", "chessboard:8x6:0.01"], "pose is ambiguous"),
        (["camera", "--images", str(tmp_path / "nowhere")], "no such folder"),
    ]
    for extra, message in cases:
        argv = ["calibrate", *extra[:1], "--images", str(views), "--pattern", "chessboard:8x5:0.01", *extra[1:]]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and re.search(message, err), err
    few = tmp_path / "few"
    _write(few, images[:3])
    assert main(["calibrate", "camera", "--images", str(few), "--pattern", "chessboard:8x5:0.01"]) == 2
    assert "at least 5 views with the board found, got 3" in capsys.readouterr().err


def test_sim_board_distortion_and_supersample_options_are_checked():
    img = PATTERN.board_image()
    with pytest.raises(ValueError, match="board_size"):
        SimScene(board_image=img)
    with pytest.raises(ValueError, match="board_image must be a uint8"):
        SimScene(board_image=img.astype(float), board_size=(0.1, 0.08))
    with pytest.raises(ValueError, match="too strong"):
        SimScene(distortion=(-2.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="supersample"):
        SimScene(supersample=5)
    with pytest.raises(ValueError, match="goes in SimScene\\(distortion"):
        SimScene(DEFAULT_INTRINSICS.__class__(250.0, 250.0, 159.5, 119.5, 320, 240, dist=(0.1, 0, 0, 0)))
    with SimScene() as s:
        with pytest.raises(ValueError, match="no calibration board"):
            s.board_pose()
        assert s.true_intrinsics == s.intrinsics


def test_supersampled_render_keeps_the_pixel_centres():
    """The target's dark-pixel centroid from a 3× supersampled render is its projected centroid, as
    in the plain render (pixel centres at integers in both grids)."""
    for ss in (1, 3):
        with SimScene(supersample=ss) as s:
            grey = cv2.cvtColor(s.render(), cv2.COLOR_RGB2GRAY).astype(float)
            w = (255.0 - grey) / 255.0                        # coverage of each pixel by the dark target
            v, u = np.mgrid[0:240, 0:320]
            centroid = np.array([(w * u).sum(), (w * v).sum()]) / w.sum()
            want = s.project(s.target_corners()).mean(axis=0)
            np.testing.assert_allclose(centroid, want, atol=0.05 if ss == 3 else 0.5)


def test_calibrate_camera_writes_ros_camera_info(runs, tmp_path, capsys):
    images = runs[3][0]
    views = tmp_path / "views"
    _write(views, images[:10])
    info = tmp_path / "camera_info.yaml"
    assert main(["calibrate", "camera", "--images", str(views), "--pattern", "chessboard:8x5:0.01", "--format", "ros",
                 "--out", str(info), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    doc = yaml.safe_load(info.read_text())
    assert doc["distortion_model"] == "plumb_bob" and r["format"] == "ros"
    k = load_intrinsics(info)
    assert (k.fx, k.fy, k.cx, k.cy) == (r["fx"], r["fy"], r["cx"], r["cy"]) and list(k.dist) == r["distortion"]
    assert main(["calibrate", "camera", "--images", str(views), "--pattern", "chessboard:8x5:0.01", "--format", "ros",
                 "--out", str(tmp_path / "camera.xml")]) == 2
    assert "--format ros is written as .yaml or .yml" in capsys.readouterr().err


@pytest.mark.parametrize("target", ["camera", "hand-eye"])
def test_plot_paths_are_checked_before_any_work(target, tmp_path, capsys):
    """A bad suffix, a folder or an existing file (without --force) is refused with status 2 before the
    images are read (the images folder here does not even exist)."""
    existing = tmp_path / "old.png"
    existing.write_bytes(b"x")
    extra = ["--intrinsics", str(tmp_path / "none.yaml")] if target == "hand-eye" else []
    for plot, message in ((tmp_path / "p.xyz", "must end in"), (tmp_path, "folder"),
                          (existing, "the file exists"), (tmp_path / "no" / "p.png", "does not exist")):
        try:
            status = main(["calibrate", target, "--images", str(tmp_path / "nowhere"),
                           "--pattern", "chessboard:8x5:0.01", *extra, "--plot", str(plot)])
        except SystemExit as exc:    # argparse's own refusal: usage, then the one-line reason
            status = exc.code
        err = capsys.readouterr().err
        assert status == 2 and message in err.splitlines()[-1], err
    assert existing.read_bytes() == b"x"


def test_a_calibration_no_lens_has_is_not_written(runs, tmp_path, capsys, monkeypatch):
    """What `--intrinsics` would refuse (here k1 = −1: the model folds back inside the image) is not written."""
    from vservo.commands import calibrate
    real = calibrate.calibrate_camera

    def folding(*args, **kw):
        calib = real(*args, **kw)
        calib.intrinsics = dataclasses.replace(calib.intrinsics, dist=(-1.0, 0.0, 0.0, 0.0, 0.0))
        return calib
    monkeypatch.setattr(calibrate, "calibrate_camera", folding)
    views = tmp_path / "views"
    _write(views, runs[0][0][:6])
    out = tmp_path / "camera.yaml"
    assert main(["calibrate", "camera", "--images", str(views), "--pattern", "chessboard:8x5:0.01",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "folds back" in err and "nothing written" in err and not out.exists()
