"""`vservo servo`: a lost target is named in the text summary (frames, why); the simulator renders the
lens distortion an `--intrinsics` file states (the pipeline undistorts it), so a servo still converges."""
import pytest

from vservo.cli import main

QUICK = ["--kinematic", "--resolver", "pinv", "--trials", "1"]


def lens(tmp_path, k1, k2):
    path = tmp_path / f"lens_{k1}.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 320\nimage_height: 240\n"
                    "camera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
                    "   data: [250.0, 0.0, 159.5, 0.0, 250.0, 119.5, 0.0, 0.0, 1.0]\n"
                    "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
                    f"   data: [{k1}, {k2}, 0.001, -0.0008, 0.0]\n")
    return str(path)


def test_frames_lost_at_the_end_of_a_run_are_named(capsys):
    assert main(["servo", *QUICK, "--features", "paper", "--scenario", "dropout", "--max-iter", "7"]) == 1
    out = capsys.readouterr().out
    assert "target lost in 2 of 7 frames: uniform image: contrast 0 < 16 grey levels × 2" in out, out


def test_a_start_behind_a_strong_lens_is_in_the_undistorted_view_too(capsys, tmp_path):
    """A strong barrel lens: the start is drawn with the target in the distorted view and in the undistorted
    one the pipeline sees (it was once drawn in the first only: cut off in every frame, 30.8 mm)."""
    assert main(["servo", *QUICK, "--intrinsics", lens(tmp_path, -0.25, 0.08)]) == 0
    out = capsys.readouterr().out
    assert "success 1/1" in out and "target lost" not in out, out


def test_a_dropout_is_counted(capsys):
    assert main(["servo", *QUICK, "--features", "paper", "--scenario", "dropout"]) == 0
    out = capsys.readouterr().out
    assert "target lost in 4 of " in out and "success 1/1" in out, out


@pytest.mark.parametrize("k1, k2", [(-0.05, 0.01)])
def test_the_simulator_renders_the_stated_lens_and_the_servo_converges(capsys, tmp_path, k1, k2):
    assert main(["servo", *QUICK, "--intrinsics", lens(tmp_path, k1, k2)]) == 0
    out = capsys.readouterr().out
    assert "success 1/1" in out and "target lost" not in out, out
