"""The README's calibration example, followed as written in the simulator: capture a board the simulated
camera sees whole, calibrate the camera, then the mount, then servo with both files (each command line
verbatim, through vservo.cli.main)."""
import json
import shlex
from pathlib import Path

import cv2
import numpy as np

from rigmodel.calibration_files import load_hand_eye, load_intrinsics
from rigmodel.frames import DEFAULT_HAND_EYE
from rigmodel.kinematics import rotation_log
from vservo.cli import main

README = Path(__file__).resolve().parents[1] / "README.md"
#: The command lines of the README's simulator calibration example, verbatim.
COMMANDS = (
    "vservo capture --backend sim --kinematic --pattern chessboard:8x5:0.008 --sim-distortion=-0.2,0.05 --out calib",
    "vservo calibrate camera --images calib --pattern chessboard:8x5:0.008 --out camera.yaml",
    "vservo calibrate hand-eye --images calib --pattern chessboard:8x5:0.008 --intrinsics camera.yaml "
    "--out hand_eye.json --plot hand_eye.png",
    "vservo servo --kinematic --trials 2 --intrinsics camera.yaml --hand-eye hand_eye.json",
)


def test_the_readme_shows_these_command_lines():
    text = " ".join(README.read_text().replace("\\\n", " ").split())
    for line in COMMANDS:
        assert " ".join(line.split()) in text, line


def test_the_readme_calibration_runs_in_the_simulator(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    results = []
    for line in COMMANDS:
        argv = shlex.split(line)
        assert argv[0] == "vservo"
        assert main([*argv[1:], "--json"]) == 0, capsys.readouterr().err
        results.append(json.loads(capsys.readouterr().out))
    captured, camera, hand_eye, servo = results
    assert captured["views"] == captured["board_found"] == 15
    k = load_intrinsics("camera.yaml")
    assert abs(k.fx / 250.0 - 1) < 0.01 and np.hypot(k.cx - 159.5, k.cy - 119.5) < 1.5
    assert abs(k.dist[0] + 0.2) < 0.03 and not camera["unidentified"]
    dX = np.linalg.inv(DEFAULT_HAND_EYE) @ load_hand_eye("hand_eye.json")   # the sim's mount is the built-in one
    assert np.linalg.norm(dX[:3, 3]) < 1e-3 and np.degrees(np.linalg.norm(rotation_log(dX[:3, :3]))) < 0.35
    assert hand_eye["consistency"]["rms_mm"] < 1.0 and cv2.imread("hand_eye.png") is not None
    assert servo["success"] == 2, servo
