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


def test_a_target_lost_in_every_frame_is_named(capsys, tmp_path):
    """A strong barrel lens: the start's target is in the distorted view but cut off once undistorted."""
    assert main(["servo", *QUICK, "--max-iter", "3", "--intrinsics", lens(tmp_path, -0.25, 0.08)]) == 1
    out = capsys.readouterr().out
    assert "target lost in 3 of 3 frames: target touches the image border (cut off) × 3" in out, out


def test_a_dropout_is_counted(capsys):
    assert main(["servo", *QUICK, "--features", "paper", "--scenario", "dropout"]) == 0
    out = capsys.readouterr().out
    assert "target lost in 4 of " in out and "success 1/1" in out, out


@pytest.mark.parametrize("k1, k2", [(-0.05, 0.01)])
def test_the_simulator_renders_the_stated_lens_and_the_servo_converges(capsys, tmp_path, k1, k2):
    assert main(["servo", *QUICK, "--intrinsics", lens(tmp_path, k1, k2)]) == 0
    out = capsys.readouterr().out
    assert "success 1/1" in out and "target lost" not in out, out
