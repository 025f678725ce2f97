"""vservo-sequence/1: round trip, strict validation (file and field named), video frames."""
import json

import cv2
import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from vservo.loop.sequence import SequenceWriter, load_png, read_sequence
from vservo.vision.features import Features
from vservo.vision.synthetic import facing_pose, render_target

INTR = CameraIntrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=80, height=60)


def frame(x=0.0, colour=False):
    img = render_target(INTR, facing_pose(0.2, x=x), size=(0.06, 0.04))
    return cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if colour else img


def frames_written():
    rng = np.random.default_rng(0)
    out = []
    for i in range(3):
        img = frame(0.01 * i, colour=True)
        img[0, :5] = rng.integers(0, 255, (5, 3))  # channels differ: RGB order must survive the round trip
        out.append(img)
    return out


@pytest.fixture
def seq_dir(tmp_path):
    d = tmp_path / "seq"
    with SequenceWriter(d, INTR, 0.2, desired_image=frame(), meta={"note": "test"}) as w:
        for i, img in enumerate(frames_written()):
            w.add(img, 0.1 * i, q=np.full(7, 0.1 * i), valid=True)
    return d


def index(d):
    return json.loads((d / "sequence.json").read_text())


def doc_t(d):
    return [f["t"] for f in index(d)["frames"]]


def rewrite(d, doc):
    (d / "sequence.json").write_text(json.dumps(doc))


def test_round_trip(seq_dir):
    seq = read_sequence(seq_dir)
    assert len(seq) == 3 and seq.has_q and seq.intrinsics == INTR and seq.depth == 0.2
    assert seq.meta == {"note": "test"} and seq.frame_info[1].extra == {"valid": True}
    np.testing.assert_array_equal(seq.desired_image(), frame())
    for i, (img, q, expected) in enumerate(zip(seq.frames(), seq.joints(), frames_written())):
        np.testing.assert_array_equal(img, expected)
        assert q.tolist() == [0.1 * i] * 7
    assert doc_t(seq_dir) == [0.0, 0.1, 0.2] == [f.t for f in seq.frame_info]


def test_desired_features_instead_of_an_image(tmp_path):
    f = Features.from_values(0.01, -0.02, 0.05, 0.3)
    with SequenceWriter(tmp_path, INTR, 0.2, desired_features=f) as w:
        w.add(frame(), 0.0)
    seq = read_sequence(tmp_path)
    assert seq.desired_image() is None and seq.desired_features.vector.tolist() == f.vector.tolist()
    assert not seq.has_q


def test_missing_frame_names_the_file_and_field(seq_dir):
    (seq_dir / "frame_0001.png").unlink()
    with pytest.raises(ValueError, match=r"frames\[1\]\.file.*frame_0001\.png is missing"):
        read_sequence(seq_dir)


def test_corrupt_png(seq_dir):
    (seq_dir / "frame_0002.png").write_bytes(b"not a png at all, just some bytes")
    with pytest.raises(ValueError, match=r"frame_0002\.png: not a PNG.*frames\[2\]\.file"):
        read_sequence(seq_dir)


def test_png_with_a_good_header_and_a_corrupt_body_fails_when_loaded(seq_dir):
    path = seq_dir / "frame_0000.png"
    data = path.read_bytes()
    path.write_bytes(data[:40] + bytes(len(data) - 40))
    seq = read_sequence(seq_dir)  # the header is fine
    with pytest.raises(ValueError, match=r"frame_0000\.png: corrupt"):
        list(seq.frames())


@pytest.mark.parametrize("field, change, message", [
    ("format", lambda d: d.pop("format"), "'format' is missing"),
    ("format", lambda d: d.update(format="vservo-sequence/2"), "'format' must be 'vservo-sequence/1'"),
    ("depth", lambda d: d.update(depth=-0.1), "'depth' must be > 0"),
    ("depth", lambda d: d.update(depth="far"), "'depth' must be a finite number"),
    ("intrinsics", lambda d: d["intrinsics"].pop("fx"), "'intrinsics'.*missing field.*fx"),
    ("desired", lambda d: d.update(desired={}), "'desired' must be an object with 'image' or 'features'"),
    ("desired", lambda d: d.update(desired={"features": {"xg": 0, "yg": 0, "a": 0.1}}),
     r"'desired\.features\.alpha' is missing"),
    ("frames", lambda d: d.update(frames=[]), "'frames' must be a non-empty list"),
    ("t", lambda d: d["frames"][1].pop("t"), r"'frames\[1\]\.t' is missing"),
    ("q", lambda d: d["frames"][2].update(q=[0.0] * 6), r"'frames\[2\]\.q' must be a list of 7"),
    ("q", lambda d: d["frames"][0]["q"].__setitem__(3, None), r"'frames\[0\]\.q\[3\]' must be a finite number"),

    ("v_c", lambda d: d["frames"][1].update(v_c="abc"), r"'frames\[1\]\.v_c' must be a list of 6 numbers, got 'abc'"),
    ("v_c", lambda d: d["frames"][1].update(v_c=[0, 0, 0, 0, 0, "x"]), r"'frames\[1\]\.v_c\[5\]' must be a finite"),
    ("dq", lambda d: d["frames"][0].update(dq=[0.0] * 6), r"'frames\[0\]\.dq' must be null or a list of 7"),
    ("dq", lambda d: d["frames"][0].update(dq=[0.0] * 7) or d["frames"][0].pop("q"),
     r"'frames\[0\]\.dq' is recorded without frames\[0\]\.q"),
    ("valid", lambda d: d["frames"][2].update(valid="yes"), r"'frames\[2\]\.valid' must be true or false"),
])
def test_bad_fields_are_named(seq_dir, field, change, message):
    doc = index(seq_dir)
    change(doc)
    rewrite(seq_dir, doc)
    with pytest.raises(ValueError, match=message) as exc:
        read_sequence(seq_dir)
    assert "sequence.json" in str(exc.value)


def test_recorded_commands_that_are_fine_pass(seq_dir):
    doc = index(seq_dir)
    doc["frames"][0].update(v_c=[0.1] * 6, dq=None)
    doc["frames"][1].update(v_c=[0] * 6, dq=[0.0] * 7)
    rewrite(seq_dir, doc)
    infos = read_sequence(seq_dir).frame_info
    assert infos[0].extra == {"valid": True, "v_c": [0.1] * 6, "dq": None} and infos[1].extra["dq"] == [0.0] * 7


def test_q_and_dq_hold_the_recorded_arms_joints(seq_dir):
    """A sequence recorded on the xArm 6 (servo.robot) holds 6 angles per q and dq; 7 are refused, naming 6."""
    doc = index(seq_dir)
    doc["servo"] = {"robot": "xarm6", "resolver": "pinv"}
    for fr in doc["frames"]:
        fr.update(q=[0.1] * 6, dq=[0.0] * 6)
    rewrite(seq_dir, doc)
    seq = read_sequence(seq_dir)
    assert seq.meta["servo"]["robot"] == "xarm6" and [f.q.shape for f in seq.frame_info] == [(6,)] * 3
    doc["frames"][1]["dq"] = [0.0] * 7
    rewrite(seq_dir, doc)
    with pytest.raises(ValueError, match=r"'frames\[1\]\.dq' must be null or a list of 6"):
        read_sequence(seq_dir)


def test_a_frame_that_is_a_folder_is_named_as_one(seq_dir):
    (seq_dir / "frame_0001.png").unlink()
    (seq_dir / "frame_0001.png").mkdir()
    with pytest.raises(ValueError, match=r"frames\[1\]\.file.*frame_0001\.png is a folder, not a PNG file"):
        read_sequence(seq_dir)
    with pytest.raises(ValueError, match=r"frame_0001\.png: frame file is a folder, not a PNG file"):
        load_png(seq_dir / "frame_0001.png")


def test_intrinsics_not_matching_the_frames(seq_dir):
    doc = index(seq_dir)
    doc["intrinsics"]["width"] = 640
    rewrite(seq_dir, doc)
    with pytest.raises(ValueError, match=r"desired\.png: frame is 80×60 but field 'intrinsics' gives .*640×60"):
        read_sequence(seq_dir)


def test_not_a_sequence(tmp_path):
    with pytest.raises(ValueError, match="sequence.json: missing"):
        read_sequence(tmp_path)
    (tmp_path / "sequence.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_sequence(tmp_path)


def test_load_png_missing(tmp_path):
    with pytest.raises(ValueError, match="missing"):
        load_png(tmp_path / "nope.png")
