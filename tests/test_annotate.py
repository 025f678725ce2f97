"""Annotated run video (vservo.outputs.annotate.RunVideo) and the simulator's third-person view."""
import math
import statistics
import time

import cv2
import numpy as np
import pytest

from hal.sim.scene import SimScene
from rigmodel.kinematics import HOME
from vservo.loop.pipeline import IterationRecord, build_pipeline
from vservo.outputs.annotate import CURRENT, DESIRED, RunVideo, equivalent_ellipse
from vservo.vision.features import Features, extract_features, features_from_central


@pytest.fixture(scope="module")
def scene():
    with SimScene() as s:
        yield s


def grey(scene) -> np.ndarray:
    return cv2.cvtColor(scene.render(), cv2.COLOR_RGB2GRAY)


def record(index, f: Features, desired: Features) -> IterationRecord:
    err = f.vector - desired.vector if f.valid else np.full(4, np.nan)
    return IterationRecord(index, f, f.valid, f.reason, err, np.zeros(6), False)


@pytest.fixture(scope="module")
def run_frames(scene):
    """Eight frames of the camera moving off the desired pose (HOME), the fifth with the target gone."""
    desired_image = grey(scene)
    desired = extract_features(desired_image, scene.intrinsics)
    frames = []
    T_d, target = scene.camera_pose(), scene.target_pose()
    away = target.copy()
    away[2, 3] -= 10.0                                     # 10 m below the table: out of view
    try:
        for i in range(8):
            T = T_d.copy()
            T[:3, 3] += T_d[:3, :3] @ np.array([0.002 * i, -0.001 * i, 0.003 * i])
            scene.set_configuration(scene.configuration_for_camera_pose(T))
            scene.set_target_pose(away if i == 4 else target)
            image = grey(scene)
            frames.append((image, record(i, extract_features(image, scene.intrinsics), desired)))
    finally:
        scene.set_configuration(HOME)
        scene.set_target_pose(target)
    return desired_image, desired, frames


def read_back(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def colour_mask(image, bgr, tol=100):
    """Pixels within `tol` of `bgr` in every channel (anti-aliased lines blend with the background)."""
    return np.all(np.abs(image.astype(int) - bgr) < tol, axis=2)


def test_frames_are_written_and_read_back(scene, run_frames, tmp_path):
    desired_image, desired, frames = run_frames
    assert not frames[4][1].valid
    path = tmp_path / "run.mp4"
    with RunVideo(path, scene.intrinsics, desired, desired_image=desired_image) as video:
        for image, rec in frames:
            video.add(image, rec)
    back = read_back(path)
    assert len(back) == len(frames) == video.frames
    assert back[0].shape == (240, 320, 3)
    assert path.stat().st_size < 10_000 * len(frames)           # modest: measured about 2 kB a frame
    last = back[-1]
    # the desired contour: magenta along the desired target's outline; the current one green
    x, y, w, h = desired.bbox
    assert colour_mask(last[y - 1:y + 2, x + 10:x + w - 10], DESIRED).any()
    x, y, w, h = frames[-1][1].features.bbox
    assert colour_mask(last[y - 1:y + 2, x + 10:x + w - 10], CURRENT).any()
    assert not colour_mask(back[4], CURRENT).any()               # target lost: no current contour


def test_annotation_draws_path_axis_and_text(scene, run_frames):
    desired_image, desired, frames = run_frames
    video = RunVideo("unused.mp4", scene.intrinsics, desired, desired_image=desired_image)
    for image, rec in frames[:-1]:
        video.annotate(image, rec)
    out = video.annotate(*frames[-1])
    k = scene.intrinsics
    f = frames[-1][1].features
    u, v = k.fx * f.xg + k.cx, k.fy * f.yg + k.cy
    assert colour_mask(out[round(v) - 1:round(v) + 2, round(u) - 1:round(u) + 2], CURRENT).any()   # centroid
    A = equivalent_ellipse(f)[0]
    end = (round(k.fx * (f.xg + 0.9 * A * math.cos(f.alpha)) + k.cx),
           round(k.fy * (f.yg + 0.9 * A * math.sin(f.alpha)) + k.cy))
    assert colour_mask(out[end[1] - 1:end[1] + 2, end[0] - 1:end[0] + 2], CURRENT).any()            # the axis
    start = frames[0][1].features
    u0, v0 = k.fx * start.xg + k.cx, k.fy * start.yg + k.cy
    assert colour_mask(out[round(v0) - 2:round(v0) + 3, round(u0) - 2:round(u0) + 3], (0, 220, 255)).any()  # path
    assert (out[:40, :150] != out[:40, :150].max()).any()        # text drawn top left
    lost = video.annotate(*frames[4])
    assert colour_mask(lost[:20, :150], (0, 0, 255)).any()       # LOST in red


def test_equivalent_ellipse_of_a_rectangle():
    """A uniform L × W rectangle: μ20 = a L²/12, μ02 = a W²/12, so the semi-axes 2·sqrt(λ) are L/√3, W/√3."""
    L, W, theta = 0.4, 0.1, 0.3
    a = L * W
    c, s = math.cos(theta), math.sin(theta)
    R = np.array([[c, -s], [s, c]])
    cov = R @ np.diag([L ** 2 / 12, W ** 2 / 12]) @ R.T * a
    f = features_from_central(0.1, -0.05, a, (cov[0, 0], cov[0, 1], cov[1, 1], 0, 0, 0, 0))
    A, B, alpha = equivalent_ellipse(f)
    assert (A, B, alpha) == pytest.approx((L / math.sqrt(3), W / math.sqrt(3), theta))
    assert equivalent_ellipse(Features.from_values(0, 0, 0.01, 0)) is None


def test_desired_from_values_is_drawn_as_a_marker(scene, run_frames, tmp_path):
    _, desired, frames = run_frames
    by_value = Features.from_values(desired.xg, desired.yg, desired.a, desired.alpha)
    video = RunVideo(tmp_path / "v.avi", scene.intrinsics, by_value)
    out = video.annotate(*frames[0])
    k = scene.intrinsics
    u, v = round(k.fx * desired.xg + k.cx), round(k.fy * desired.yg + k.cy)
    assert colour_mask(out[v - 4:v + 5, u - 4:u + 5], DESIRED).any()
    video.add(*frames[0])
    video.close()
    assert len(read_back(tmp_path / "v.avi")) == 1


def test_third_person_view_is_side_by_side(scene, run_frames, tmp_path):
    desired_image, desired, frames = run_frames
    view = scene.third_person_view(160, 120)
    assert view.shape == (120, 160, 3) and view.dtype == np.uint8
    assert (view.min(axis=2) < 100).sum() > 500                 # the dark arm modules are in view
    path = tmp_path / "side.mp4"
    with RunVideo(path, scene.intrinsics, desired, desired_image=desired_image,
                  third_person=lambda: scene.third_person_view(160, 120)) as video:
        for image, rec in frames:
            video.add(image, rec)
    back = read_back(path)
    assert len(back) == len(frames) and back[0].shape == (240, 640, 3)
    assert video.third_person_frames >= 1


def test_third_person_refresh_keeps_within_its_budget(scene, run_frames, tmp_path):
    """Virtual time: frames every 100 ms, a third-person render costs 20 ms, budget 5 %: the render's
    share of the elapsed time never exceeds the budget by more than one render, and it is refreshed."""
    desired_image, desired, frames = run_frames
    t = [0.0]

    def render():
        t[0] += 0.020
        return np.zeros((240, 320, 3), np.uint8)

    video = RunVideo(tmp_path / "b.mp4", scene.intrinsics, desired, third_person=render, third_person_budget=0.05,
                     clock=lambda: t[0])
    image, rec = frames[0]
    for _ in range(100):
        video.add(image, rec)
        t[0] += 0.100
    video.close()
    elapsed = t[0]
    spent = 0.020 * video.third_person_frames
    assert spent <= 0.05 * elapsed + 0.020
    assert video.third_person_frames >= 0.05 * elapsed / 0.020 - 1     # about 1 in 4 frames


def test_bad_input_is_refused(scene, run_frames, tmp_path):
    desired_image, desired, frames = run_frames
    with pytest.raises(ValueError, match=r"\.mp4 or \.avi"):
        RunVideo(tmp_path / "v.gif", scene.intrinsics, desired)
    with pytest.raises(ValueError, match="not valid"):
        RunVideo(tmp_path / "v.mp4", scene.intrinsics, Features.invalid("nothing"))
    video = RunVideo(tmp_path / "v.mp4", scene.intrinsics, desired)
    video.add(*frames[0])
    with pytest.raises(ValueError, match="one size per video"):
        video.add(np.zeros((240, 330), np.uint8), frames[1][1])
    video.close()


def test_video_costs_a_fraction_of_a_servo_iteration(scene, run_frames, tmp_path):
    """Side by side in one process, interleaved: writing one annotated 320×240 frame (`add`) against
    one servo iteration (render, features, law, resolver).  Measured about
    0.55 ms against 4–5 ms; the bound is the issue's 20 %."""
    desired_image, desired, frames = run_frames
    pipeline = build_pipeline({"resolver": "pinv"}, scene.intrinsics, 0.10, desired_image=desired_image)
    pipeline.step(desired_image, HOME)
    video = RunVideo(tmp_path / "t.mp4", scene.intrinsics, desired, desired_image=desired_image)
    loop, add = [], []
    for _ in range(40):
        t0 = time.perf_counter()
        image = grey(scene)
        rec = pipeline.step(image, HOME)
        t1 = time.perf_counter()
        video.add(image, rec)
        t2 = time.perf_counter()
        loop.append(t1 - t0)
        add.append(t2 - t1)
    video.close()
    assert statistics.median(add) < 0.2 * statistics.median(loop)


def drawn_text(monkeypatch, video, frames) -> list[str]:
    """The first text line drawn on each annotated frame (cv2.putText watched)."""
    import vservo.outputs.annotate as annotate
    lines: list[str] = []
    real = annotate.cv2.putText
    monkeypatch.setattr(annotate.cv2, "putText", lambda img, text, *a, **k: (lines.append(text), real(img, text, *a, **k))[1])
    firsts = []
    for image, rec in frames:
        lines.clear()
        video.annotate(image, rec)
        firsts.append(lines[0])
    return firsts


def test_the_overlay_names_the_trial(scene, run_frames, monkeypatch):
    """Each frame says its trial; a run that counts its iterations from 0 again is the next trial,
    and its centroid path starts afresh."""
    desired_image, desired, frames = run_frames
    video = RunVideo("unused.mp4", scene.intrinsics, desired, desired_image=desired_image, trials=3)
    first = drawn_text(monkeypatch, video, frames[:3] + frames[:2])
    assert [line.split("  ")[0] for line in first] == ["trial 1/3"] * 3 + ["trial 2/3"] * 2
    assert first[0].startswith("trial 1/3  iter 0  VALID") and len(video._path_px) == 2
    video.begin_trial(7)
    assert drawn_text(monkeypatch, video, frames[:1])[0].startswith("trial 7/3  iter 0")
    recorded = RunVideo("unused.mp4", scene.intrinsics, desired, trial=4)
    assert drawn_text(monkeypatch, recorded, frames[:1])[0].startswith("trial 4  iter 0")
    with pytest.raises(ValueError, match="trial must be an integer"):
        RunVideo("unused.mp4", scene.intrinsics, desired, trial=-1)


def test_the_trial_number_is_in_the_pixels(scene, run_frames):
    """Rendered, not only asked for: trial 1 and trial 2 of the same frame differ in the text band."""
    desired_image, desired, frames = run_frames
    image, rec = frames[0]
    one = RunVideo("unused.mp4", scene.intrinsics, desired, desired_image=desired_image).annotate(image, rec)
    two = RunVideo("unused.mp4", scene.intrinsics, desired, desired_image=desired_image, trial=2).annotate(image, rec)
    band = slice(0, 20)
    assert (one[band] != two[band]).any() and (one[40:] == two[40:]).all()
