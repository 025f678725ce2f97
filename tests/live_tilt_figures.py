"""Measured figures of the live-camera servo from tilted starts (not a test: prints them).

    python tests/live_tilt_figures.py [--runs 3] [--tilt 15]

Per run and tilt axis (±x, ±y of the image): an emulated PowerCube chain on `udp_multicast` starts
at the desired pose tilted by `--tilt` degrees (shifted so the target stays in view); an MJPEG
stream (`mjpeg_server.MJPEGServer`, JPEG quality 100) renders the anti-aliased scene at the chain's
joint angles; `vservo servo --camera URL` (the 6-DOF moment set, the shipped pose critic) servos it
from a desired image taken through the same JPEG encoding; the camera pose reached is judged by
the simulator's ground truth.  `test_live_servo.test_live_camera_servos_a_start_tilted_15_degrees_away`
is one of these runs.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import random
import socket
import tempfile
from pathlib import Path

import cv2
import numpy as np
from mjpeg_server import MJPEGServer

from hal.powercube.emulator import start_emulated_chain
from hal.sim import SimCamera, SimScene
from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials
from rigmodel.kinematics import rotation_exp
from vservo.cli import main

#: Tilt axis (image frame) and the start's shift (m, camera frame) that keeps the target in view.
STARTS = (((1, 0, 0), (0, 0.02, 0)), ((-1, 0, 0), (0, -0.02, 0)), ((0, 1, 0), (-0.02, 0, 0)),
          ((0, -1, 0), (0.02, 0, 0)))
JPEG_QUALITY = 100


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def write_desired(trials, path: Path) -> Path:
    """s* as the stream shows it (JPEG-encoded), as `vservo capture --desired` takes it on a rig."""
    jpeg = cv2.imencode(".jpg", trials.desired_image().image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]
    cv2.imwrite(str(path), cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED))
    return path


def one_run(scene, trials, desired: Path, axis, shift, tilt_deg: float) -> dict:
    start = trials.desired_pose.copy()
    start[:3, :3] = start[:3, :3] @ rotation_exp(np.radians(tilt_deg) * np.array(axis, float))
    start[:3, 3] += start[:3, :3] @ np.array(shift)
    q0 = scene.configuration_for_camera_pose(start)
    start_tilt = trials.outcome(q0)["tilt_deg"]
    group, port = f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}", free_port()
    emu = start_emulated_chain("udp_multicast", group, list(range(1, 8)), q0, bus_options={"port": port})

    def render():
        scene.set_configuration(emu.positions())
        return cv2.cvtColor(scene.render(), cv2.COLOR_RGB2BGR)
    k, out = scene.intrinsics, io.StringIO()
    try:
        with MJPEGServer(render, fps=20, quality=JPEG_QUALITY) as server, contextlib.redirect_stdout(out):
            main(["servo", "--json", "--backend", "powercube", "--interface", "udp_multicast", "--channel", group,
                  "--bus-option", f"port={port}", "--yes", "--camera", server.url, "--desired", str(desired),
                  "--intrinsics", f"{k.fx},{k.fy},{k.cx},{k.cy}", "--max-iter", "80"])
        truth = trials.outcome(emu.positions())
    finally:
        emu.stop()
    r = json.loads(out.getvalue())
    return {"axis": axis, "start_tilt_deg": start_tilt, "converged": bool(r["converged"]),
            "iterations": r["per_trial"][0]["iterations"], **truth,
            "success": bool(r["converged"]) and truth["position_error_mm"] < 1.0 and truth["rotation_error_deg"] < 0.5}


def main_figures(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--tilt", type=float, default=15.0)
    args = p.parse_args(argv)
    runs = []
    with SimScene(supersample=4) as scene, tempfile.TemporaryDirectory() as tmp:
        trials = SimTrials(scene, ScenarioCamera(SimCamera(scene), SCENARIOS["clean"]))
        desired = write_desired(trials, Path(tmp) / "desired.png")
        for _ in range(args.runs):
            for axis, shift in STARTS:
                runs.append(one_run(scene, trials, desired, axis, shift, args.tilt))
                print(json.dumps(runs[-1]))
    pos = [r["position_error_mm"] for r in runs]
    rot = [r["rotation_error_deg"] for r in runs]
    print(json.dumps({"runs": len(runs), "success": sum(r["success"] for r in runs),
                      "median_position_error_mm": float(np.median(pos)), "median_rotation_error_deg": float(np.median(rot)),
                      "max_position_error_mm": max(pos), "max_rotation_error_deg": max(rot),
                      "median_iterations": float(np.median([r["iterations"] for r in runs]))}))


if __name__ == "__main__":
    main_figures()
