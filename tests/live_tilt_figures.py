"""Measured figures of the servo from tilted starts with the camera rendered at a CAN chain's joint
angles (not a test: prints them).

    python tests/live_tilt_figures.py [--camera sim|mjpeg] [--runs 3] [--tilt 15]

Per run and tilt axis (±x, ±y of the image): an emulated PowerCube chain starts at the desired pose
tilted by `--tilt` degrees (shifted so the target stays in view), and the 6-DOF moment set with the
shipped pose critic servos it, judged by the simulator's ground truth:

- `sim`: the chain on python-can's `virtual` bus; the simulated camera (`hal.sim.SimCamera`, the
  anti-aliased render) renders the chain's joint angles — the hardware-in-the-loop camera of a rig
  with a simulated view — and `vservo.loop.servo.Servo` streams the steps at dt;
- `mjpeg`: the chain on `udp_multicast`; an MJPEG stream (`mjpeg_server.MJPEGServer`, JPEG quality
  100) of the simulated camera at the chain's joint angles (rendered in its own process), and
  `vservo servo --camera URL --settle 3` servos from a desired image taken through the same JPEG
  encoding: the live-camera path end to end.

`tests/test_live_servo.py` runs one start of each.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import random
import socket
import tempfile
import uuid
from pathlib import Path

import cv2
import numpy as np
from mjpeg_server import MJPEGServer

from hal.powercube.driver import open_powercube
from hal.powercube.emulator import start_emulated_chain
from hal.sim import SimCamera, SimScene
from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials
from rigmodel.kinematics import rotation_exp
from vservo.cli import main
from vservo.commands.servo import TOL_POSITION_MM, TOL_ROTATION_DEG
from vservo.loop.pipeline import build_pipeline
from vservo.loop.servo import Servo, ServoConfig

#: Tilt axis (image frame) and the start's shift (m, camera frame) that keeps the target in view.
STARTS = (((1, 0, 0), (0, 0.02, 0)), ((-1, 0, 0), (0, -0.02, 0)), ((0, 1, 0), (-0.02, 0, 0)),
          ((0, -1, 0), (0.02, 0, 0)))
IDS = list(range(1, 8))
JPEG_QUALITY = 100
SETTLE = 3  # consecutive converged frames: a JPEG stream's noise can make one frame look converged
MAX_ITER = 80
#: --camera-timeout of the stream runs (s): a stream stalled this long is lost.  Generous: on a loaded
#: host the server's thread can be kept from its next frame for over a second.
CAMERA_TIMEOUT = 10.0


def multicast_group() -> tuple[str, int]:
    """A multicast group and a free UDP port of this run's own (other runs on the machine use others)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        port = s.getsockname()[1]
    return f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}", port


def scene_and_trials() -> tuple[SimScene, SimTrials]:
    """The anti-aliased scene (as `vservo servo` renders for the 6-DOF sets) and its desired pose."""
    scene = SimScene(supersample=4)
    return scene, SimTrials(scene, ScenarioCamera(SimCamera(scene), SCENARIOS["clean"]))


def tilted_start(scene, trials, axis, shift, tilt_deg: float) -> np.ndarray:
    """Joint angles of the desired camera pose tilted by tilt_deg about `axis` (camera frame) and shifted."""
    start = trials.desired_pose.copy()
    start[:3, :3] = start[:3, :3] @ rotation_exp(np.radians(tilt_deg) * np.array(axis, float))
    start[:3, 3] += start[:3, :3] @ np.array(shift)
    return scene.configuration_for_camera_pose(start)


def _outcome(trials, q0, q_end, converged: bool, iterations: int) -> dict:
    truth = trials.outcome(q_end)
    return {"start_tilt_deg": trials.outcome(q0)["tilt_deg"], "converged": converged, "iterations": iterations,
            **truth, "success": converged and truth["position_error_mm"] < TOL_POSITION_MM
            and truth["rotation_error_deg"] < TOL_ROTATION_DEG}


def sim_camera_run(scene, trials, desired, axis, shift, tilt_deg: float) -> dict:
    """One start on the virtual bus, the simulated camera rendering the chain's joint angles; s* from
    `desired` (the image at the desired pose)."""
    q0 = tilted_start(scene, trials, axis, shift, tilt_deg)
    channel = f"tilt-{uuid.uuid4().hex[:8]}"
    emu = start_emulated_chain("virtual", channel, IDS, q0)
    try:
        with open_powercube(interface="virtual", channel=channel, module_ids=IDS) as chain, \
                contextlib.closing(SimCamera(scene, joints=chain.joint_positions, grey=True)) as camera:
            pipeline = build_pipeline({}, scene.intrinsics, 0.10, desired_image=desired)
            result = Servo(pipeline, camera, chain, ServoConfig(max_iter=MAX_ITER)).run()
            q_end = chain.joint_positions()
    finally:
        emu.stop()
    return {"axis": axis, **_outcome(trials, q0, q_end, result.converged, result.iterations)}


def write_desired(trials, path: Path) -> Path:
    """s* as the stream shows it (JPEG-encoded), as `vservo capture --desired` takes it on a rig."""
    jpeg = cv2.imencode(".jpg", trials.desired_image().image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1]
    cv2.imwrite(str(path), cv2.imdecode(jpeg, cv2.IMREAD_UNCHANGED))
    return path


def mjpeg_run(scene, trials, desired: Path, axis, shift, tilt_deg: float) -> dict:
    """One start through the live-camera path: `vservo servo --camera URL` on an MJPEG stream."""
    q0 = tilted_start(scene, trials, axis, shift, tilt_deg)
    group, port = multicast_group()
    emu = start_emulated_chain("udp_multicast", group, IDS, q0, bus_options={"port": port})
    k, out = scene.intrinsics, io.StringIO()
    try:  # the stream's frames rendered in a process of their own: the servo loop here never waits on one
        with contextlib.closing(SimCamera(scene, joints=emu.positions)) as camera, \
                MJPEGServer(lambda: camera.grab().image, fps=20, quality=JPEG_QUALITY) as server, \
                contextlib.redirect_stdout(out):
            main(["servo", "--json", "--backend", "powercube", "--interface", "udp_multicast", "--channel", group,
                  "--bus-option", f"port={port}", "--modules", "1-7", "--yes", "--camera", server.url,
                  "--camera-timeout", str(CAMERA_TIMEOUT), "--desired", str(desired),
                  "--intrinsics", f"{k.fx},{k.fy},{k.cx},{k.cy}", "--max-iter", str(MAX_ITER),
                  "--settle", str(SETTLE)])
        q_end = emu.positions()
    finally:
        emu.stop()
    r = json.loads(out.getvalue())
    return {"axis": axis, **_outcome(trials, q0, q_end, bool(r["converged"]), r["per_trial"][0]["iterations"])}


def main_figures(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--camera", choices=("sim", "mjpeg"), default="sim")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--tilt", type=float, default=15.0)
    args = p.parse_args(argv)
    runs = []
    scene, trials = scene_and_trials()
    with scene, tempfile.TemporaryDirectory() as tmp:
        desired = write_desired(trials, Path(tmp) / "desired.png")   # through the stream's JPEG
        desired_image = trials.desired_image().image                  # as the sim camera sees it
        for _ in range(args.runs):
            for axis, shift in STARTS:
                runs.append(sim_camera_run(scene, trials, desired_image, axis, shift, args.tilt)
                            if args.camera == "sim" else mjpeg_run(scene, trials, desired, axis, shift, args.tilt))
                print(json.dumps(runs[-1]))
    pos = [r["position_error_mm"] for r in runs]
    rot = [r["rotation_error_deg"] for r in runs]
    print(json.dumps({"camera": args.camera, "runs": len(runs), "success": sum(r["success"] for r in runs),
                      "median_position_error_mm": float(np.median(pos)), "median_rotation_error_deg": float(np.median(rot)),
                      "max_position_error_mm": max(pos), "max_rotation_error_deg": max(rot),
                      "median_iterations": float(np.median([r["iterations"] for r in runs]))}))


if __name__ == "__main__":
    main_figures()
