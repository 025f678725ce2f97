"""`vservo replay` outputs (issue 17): the whole feature set in the CSV and the figure (item 23), clear
messages for a bad SOURCE or output path before any work (item 16), strict JSON and a text summary
without NaN that says which frames have no error (item 11), a light module (no numpy at import)."""
import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from rigmodel.camera import CameraIntrinsics
from vservo.cli import main
from vservo.vision.synthetic import facing_pose, render_target

INTR = CameraIntrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=80, height=60)
MOMENTS = ["x_n", "y_n", "a_n", "s_x", "s_y", "alpha"]


def image(x: float = 0.0):
    return render_target(INTR, facing_pose(0.2, x=x), size=(0.06, 0.04))


@pytest.fixture
def sequence(tmp_path):
    """Four frames without q (moments set): the target off centre, lost, nearer, lost again at the end."""
    from vservo.loop.sequence import SequenceWriter
    blank = np.full_like(image(), 255)
    with SequenceWriter(tmp_path / "seq", INTR, 0.2, desired_image=image(),
                        meta={"servo": {"resolver": "pinv", "features": "moments"}, "trial": 2}) as w:
        for t, frame in enumerate((image(0.01), blank, image(0.005), blank)):
            w.add(frame, 0.1 * t)
    return tmp_path / "seq"


def status(argv) -> int:
    """The exit status of `vservo ARGV` (argparse's usage errors exit by SystemExit)."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def strict(text: str):
    def refuse(token):
        raise AssertionError(f"non-strict JSON token {token}")
    return json.loads(text, parse_constant=refuse)


def test_csv_has_one_named_error_column_per_feature_of_the_set(capsys, sequence, tmp_path):
    """Before: 4 error columns (e_xg, e_yg, e_a, e_alpha) for the 6-feature set."""
    out = tmp_path / "r.csv"
    assert main(["replay", str(sequence), "--csv", str(out), "--json"]) == 0
    r = strict(capsys.readouterr().out)
    assert r["feature_set"] == "moments" and r["feature_names"] == MOMENTS
    rows = list(csv.DictReader(out.open()))
    header = list(rows[0])
    assert [c for c in header if c.startswith("e_")] == [f"e_{n}" for n in MOMENTS]
    for row, doc in zip(rows, r["rows"]):
        if doc["valid"]:
            assert [float(row[f"e_{n}"]) for n in MOMENTS] == doc["feature_error"]   # the same numbers
        else:
            assert all(row[f"e_{n}"] == "" for n in MOMENTS) and doc["feature_error"] == [None] * 6


def test_replay_figure_shows_every_feature_and_all_six_velocities(sequence):
    """Before: x_g, y_g, α and v_x, v_y, v_z, ω_z only (no area, no ω_x, ω_y), px and ° on one axis."""
    from vservo.commands.replay import replay, replay_figure
    from vservo.outputs.plots import plt
    result, _ = replay(sequence)
    fig, axes = replay_figure(result["rows"], result["feature_names"])
    try:
        lines = [[line.get_label() for line in ax.get_lines()] for ax in axes]
        assert lines == [["x_n", "y_n", "a_n"], ["s_x", "s_y"], ["alpha"], ["v_x", "v_y", "v_z"],
                         ["ω_x", "ω_y", "ω_z"]]
        assert [ax.get_ylabel() for ax in axes[-2:]] == ["m/s", "°/s"]
        wz = axes[-1].get_lines()[2].get_ydata()
        np.testing.assert_allclose(wz, [math.degrees(r["v_c"][5]) for r in result["rows"]])
        assert np.isnan(axes[2].get_lines()[0].get_ydata()[1])           # a lost frame is a gap
    finally:
        plt.close(fig)


def test_replay_plot_and_video_are_written(capsys, sequence, tmp_path):
    import cv2
    fig, video = tmp_path / "r.png", tmp_path / "r.avi"
    assert main(["replay", str(sequence), "--plot", str(fig), "--video", str(video)]) == 0
    capsys.readouterr()
    assert fig.stat().st_size > 10_000
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    cap.release()


def test_the_replayed_video_numbers_the_recorded_trial(sequence, tmp_path, monkeypatch):
    """A sequence recorded as trial 2 (0-based, as `servo --record` writes it) is shown as trial 3."""
    import vservo.outputs.annotate as annotate
    from vservo.commands.replay import replay
    drawn = []
    real = annotate.cv2.putText
    monkeypatch.setattr(annotate.cv2, "putText", lambda img, text, *a, **k: (drawn.append(text), real(img, text, *a, **k))[1])
    replay(sequence, str(tmp_path / "v.avi"))
    firsts = [t.split("  ")[:2] for t in drawn if "iter" in t]
    assert firsts == [["trial 3", f"iter {i}"] for i in range(4)]


def test_text_summary_leaves_lost_frames_out_and_says_so(capsys, sequence):
    """Item 11: never `nan`; the lost frames are counted, named and said to have no error; the last frame
    lost, so the last one with the target gives the error."""
    assert main(["replay", str(sequence)]) == 0
    text = capsys.readouterr().out
    assert "nan" not in text.lower() and "inf" not in text.lower()
    assert "lost: 2 frames (frame_0001.png, frame_0003.png): the target was not seen, so they have no error" in text
    assert "last frame frame_0003.png: target lost" in text and "no error" in text
    assert "last frame with the target frame_0002.png: e = [x_n " in text and "alpha " in text
    assert "feature set moments: x_n, y_n, a_n, s_x, s_y, alpha" in text


def test_json_is_strict_with_lost_frames(capsys, sequence):
    assert main(["replay", str(sequence), "--json"]) == 0
    out = capsys.readouterr().out
    assert "NaN" not in out and "Infinity" not in out
    r = strict(out)
    assert r["lost"] == ["frame_0001.png", "frame_0003.png"] and r["rows"][1]["xg"] is None


@pytest.mark.parametrize("source, words", [
    ("/nonexistent", ["SOURCE /nonexistent: no such file or folder"]),
    ("", ["SOURCE '' is empty", "sequence folder"]),
    ("no/such/dir/run.mp4", ["SOURCE no/such/dir/run.mp4: folder no does not exist"]),
])
def test_a_bad_source_is_named(capsys, source, words):
    """Before: `/nonexistent` said it "needs --desired"; '' replayed the current folder."""
    assert main(["replay", source]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert "--desired" not in err and len(err.strip().splitlines()) == 1


def test_a_video_without_desired_still_says_so(capsys, tmp_path):
    video = tmp_path / "v.avi"
    video.write_bytes(b"not really a video")
    assert main(["replay", str(video)]) == 2
    assert "needs --desired" in capsys.readouterr().err


@pytest.mark.parametrize("flag, path, words", [
    ("--csv", "/dev/full", ["/dev/full", "not a regular file"]),
    ("--csv", "{tmp}", ["is a folder"]),
    ("--csv", "{tmp}/r.txt", ["must end in .csv"]),
    ("--csv", "{tmp}/missing/r.csv", ["folder", "missing", "does not exist"]),
    ("--plot", "/dev/full", ["/dev/full", "not a regular file"]),
    ("--plot", "{tmp}/p.xyz", ["p.xyz", "must end in"]),
    ("--plot", "{tmp}", ["is a folder"]),
    ("--video", "{tmp}/v.gif", ["v.gif", "must end in"]),
])
def test_output_paths_are_checked_before_any_work(capsys, monkeypatch, sequence, tmp_path, flag, path, words):
    import vservo.commands.replay as replay_command
    monkeypatch.setattr(replay_command, "replay", lambda *a, **k: pytest.fail("replayed despite a bad output"))
    path = path.format(tmp=tmp_path)
    assert status(["replay", str(sequence), flag, path]) == 2
    err = capsys.readouterr().err
    assert flag in err and all(w in err for w in words), err


def test_an_existing_output_needs_force(capsys, sequence, tmp_path):
    for flag, name in (("--csv", "r.csv"), ("--plot", "r.png")):
        (tmp_path / name).write_text("keep")
        assert status(["replay", str(sequence), flag, str(tmp_path / name)]) == 2
        assert "--force" in capsys.readouterr().err and (tmp_path / name).read_text() == "keep"
        assert main(["replay", str(sequence), flag, str(tmp_path / name), "--force"]) == 0
        capsys.readouterr()
        assert (tmp_path / name).read_bytes() != b"keep"


def test_a_csv_that_cannot_be_written_names_its_path():
    from vservo.commands.replay import write_csv
    with pytest.raises(OSError, match=r"--csv /dev/full: could not write \(No space left on device\)"):
        write_csv("/dev/full", [{"file": "f", "valid": False, "reason": "lost", "xg": None, "yg": None, "a": None,
                                 "alpha": None, "feature_error": None, "v_c": [0.0] * 6}] * 2000, MOMENTS, 7)


@pytest.mark.parametrize("code", ["import vservo.commands.replay",
                                  "from vservo.cli import main\ntry:\n    main(['replay', '--help'])\n"
                                  "except SystemExit:\n    pass"])
def test_the_command_module_is_light(code):
    """numpy, cv2 and matplotlib are imported when the command runs, not with its module or for --help."""
    code += "\nimport sys\nprint('MODULES', ' '.join(sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    loaded = set(out.split("MODULES", 1)[1].split())
    assert not loaded & {"numpy", "cv2", "matplotlib"}
