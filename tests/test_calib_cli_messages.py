"""One clear line (exit 2) for calibration files that are empty names, folders, missing or nonsense, through
vservo.cli.main; capture's options spelled as the rest of the CLI spells them (--settle-time, --dark/--light,
--max-speed)."""
import pytest
import yaml

from vservo.cli import build_parser, main

ROS = {"image_width": 320, "image_height": 240, "distortion_model": "plumb_bob",
       "camera_matrix": {"rows": 3, "cols": 3, "data": [250.0, 0.0, 159.5, 0.0, 250.0, 119.5, 0.0, 0.0, 1.0]},
       "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.0] * 5}}


def one_line_error(argv, capsys) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    return err


@pytest.mark.parametrize("option, value, message", [
    ("--intrinsics", "", "intrinsics file '': an empty file name"),
    ("--intrinsics", "{tmp}", "intrinsics file '{tmp}': a folder, not a file"),
    ("--hand-eye", "{tmp}/nope.json", "hand-eye file '{tmp}/nope.json': no such file"),
    ("--hand-eye", "{tmp}", "hand-eye file '{tmp}': a folder, not a file"),
    ("--hand-eye", "", "hand-eye file '': an empty file name"),
])
def test_servo_names_the_file_and_the_problem(option, value, message, tmp_path, capsys):
    value, message = (s.replace("{tmp}", str(tmp_path)) for s in (value, message))
    err = one_line_error(["servo", "--kinematic", "--max-iter", "1", f"{option}={value}"], capsys)
    assert message in err and "Errno" not in err, err


@pytest.mark.parametrize("argv", [
    ["capture", "--kinematic", "--desired", "{tmp}/d.png", "--hand-eye", "{tmp}"],
    ["calibrate", "hand-eye", "--images", "{tmp}", "--pattern", "chessboard:8x5:0.008", "--intrinsics", "{tmp}"],
])
def test_capture_and_calibrate_name_a_folder(argv, tmp_path, capsys):
    err = one_line_error([a.replace("{tmp}", str(tmp_path)) for a in argv], capsys)
    assert f"'{tmp_path}': a folder, not a file" in err


@pytest.mark.parametrize("index, value, field", [(0, 1e308, "camera_matrix"), (None, 1e30, "distortion_coefficients")])
def test_nonsense_intrinsics_file_is_refused_naming_file_and_field(index, value, field, tmp_path, capsys):
    doc = yaml.safe_load(yaml.safe_dump(ROS))
    if index is None:
        doc["distortion_coefficients"]["data"][0] = value
    else:
        doc["camera_matrix"]["data"][index] = value
    path = tmp_path / "camera.yaml"
    path.write_text(yaml.safe_dump(doc))
    err = one_line_error(["servo", "--kinematic", "--max-iter", "1", "--intrinsics", str(path)], capsys)
    assert f"{path}: field '{field}'" in err, err


def test_nonsense_inline_intrinsics_are_refused(capsys):
    err = one_line_error(["servo", "--kinematic", "--max-iter", "1", "--intrinsics", "1e308,250,159.5,119.5"], capsys)
    assert "intrinsics '1e308,250,159.5,119.5'" in err and "field of view" in err, err


def test_capture_speaks_the_cli_vocabulary(tmp_path):
    parser = build_parser()
    args = parser.parse_args(["capture", "--desired", str(tmp_path / "d.png"), "--light", "--settle-time", "0.2"])
    assert (args.polarity, args.settle_time, args.max_speed) == ("light", 0.2, 0.3)
    assert parser.parse_args(["capture", "--desired", str(tmp_path / "d.png"), "--max-speed", "0.5"]).max_speed == 0.5
    assert parser.parse_args(["capture", "--desired", str(tmp_path / "d.png")]).polarity == "dark"
    for old in (["--polarity", "light"], ["--speed", "0.5"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["capture", "--desired", str(tmp_path / "d.png"), *old])
    help_text = next(a for a in parser._subparsers._group_actions[0].choices["capture"]._actions
                     if a.dest == "max_speed").help
    assert "default 0.3" in help_text


def test_calibrate_refuses_an_empty_images_name(capsys):
    """`--images ''` would read the current folder (Path('') is '.'): refused by name."""
    err = one_line_error(["calibrate", "camera", "--images", "", "--pattern", "chessboard:8x5:0.008"], capsys)
    assert "--images '': an empty folder name" in err
