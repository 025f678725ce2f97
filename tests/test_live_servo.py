"""The real-rig path without the hardware: the servo against emulated chains over `udp_multicast`
(across processes) and `virtual`, a live MJPEG camera, python-can's own configuration, the
confirmation, dry runs, and SIGINT/SIGTERM mid-run (the arm halted, the logs readable)."""
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import can
import cv2
import numpy as np
import pytest
from fakes import until
from live_tilt_figures import CAMERA_TIMEOUT, STARTS, mjpeg_run, multicast_group, scene_and_trials, sim_camera_run, write_desired
from mjpeg_server import MJPEGServer

from hal.powercube.emulator import start_emulated_chain
from hal.sim import SimCamera, SimScene
from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials
from vservo.cli import main
from vservo.loop.sequence import read_sequence

ROOT = Path(__file__).resolve().parent.parent
IDS = list(range(1, 8))
HALT_ALL = (0x100, bytes([0x02]))




@pytest.fixture
def group():
    """A multicast group and port of this test's own (other runs on the machine use others)."""
    return multicast_group()


def udp_args(group):
    return ["--interface", "udp_multicast", "--channel", group[0], "--bus-option", f"port={group[1]}"]


def motion_frames(log: Path) -> list:
    return [m for m in can.LogReader(str(log)) if 0x0E0 < m.arbitration_id <= 0x0FF and m.data[:1] == b"\x0b"]


@pytest.fixture(scope="module")
def world():
    """The simulator's desired view and a start pose 2–3 cm away (for the chains to start at)."""
    with SimScene() as scene:
        trials = SimTrials(scene, ScenarioCamera(SimCamera(scene), SCENARIOS["clean"]), seed=7)
        desired = trials.desired_image().image
        yield {"desired": desired, "start": trials.draw_start(), "goal": trials.desired_configuration,
               "intrinsics": scene.intrinsics}


def servo_json(capsys, argv, status=0):
    assert main(["servo", "--json", *argv]) == status
    return json.loads(capsys.readouterr().out)


class EmulatorProcess:
    """`vservo emulate-powercube ARGS` in its own process; `ready` is set by the line it logs once it
    serves (its stderr is read by a thread, so the process never blocks on a full pipe)."""

    def __init__(self, *args: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "vservo", "emulate-powercube", *args],
                                     stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.lines: list[str] = []
        self.ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)
            if line.startswith("emulate-powercube: serving modules"):
                self.ready.set()
        self.ready.set()  # it ended: the waiter sees why in `lines`

    def stop(self) -> tuple[int, str]:
        """SIGTERM, then (exit status, everything it logged)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            status = self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            status = self.proc.wait()
        self._reader.join(10)
        return status, "".join(self.lines)


def test_servo_across_processes_over_udp_multicast(capsys, group):
    """The emulated chain in its own process; this process drives it to a random start and servos with
    the simulated camera rendering the chain's angles (in its own process: the loop keeps its period).
    The servo starts once the emulator says it serves, and names the modules (no discovery to miss one
    on a loaded host)."""
    emu = EmulatorProcess(*udp_args(group), "--modules", "1-7")
    try:
        assert emu.ready.wait(120) and emu.proc.poll() is None, "".join(emu.lines)
        r = servo_json(capsys, ["--backend", "powercube", *udp_args(group), "--modules", "1-7", "--yes",
                                "--trials", "1", "--seed", "3", "--dt", "0.05", "--gain", "6", "--max-iter", "80",
                                "--features", "paper"])  # its aliased render keeps up with 50 ms
    finally:
        status, err = emu.stop()
    assert status == 0, err
    assert r["success"] == 1 and r["command_period_ms"]["median"] > 45.0   # paced: never faster than dt


def test_live_mjpeg_camera_servos_the_chain(capsys, world, group, tmp_path):
    """A live camera: an MJPEG stream rendering the scene at the chain's joint angles (hardware in the
    loop); one servo from where the arm is, exit 0 when the features converge."""
    emu = start_emulated_chain("udp_multicast", group[0], IDS, world["start"], bus_options={"port": group[1]})
    scene = SimScene()
    desired = tmp_path / "desired.png"
    cv2.imwrite(str(desired), world["desired"])
    camera = SimCamera(scene, joints=emu.positions)  # renders beside this process's loop, not in it
    k = world["intrinsics"]
    try:
        with MJPEGServer(lambda: camera.grab().image, fps=40, quality=95) as server:
            r = servo_json(capsys, ["--backend", "powercube", *udp_args(group), "--modules", "1-7", "--yes",
                                    "--camera", server.url, "--camera-timeout", str(CAMERA_TIMEOUT),
                                    "--desired", str(desired), "--intrinsics", f"{k.fx},{k.fy},{k.cx},{k.cy}",
                                    "--dt", "0.05", "--gain", "6", "--max-iter", "80"])
    finally:
        emu.stop()
        scene.close()
    assert r["converged"] == 1 and r["per_trial"][0]["stop_reason"] == "converged"
    assert r["frame_to_command_ms"]["median"] < 100.0  # a frame is at most one stream period old when used


def test_a_start_tilted_15_degrees_ends_at_the_desired_pose_over_the_bus():
    """The 6-DOF moment set, the chain on the virtual bus, the simulated camera rendering the chain's
    joint angles: a start tilted 15° about the image x axis ends, by ground truth, within 1 mm and 0.5°
    of the desired pose (one run of `live_tilt_figures.py --camera sim`)."""
    scene, trials = scene_and_trials()
    with scene:
        r = sim_camera_run(scene, trials, trials.desired_image().image, *STARTS[0], 15.0)
    assert r["start_tilt_deg"] == pytest.approx(15.0, abs=1e-5) and r["converged"]
    assert r["position_error_mm"] < 1.0 and r["rotation_error_deg"] < 0.5, r


def test_a_live_camera_servos_a_tilted_start_the_same_way(tmp_path):
    """The same start through the live-camera path (`vservo servo --camera URL` on an MJPEG stream of the
    scene at the chain's joint angles): the features converge and the 15° tilt is servoed away (to well
    under 1°; its JPEG frames leave it within a few tenths of the sim camera's figure)."""
    scene, trials = scene_and_trials()
    with scene:
        r = mjpeg_run(scene, trials, write_desired(trials, tmp_path / "desired.png"), *STARTS[0], 15.0)
    assert r["converged"] and r["tilt_deg"] < 1.0 and r["position_error_mm"] < 2.0, r


def test_a_chain_shorter_than_the_arm_model_is_refused_before_motion(capsys, group):
    """Discovery finds 4 modules; the 7-joint model cannot drive them: one line, nothing moved."""
    emu = start_emulated_chain("udp_multicast", group[0], [1, 2, 3, 4], None, bus_options={"port": group[1]})
    try:
        assert main(["servo", "--backend", "powercube", *udp_args(group), "--yes", "--trials", "1"]) == 2
        start = emu.positions()
    finally:
        emu.stop()
    err = capsys.readouterr().err
    assert "powercube: 4 joints answered, the arm model has 7: check the chain, or give its ids in joint order " \
           "with --modules" in err
    np.testing.assert_array_equal(start, np.zeros(4))


def test_python_can_configuration_applies_when_no_interface_is_given(capsys, group, tmp_path, monkeypatch):
    """No --interface/--channel: python-can's config file (~/can.conf) says where the chain is."""
    emu = start_emulated_chain("udp_multicast", group[0], IDS, None, bus_options={"port": group[1]})
    (tmp_path / "can.conf").write_text(f"[default]\ninterface = udp_multicast\nchannel = {group[0]}\n"
                                       f"port = {group[1]}\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    try:
        r = servo_json(capsys, ["--backend", "powercube", "--yes", "--dry-run", "--trials", "1", "--max-iter", "3"],
                       status=1)  # 3 iterations do not converge: exit 1
    finally:
        emu.stop()
    assert r["dry_run"] and r["per_trial"][0]["iterations"] == 3


def test_a_real_bus_is_not_moved_without_confirmation(capsys, group, tmp_path, monkeypatch):
    emu = start_emulated_chain("udp_multicast", group[0], IDS, None, bus_options={"port": group[1]})
    log = tmp_path / "bus.asc"
    monkeypatch.setattr(sys, "stdin", open(os.devnull))
    try:
        assert main(["servo", "--backend", "powercube", *udp_args(group), "--can-log", str(log)]) == 2
    finally:
        emu.stop()
    captured = capsys.readouterr()
    assert "not confirmed" in captured.err and "position °" in captured.err and "Move it? [y/N]" in captured.err
    assert motion_frames(log) == []


def test_dry_run_sends_no_motion_frame(capsys, tmp_path):
    log = tmp_path / "bus.asc"
    r = servo_json(capsys, ["--backend", "powercube", "--interface", "virtual", "--dry-run", "--trials", "1",
                            "--max-iter", "5", "--dt", "0.02", "--can-log", str(log)], status=1)  # not converged
    assert r["per_trial"][0]["iterations"] == 5
    frames = list(can.LogReader(str(log)))
    assert frames and motion_frames(log) == []


@pytest.mark.parametrize("signum, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_mid_run_halts_the_arm_and_keeps_the_logs(tmp_path, signum, status):
    log, rec = tmp_path / "bus.asc", tmp_path / "rec"
    proc = subprocess.Popen([sys.executable, "-m", "vservo", "servo", "--backend", "powercube", "--interface",
                             "virtual", "--trials", "2", "--max-iter", "200", "--can-log", str(log), "--record",
                             str(rec), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    # frame_0004.png on disk means frames 0-3 are in the index (a signal may land between a PNG and its entry)
    until(lambda: (rec / "trial_000" / "frame_0004.png").exists() or proc.poll() is not None,
          "the fifth frame recorded", limit=600, poll=0.05)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    assert f"stopped by {signal.Signals(signum).name}; the arm was halted" in err and "Traceback" not in err
    summary = json.loads(out)
    assert summary["stopped"].startswith("stopped by")
    assert summary["trials"] + len(summary.get("incomplete", [])) >= 1  # the trial cut short is listed apart
    frames = list(can.LogReader(str(log)))
    assert any((m.arbitration_id, bytes(m.data)) == HALT_ALL for m in frames)
    last_motion = max(i for i, m in enumerate(frames) if 0x0E0 < m.arbitration_id <= 0x0FF and m.data[:1] == b"\x0b")
    halt = max(i for i, m in enumerate(frames) if (m.arbitration_id, bytes(m.data)) == HALT_ALL)
    assert halt > last_motion  # nothing moved after the halt
    seq = read_sequence(rec / "trial_000")
    assert len(seq) >= 4 and np.isfinite(seq.depth)
