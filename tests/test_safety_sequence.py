"""Sequences are read defensively: files stay inside the folder, sizes are bounded, settings checked by meaning."""
import json
import math
import os

import cv2
import numpy as np
import pytest
from test_safe_io import png_header

from rigmodel.camera import Camera, CameraIntrinsics
from vservo.loop import sequence
from vservo.loop.sequence import SequenceCamera, SequenceEnded, SequenceWriter, read_sequence, validate_servo_settings
from vservo.vision.features import extract_features
from vservo.vision.synthetic import facing_pose, render_target

INTR = CameraIntrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=80, height=60)


def frame(x=0.0):
    return render_target(INTR, facing_pose(0.2, x=x), size=(0.06, 0.04))


@pytest.fixture
def seq_dir(tmp_path):
    d = tmp_path / "seq"
    with SequenceWriter(d, INTR, 0.2, desired_image=frame(), meta={"servo": {"resolver": "pinv", "gain": 2}}) as w:
        for i in range(3):
            w.add(frame(0.01 * i), 0.1 * i, q=np.full(7, 0.1 * i))
    return d


def edit(d, change):
    doc = json.loads((d / "sequence.json").read_text())
    change(doc)
    (d / "sequence.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("name", ["../outside.png", "../missing.png", "/etc/hostname", "sub/../../outside.png",
                                  "link_out.png", "dangling_out.png"])
def test_frames_outside_the_folder_are_refused_alike(seq_dir, name):
    (seq_dir.parent / "outside.png").write_bytes((seq_dir / "frame_0000.png").read_bytes())
    os.symlink(seq_dir.parent / "outside.png", seq_dir / "link_out.png")
    os.symlink(seq_dir.parent / "missing.png", seq_dir / "dangling_out.png")
    edit(seq_dir, lambda d: d["frames"][1].update(file=name))
    with pytest.raises(ValueError) as exc:
        read_sequence(seq_dir)
    message = str(exc.value)
    assert f"field 'frames[1].file' = {name!r} does not name a file inside {seq_dir}" in message
    assert "missing" not in message.replace("missing.png", "") and "exist" not in message


def set_critic(d, name):
    edit(d, lambda doc: doc.update(servo={"resolver": "critic", "critic": name}))


@pytest.fixture
def outside_critic(tmp_path):
    """A real critic file outside the sequence folder."""
    from vservo.paths import CRITIC_DIR
    path = tmp_path / "outside_critic.npz"
    path.write_bytes((CRITIC_DIR / "pose_critic_q10.npz").read_bytes())
    return path


@pytest.mark.parametrize("name", ["../../../../etc/passwd", "/etc/passwd", "OUTSIDE", "../outside_critic.npz",
                                  "sub/../../outside_critic.npz", "link_out.npz", "dangling_out.npz"])
def test_a_recorded_critic_outside_the_folder_is_refused(seq_dir, outside_critic, name):
    os.symlink(outside_critic, seq_dir / "link_out.npz")
    os.symlink(seq_dir.parent / "missing.npz", seq_dir / "dangling_out.npz")
    name = str(outside_critic) if name == "OUTSIDE" else name
    set_critic(seq_dir, name)
    with pytest.raises(ValueError) as exc:
        read_sequence(seq_dir)
    assert f"field 'servo.critic' = {name!r} does not name a file inside {seq_dir}" in str(exc.value)


def test_a_recorded_critic_is_a_file_of_the_folder_or_a_shipped_one(seq_dir, outside_critic):
    from vservo.paths import CRITIC_DIR
    (seq_dir / "critics").mkdir()
    (seq_dir / "critics" / "mine.npz").write_bytes(outside_critic.read_bytes())
    for name, found in (("pose_critic_q10.npz", CRITIC_DIR / "pose_critic_q10.npz"),
                        ("critics/mine.npz", seq_dir / "critics" / "mine.npz"), (None, None)):
        set_critic(seq_dir, name)
        seq = read_sequence(seq_dir)
        assert (seq.critic and seq.critic.resolve()) == (found and found.resolve())
        assert seq.meta["servo"]["critic"] == name
    for name, words in (("nosuch.npz", "names no file in"), ("critics", "is a folder, not a critic file"),
                        ("critics/none.npz", "is missing, not a critic file")):
        set_critic(seq_dir, name)
        with pytest.raises(ValueError, match=f"field 'servo.critic' = {name!r}.*{words}"):
            read_sequence(seq_dir)


def test_the_writer_records_a_shipped_critic_by_name_and_copies_any_other(tmp_path, outside_critic):
    from vservo.paths import CRITIC_DIR
    for critic, name in ((CRITIC_DIR / "pose_critic.npz", "pose_critic.npz"),
                         (outside_critic, sequence.RECORDED_CRITIC)):
        d = tmp_path / name
        with SequenceWriter(d, INTR, 0.2, desired_image=frame(), meta={"servo": {"critic": str(critic)}}) as w:
            w.add(frame(), 0.0)
        seq = read_sequence(d)
        assert seq.meta["servo"]["critic"] == name and seq.critic.read_bytes() == critic.read_bytes()
    assert (tmp_path / sequence.RECORDED_CRITIC / sequence.RECORDED_CRITIC).is_file()
    assert not (tmp_path / "pose_critic.npz" / sequence.RECORDED_CRITIC).exists()


def test_the_desired_image_is_confined_too(seq_dir):
    edit(seq_dir, lambda d: d.update(desired={"image": "../../x.png"}))
    with pytest.raises(ValueError, match=r"field 'desired\.image' = '\.\./\.\./x\.png' does not name a file inside"):
        read_sequence(seq_dir)


def test_image_bombs_are_refused_from_their_headers(seq_dir):
    (seq_dir / "frame_0001.png").write_bytes(png_header(30_000, 30_000, bytes(1000)))
    with pytest.raises(ValueError, match=r"frame_0001\.png: image is 30000×30000 px, beyond the limit.*"
                                         r"listed in .*'frames\[1\]\.file'"):
        read_sequence(seq_dir)
    (seq_dir / "frame_0001.png").write_bytes((seq_dir / "frame_0000.png").read_bytes())
    with open(seq_dir / "frame_0002.png", "r+b") as fh:
        fh.truncate(2 * 1024 ** 3)
    with pytest.raises(ValueError, match=r"frame_0002\.png: image file is 2,147,483,648 bytes, more than a 80×60 "
                                         r"PNG image can need.*'frames\[2\]\.file'"):
        read_sequence(seq_dir)


def test_the_index_is_bounded(seq_dir, monkeypatch):
    (seq_dir / "sequence.json").write_text("[" * 50_000 + "]" * 50_000)
    with pytest.raises(ValueError, match=r"sequence\.json: JSON nested deeper than 16 levels"):
        read_sequence(seq_dir)
    (seq_dir / "sequence.json").write_text(json.dumps({"format": "vservo-sequence/1", "pad": " " * 1000}))
    monkeypatch.setattr(sequence, "MAX_INDEX_BYTES", 500)
    with pytest.raises(ValueError, match=r"sequence\.json: sequence index is 1,\d{3} bytes, more than the 500 allowed"):
        read_sequence(seq_dir)


def test_the_frame_count_is_bounded(seq_dir, monkeypatch):
    monkeypatch.setattr(sequence, "MAX_FRAMES", 2)
    with pytest.raises(ValueError, match=r"'frames' lists 3 frames, more than the 2 allowed"):
        read_sequence(seq_dir)


def test_intrinsics_beyond_the_image_limits_are_refused(seq_dir):
    edit(seq_dir, lambda d: d["intrinsics"].update(width=100_000, height=100_000))
    with pytest.raises(ValueError, match=r"'intrinsics'.*100000×100000 px, beyond the limit"):
        read_sequence(seq_dir)


@pytest.mark.parametrize("settings, words", [
    ({"gain": "fast"}, "field 'servo'.gain must be a number or 4 numbers in (0, 1000], got 'fast'"),
    ({"gain": [1, 2, 3]}, "gain must be a number or 4 numbers"),
    ({"gain": -1}, "gain must be"),
    ({"gain": True}, "gain must be"),
    ({"dt": 0}, "dt must be a number in (0.001, 10], got 0"),
    ({"dt": float("nan")}, "dt must be a number in (0.001, 10], got nan"),
    ({"max_linear": 1e308}, "max_linear must be a number in (0, 10]"),
    ({"polarity": "blue"}, "polarity must be one of dark, light, got 'blue'"),
    ({"resolver": ["pinv"]}, "resolver must be one of critic, pinv, dls, lqr"),
    ({"task": None}, "task must be one of pose, position"),
    ({"critic": 3}, "critic must be null or a file name, got 3"),
    ({"hand_eye": [[1, 0, 0]]}, "hand_eye must be a 4×4 list of numbers"),
    ({"hand_eye": np.diag([2.0, 2.0, 2.0, 1.0]).tolist()}, "hand_eye rotation: not orthonormal"),
    ({"turbo": 1}, "unknown field(s) turbo"),
])
def test_servo_settings_are_checked_by_meaning(seq_dir, settings, words):
    edit(seq_dir, lambda d: d.update(servo=settings))
    with pytest.raises(ValueError) as exc:
        read_sequence(seq_dir)
    assert "sequence.json: field 'servo'" in str(exc.value) and words in str(exc.value)


def test_servo_settings_that_are_fine_pass_normalised(seq_dir):
    ok = {"gain": 2, "dt": 0.05, "polarity": "light", "resolver": "dls", "critic": None, "task": "position",
          "hand_eye": np.eye(4).tolist(), "max_angular": math.pi / 4, "interaction": "mean"}
    assert validate_servo_settings(ok) == {**ok, "gain": 2.0}
    assert read_sequence(seq_dir).meta["servo"] == {"resolver": "pinv", "gain": 2.0}
    with pytest.raises(ValueError, match="settings must be an object, got list"):
        validate_servo_settings([1], "settings")


def test_sequence_camera_plays_the_frames_in_order_then_ends(seq_dir):
    seq = read_sequence(seq_dir)
    cam = SequenceCamera(seq)
    assert isinstance(cam, Camera) and cam.intrinsics == INTR
    frames = [cam.grab() for _ in range(3)]
    assert [f.index for f in frames] == [0, 1, 2] and [f.timestamp for f in frames] == [0.0, 0.1, 0.2]
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(f.image, frame(0.01 * i))
    with pytest.raises(SequenceEnded, match="all 3 frames replayed"):
        cam.grab()
    assert issubclass(SequenceEnded, EOFError)


def test_colour_is_bgr_end_to_end(tmp_path):
    """A red target on a blue background (BGR): light in grey only if the channels are read as BGR.
    Replay takes s* and the frames through the same reader, so the frame equal to the desired view has e = 0."""
    from vservo.commands.replay import replay
    grey = frame()
    bgr = np.zeros(grey.shape + (3,), np.uint8)
    bgr[grey > 128] = (255, 0, 0)    # background blue
    bgr[grey <= 128] = (0, 0, 255)   # target red: grey 76 > blue's 29
    assert extract_features(bgr, INTR, polarity="light").valid
    cv2.imwrite(str(tmp_path / "probe.png"), bgr)
    np.testing.assert_array_equal(sequence.load_png(tmp_path / "probe.png"), bgr)
    d = tmp_path / "seq"
    meta = {"servo": {"polarity": "light", "resolver": "pinv"}}
    with SequenceWriter(d, INTR, 0.2, desired_image=bgr, meta=meta) as w:
        w.add(bgr, 0.0)
        w.add(np.ascontiguousarray(np.roll(bgr, 3, axis=1)), 0.1)
    result, _ = replay(d)
    assert result["valid"] == 2
    assert result["rows"][0]["error"] == [0.0, 0.0, 0.0, 0.0] and result["rows"][1]["error"][0] > 0
