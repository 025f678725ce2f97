"""`vservo track`: a synthetic sequence (a dark target moving among dark distractors, one frame occluded)
tracked frame by frame from a folder and a pattern; strict JSON, CSV, video, plot; bad options refused."""
import csv
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from hal.errors import CameraLost
from rigmodel.camera import CameraIntrinsics, Frame
from vservo.cli import Stopped, main
from vservo.commands import track as track_cmd
from vservo.vision.targets import parse_target

W, H = 160, 120
FRAMES = 6
LOST = 3                       # the frame where the target is hidden
ROI = "20,40,40,40"            # around the target in frame 0


def target_truth(k: int) -> tuple[float, float, float]:
    """(u, v, angle°) of the target's centre in frame k: 8 px right and 10° per frame."""
    return 40.0 + 8.0 * k, 60.0, 10.0 * k


def target_mask(k: int) -> np.ndarray:
    """The pixels of the target in frame k: a 22×12 px rectangle (`target_truth`)."""
    mask = np.zeros((H, W), np.uint8)
    u, v, angle = target_truth(k)
    box = cv2.boxPoints(((u, v), (22, 12), angle))
    cv2.fillPoly(mask, [np.round(box * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return mask


def scene(k: int) -> np.ndarray:
    """Frame k: a light background with a gradient, two dark discs (one larger than the target, one of
    about its area), and the dark target (`target_mask`; absent in frame LOST)."""
    image = np.tile(np.linspace(170, 210, W, dtype=np.float32), (H, 1)).astype(np.uint8)
    cv2.circle(image, (128, 28), 16, 40, -1)           # larger distractor
    cv2.circle(image, (130, 96), 10, 40, -1)           # distractor of about the target's area
    if k != LOST:
        image[target_mask(k) == 1] = 40
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)


@pytest.fixture
def frames_dir(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(FRAMES):
        assert cv2.imwrite(str(folder / f"img{k}.png"), scene(k))
    return folder


def run_json(capsys, *argv) -> dict:
    assert main(["track", *map(str, argv), "--json"]) == 0
    text = capsys.readouterr().out
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))


def test_the_target_is_tracked_among_distractors_and_the_hidden_frame_is_lost(capsys, frames_dir):
    doc = run_json(capsys, frames_dir, "--roi", ROI)
    rows, s = doc["frames"], doc["summary"]
    assert [r["index"] for r in rows] == list(range(FRAMES))
    assert [r["file"].rsplit("/", 1)[-1] for r in rows] == [f"img{k}.png" for k in range(FRAMES)]
    assert [r["valid"] for r in rows] == [k != LOST for k in range(FRAMES)]
    for k, r in enumerate(rows):
        if k == LOST:
            assert r["reason"] and r["centroid_px"] is None and r["area_px"] is None and r["alpha_deg"] is None
            continue
        m = cv2.moments(target_mask(k), binaryImage=True)      # the exact truth of the pixels drawn
        angle = np.degrees(0.5 * np.arctan2(2 * m["mu11"], m["mu20"] - m["mu02"]))
        assert r["reason"] is None
        assert np.allclose(r["centroid_px"], (m["m10"] / m["m00"], m["m01"] / m["m00"]), atol=1e-6), k
        assert r["area_px"] == m["m00"]
        assert (r["alpha_deg"] - angle + 90) % 180 - 90 == pytest.approx(0, abs=1e-6)  # the axis, mod 180°
    assert s["frames"] == FRAMES and s["valid"] == FRAMES - 1 and s["lost"] == 1 and s["lost_frames"] == [LOST]
    assert sum(s["lost_reasons"].values()) == 1 and s["ended"] == "end of the source"
    assert s["intrinsics_source"].startswith("nominal: 60°") and s["target"].startswith("region")
    assert s["fps"] > 0 and s["measure_ms"] > 0


def test_text_summary_names_the_lost_frame_and_the_nominal_intrinsics(capsys, frames_dir):
    assert main(["track", str(frames_dir), "--roi", ROI]) == 0
    out = capsys.readouterr().out
    assert f"{FRAMES} frames" in out and f"seen in {FRAMES - 1}, lost in 1" in out
    assert f"lost frame {LOST} (img{LOST}.png): " in out
    assert "intrinsics nominal: 60° horizontal field of view" in out and "nan" not in out.lower()
    assert main(["track", str(frames_dir)]) == 0                   # clutter: no only candidate to acquire
    out = capsys.readouterr().out
    assert f"seen in 0, lost in {FRAMES}" in out and "give --roi X,Y,W,H around it" in out


def test_a_pattern_source_and_max_frames(capsys, tmp_path):
    for k in range(FRAMES):
        cv2.imwrite(str(tmp_path / f"image.{k + 1:04d}.png"), scene(k))
    doc = run_json(capsys, tmp_path / "image.%04d.png", "--roi", ROI, "--max-frames", 2, "--intrinsics",
                   "150,150,79.5,59.5")
    assert [r["file"].rsplit("/", 1)[-1] for r in doc["frames"]] == ["image.0001.png", "image.0002.png"]
    assert doc["summary"]["ended"] == "--max-frames 2" and doc["summary"]["intrinsics_source"] == "given"
    assert doc["summary"]["intrinsics"]["fx"] == 150.0


def test_csv_has_one_row_per_frame_with_named_columns(capsys, tmp_path, frames_dir):
    path = tmp_path / "track.csv"
    run_json(capsys, frames_dir, "--roi", ROI, "--csv", path)
    with open(path, newline="") as fh:
        table = list(csv.reader(fh))
    assert tuple(table[0]) == track_cmd.csv_fields(4)
    assert table[0][:8] == ["index", "file", "valid", "reason", "u", "v", "area_px", "alpha_deg"]
    assert len(table) == FRAMES + 1
    rows = [dict(zip(table[0], r)) for r in table[1:]]
    assert [r["valid"] for r in rows] == ["0" if k == LOST else "1" for k in range(FRAMES)]
    lost = rows[LOST]
    assert lost["reason"] and lost["u"] == lost["v"] == lost["area_px"] == lost["t_x"] == ""
    assert float(rows[0]["u"]) == pytest.approx(40.0, abs=0.5) and rows[0]["reason"] == ""


def test_video_draws_every_frame_and_the_lost_one_in_red(capsys, tmp_path, frames_dir):
    video, figure = tmp_path / "track.avi", tmp_path / "track.png"
    run_json(capsys, frames_dir, "--roi", ROI, "--video", video, "--plot", figure)
    cap = cv2.VideoCapture(str(video))
    shots = []
    while True:
        ok, image = cap.read()
        if not ok:
            break
        shots.append(image)
    cap.release()
    assert len(shots) == FRAMES and shots[0].shape == (H, W, 3)

    def red_text(image):  # pixels of the LOST colour (BGR 0, 0, 255) in the text band
        band = image[:14].astype(int)
        return int(np.sum((band[..., 2] > 160) & (band[..., 1] < 90) & (band[..., 0] < 90)))
    assert red_text(shots[LOST]) > 20 and red_text(shots[LOST - 1]) == 0
    green = (shots[2][..., 1].astype(int) - shots[2][..., 2] > 80) & (shots[2][..., 1] > 150)
    ys, xs = np.nonzero(green[16:])                 # the outline, axis and track, below the text band
    assert len(xs) and abs(xs.mean() - target_truth(2)[0]) < 12
    assert cv2.imread(str(figure)) is not None


def test_bad_options_are_refused_before_any_work(capsys, tmp_path, frames_dir):
    def refused(*argv, match):
        out = tmp_path / "out.csv"
        try:
            status = main(["track", *map(str, argv), "--csv", str(out)])
        except SystemExit as exc:          # argparse's refusal of a value
            status = exc.code
        assert status == 2, argv
        assert match in capsys.readouterr().err, argv
        assert not out.exists()
    refused(frames_dir, "--roi", "1,2,3", match="--roi: ROI '1,2,3': give X,Y,W,H")
    refused(frames_dir, "--roi=-1,2,3,4", match="X and Y must be ≥ 0")
    refused(frames_dir, "--roi", "150,100,20,30", match="--roi: ROI 150,100,20,30 is not inside the 160×120 image")
    refused(frames_dir, "--max-frames", "0", match="outside 1..")
    refused(frames_dir, "--tag-size=-0.05", match="outside (0, 10] m")
    refused(frames_dir, "--tag-size", "0.05", match="a tag size applies to apriltag/aruco targets only")
    refused(frames_dir, "--target", "apriltag:36h11", match="a tag needs --intrinsics")
    refused(frames_dir, "--target", "blob", match="blob")
    refused(tmp_path / "missing", match="no such file or folder")
    refused(tmp_path / "nowhere" / "img%03d.png", match="does not exist")
    refused(frames_dir, "--intrinsics", "1,2", match="intrinsics '1,2': no such calibration file")
    refused(frames_dir, "--intrinsics", "0.5,0.5,79.5,59.5", match="fx = 0.5 px gives a 179° field of view")
    refused("sim", match="needs its arm")
    refused("nosuchcamera", match="no such file or folder")
    exists = tmp_path / "exists.csv"
    exists.write_text("keep")
    assert main(["track", str(frames_dir), "--roi", ROI, "--csv", str(exists)]) == 2
    assert exists.read_text() == "keep"


def test_an_unreadable_frame_is_an_error_naming_the_file(capsys, tmp_path, frames_dir):
    (frames_dir / "img4.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)
    out = tmp_path / "t.csv"
    assert main(["track", str(frames_dir), "--roi", ROI, "--csv", str(out)]) == 2
    err = capsys.readouterr().err
    assert "img4.png" in err and "frame 4" in err and not out.exists()


class ScriptedCamera:
    """Frames of `scene`, then `end` raised from grab()."""

    def __init__(self, n: int, end: BaseException):
        self.intrinsics, self.n, self.end, self.k = CameraIntrinsics.from_fov(W, H, 60.0), n, end, 0

    def grab(self):
        if self.k >= self.n:
            raise self.end
        self.k += 1
        return Frame(scene(self.k - 1), 0.0, self.k - 1)

    def close(self):
        self.k = self.n


def test_a_stop_signal_or_a_lost_camera_ends_the_stream_with_the_frames_so_far():
    def target():
        return parse_target("region:dark", roi=(20, 40, 40, 40))
    stopped = track_cmd.track(ScriptedCamera(2, Stopped(2)), target())
    assert len(stopped["frames"]) == 2 and stopped["ended"] == "interrupted" and stopped["stop_signal"] == 2
    lost = track_cmd.track(ScriptedCamera(3, CameraLost("camera 0: no fresh frame within 1 s")), target())
    assert len(lost["frames"]) == 3 and lost["ended"].startswith("camera lost: camera 0")
    with pytest.raises(CameraLost):                    # nothing seen at all: the source is bad input
        track_cmd.track(ScriptedCamera(0, CameraLost("camera 0: no frame")), target())
    ended = track_cmd.track(ScriptedCamera(4, EOFError()), target(), max_frames=2)
    assert len(ended["frames"]) == 2 and ended["ended"] == "--max-frames 2"


def test_track_help_imports_no_numerical_library():
    code = ("import json, sys\nfrom vservo.cli import main\ntry:\n    main(['track', '--help'])\n"
            "except SystemExit:\n    pass\nsys.stdout.flush()\nsys.stderr.write(json.dumps(sorted(sys.modules)))\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    loaded = set(json.loads(run.stderr.splitlines()[-1]))
    assert not loaded & {"numpy", "cv2", "matplotlib", "tqdm"}, sorted(loaded & {"numpy", "cv2", "matplotlib"})


def test_a_video_file_is_tracked_frame_by_frame(capsys, tmp_path):
    path = tmp_path / "moving.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    for k in range(FRAMES):
        writer.write(scene(k))
    writer.release()
    doc = run_json(capsys, path, "--roi", ROI)
    assert [r["valid"] for r in doc["frames"]] == [k != LOST for k in range(FRAMES)]
    assert all(r["file"] is None for r in doc["frames"])
    assert np.allclose(doc["frames"][-1]["centroid_px"], target_truth(FRAMES - 1)[:2], atol=0.5)


def test_a_tag_gives_its_id_corners_and_pose(capsys, tmp_path):
    from vservo.vision.markers import render_tag
    tag = render_tag("apriltag", "36h11", 3, 80)          # the black square 80 px, a white quiet zone around
    q = (tag.shape[0] - 80) // 2
    x0s = (40, 44, None, 48)                               # the black square's left column; None: no tag
    for k, x0 in enumerate(x0s):
        image = np.full((160, 200), 255, np.uint8)
        if x0 is not None:
            image[40 - q:40 - q + tag.shape[0], x0 - q:x0 - q + tag.shape[1]] = tag
        cv2.imwrite(str(tmp_path / f"tag{k}.png"), image)
    csv_path = tmp_path / "tag.csv"
    doc = run_json(capsys, tmp_path, "--target", "apriltag:36h11", "--intrinsics", "200,200,99.5,79.5",
                   "--tag-size", 0.05, "--csv", csv_path)
    rows = doc["frames"]
    assert [r["valid"] for r in rows] == [True, True, False, True] and "not in view" in rows[2]["reason"]
    z = 200 * 0.05 / 80                                    # f·size/side: 0.125 m
    for r, x0 in zip(rows, x0s):
        if x0 is None:
            assert r["T_camera_tag"] is None and r["corners_px"] is None and r["tag_id"] is None
            continue
        assert r["tag_id"] == 3 and len(r["corners_px"]) == 4
        u = x0 + 39.5                                      # the square spans pixels x0 … x0 + 79
        assert np.allclose(np.mean(r["corners_px"], axis=0), (u, 79.5), atol=0.3)
        T = np.array(r["T_camera_tag"])
        assert T[2, 3] == pytest.approx(z, rel=0.01) and T[0, 3] == pytest.approx((u - 99.5) * z / 200, abs=5e-4)
    with open(csv_path, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert float(table[0]["t_z"]) == pytest.approx(z, rel=0.01) and table[0]["tag_id"] == "3"
    assert table[2]["t_z"] == "" and table[0]["u4"] != ""


@pytest.mark.parametrize("end, status, said", [(Stopped(2), 130, "ended: interrupted"),
                                               (CameraLost("camera 0: no fresh frame within 1 s"), 1,
                                                "ended: camera lost: camera 0: no fresh frame")])
def test_a_live_stream_cut_short_keeps_its_outputs_and_says_why(capsys, tmp_path, monkeypatch, end, status, said):
    monkeypatch.setattr(track_cmd, "_open_source", lambda source, intrinsics, limits: ScriptedCamera(3, end))
    out = tmp_path / "live.csv"
    assert main(["track", "0", "--roi", ROI, "--csv", str(out)]) == status
    assert said in capsys.readouterr().out
    with open(out, newline="") as fh:
        assert len(list(csv.reader(fh))) == 1 + 3            # complete: the three frames seen
