"""The simulated camera in the loop of hardware (`hal.sim.camera`, `joints` given): renders in a process
of its own fed by the camera's thread, the loop takes the latest frame and keeps its period however
slow a render is; frames are those the synchronous camera renders; stale ones are a lost camera."""
import os
import threading

import numpy as np
import pytest
from fakes import FakeRobot

from hal.errors import CameraLost
from hal.sim import camera as sim_camera
from hal.sim.camera import SimCamera
from hal.sim.scene import ImageEffects, SimScene
from rigmodel.camera import CameraIntrinsics
from rigmodel.kinematics import HOME
from vservo.loop.pipeline import build_pipeline
from vservo.loop.servo import Servo, ServoConfig

SMALL = CameraIntrinsics(fx=125.0, fy=125.0, cx=79.5, cy=59.5, width=160, height=120)
NEAR_HOME = HOME + np.array([0.02, -0.03, 0.01, 0.04, -0.02, 0.03, 0.05])


@pytest.fixture(scope="module")
def scene():
    with SimScene(SMALL) as s:
        yield s


def synchronous(scene, q, grey=False):
    scene.set_configuration(q)
    return SimCamera(scene, grey=grey).grab().image


class Arm(FakeRobot):
    """A realtime robot standing at `q` that counts the watchdog refreshes (`keep_alive`)."""

    def __init__(self, clock, q=HOME):
        super().__init__(clock)
        self.q, self.refreshes = np.array(q, dtype=float), 0

    def keep_alive(self):
        self.refreshes += 1


class FakeClock:
    """Virtual time for the loop's pacing: `sleep` advances it (no wall-clock waits in the loop)."""

    def __init__(self):
        self.t = 0.0

    def __call__(self):
        self.t += 1e-3
        return self.t

    def sleep(self, s):
        self.t += s


def test_frames_are_the_synchronous_renders_made_in_another_process(scene):
    q = {"now": NEAR_HOME}
    camera = SimCamera(scene, joints=lambda: q["now"])
    try:
        assert camera.worker_pid not in (None, os.getpid())
        first = camera.grab()
        np.testing.assert_array_equal(first.image, synchronous(scene, NEAR_HOME))
        q["now"] = HOME
        camera.discard_frames()  # a new start: the next frame is of it, not of where the arm was
        second = camera.grab()
        assert second.index > first.index
        np.testing.assert_array_equal(second.image, synchronous(scene, HOME))
    finally:
        camera.close()
    assert not camera._feed.worker.alive


def test_effects_apply_here_once_per_frame(scene):
    """Lighting, blur and noise are the scene's, drawn from its generator, on the frame returned."""
    camera = SimCamera(scene, joints=lambda: HOME, grey=True)
    try:
        scene.set_effects(gain=0.5)
        dark = camera.grab().image
    finally:
        scene.set_effects(**vars(ImageEffects()))
        camera.close()
    assert dark.mean() < 0.6 * synchronous(scene, HOME, grey=True).mean()


def held_renders(monkeypatch) -> tuple[threading.Event, list, threading.Event]:
    """Every render after the first waits for `release`; (release, the q of each render asked for,
    an event set once the second render waits)."""
    release, started, holding = threading.Event(), [], threading.Event()
    original = sim_camera._RenderWorker.render

    def held(self, q, target_pose, board_pose):
        started.append(q)
        if len(started) > 1:
            holding.set()
            release.wait()
        return original(self, q, target_pose, board_pose)

    monkeypatch.setattr(sim_camera._RenderWorker, "render", held)
    return release, started, holding


def test_a_grab_waits_for_a_fresh_frame_as_on_a_live_camera(scene, monkeypatch):
    """By default no frame is returned twice: a grab waits (up to `timeout`) for the render of a
    new one, and meanwhile the process's other threads run (here the one that releases it)."""
    release, started, holding = held_renders(monkeypatch)
    camera = SimCamera(scene, joints=lambda: HOME, timeout=600.0)
    releaser = threading.Thread(target=lambda: holding.wait(600) and release.set())
    try:
        first = camera.grab()
        releaser.start()
        second = camera.grab()  # returns once the releaser, running meanwhile, lets the render finish
    finally:
        release.set()
        camera.close()
    releaser.join()
    assert (first.index, second.index) == (0, 1) and len(started) == 2


def test_with_fresh_wait_a_slow_render_does_not_hold_up_the_loop(scene, monkeypatch):
    """`fresh_wait` given and the render after the first held until released: the loop still runs
    every iteration, refreshing the watchdog each time, on the latest frame (repeated, its index
    unchanged); once released, the frames are fresh again."""
    release, started, _ = held_renders(monkeypatch)
    desired = synchronous(scene, HOME, grey=True)
    clock = FakeClock()
    arm = Arm(clock)
    camera = SimCamera(scene, joints=arm.joint_positions, grey=True, timeout=600.0, fresh_wait=0.01)
    try:
        pipe = build_pipeline({"resolver": "pinv", "features": "paper"}, SMALL, 0.10, desired_image=desired)
        seen = []
        servo = Servo(pipe, camera, arm, ServoConfig(max_iter=12, stop_when_converged=False),
                      on_iteration=lambda rec, frame: seen.append(frame.index), clock=clock, sleep=clock.sleep)
        result = servo.run()
        assert result.iterations == 12 and arm.refreshes == 12
        assert seen == [0] * 12 and len(started) == 2  # one render held, the loop on the latest frame
        release.set()
        camera.discard_frames()
        fresh = camera.grab()
        assert fresh.index == 12
        np.testing.assert_array_equal(fresh.image, desired)
    finally:
        release.set()
        camera.close()


def test_a_stalled_render_is_a_lost_camera(scene, monkeypatch):
    release, _, _ = held_renders(monkeypatch)
    camera = SimCamera(scene, joints=lambda: HOME, timeout=0.2)
    try:
        camera.grab()
        with pytest.raises(CameraLost, match=r"sim camera: no fresh frame within 0.2 s \(the render is stalled\)"):
            camera.grab()
    finally:
        release.set()
        camera.close()


def test_with_fresh_wait_frames_older_than_the_timeout_are_a_lost_camera(scene, monkeypatch):
    release, _, _ = held_renders(monkeypatch)
    camera = SimCamera(scene, joints=lambda: HOME, timeout=0.2, fresh_wait=0.01)
    try:
        camera.grab()
        with pytest.raises(CameraLost, match=r"sim camera: the newest frame is .* old, more than the 0.2 s timeout"):
            for _ in range(100_000):  # each grab waits fresh_wait: the frame ages past the timeout
                camera.grab()
    finally:
        release.set()
        camera.close()


def test_a_dead_render_process_is_a_lost_camera(scene):
    camera = SimCamera(scene, joints=lambda: HOME, timeout=30.0)
    try:
        camera.grab()
        camera._feed.worker.kill()
        with pytest.raises(CameraLost, match="sim camera: the render process failed: the render process ended"):
            for _ in range(100):
                camera.grab()
    finally:
        camera.close()


def test_closing_the_scene_ends_the_render_process():
    with SimScene(SMALL) as s:
        camera = SimCamera(s, joints=lambda: HOME)
        camera.grab()
        worker = camera._feed.worker
    assert not worker.alive


@pytest.mark.parametrize(("name", "value"), [("timeout", 0), ("fresh_wait", float("nan")), ("timeout", True)])
def test_bounds_are_checked(scene, name, value):
    with pytest.raises(ValueError, match=f"sim camera: {name} must be a positive number of seconds"):
        SimCamera(scene, **{name: value})


def test_a_hardware_in_the_loop_run_ends_its_render_process(monkeypatch, capsys):
    """`vservo servo --backend powercube --interface virtual` (the simulated camera in the loop of the
    emulated chain) renders in a process of its own, ended when the run's scene closes."""
    from hal.sim import render_process
    from vservo.cli import main
    started = []
    real = render_process.start

    def recording(look):
        process, conn = real(look)
        started.append(process)
        return process, conn

    monkeypatch.setattr(render_process, "start", recording)
    status = main(["servo", "--backend", "powercube", "--interface", "virtual", "--dry-run", "--trials", "1",
                   "--max-iter", "2", "--features", "paper"])
    assert status in (0, 1), capsys.readouterr().err  # a 2-iteration dry run does not converge
    assert len(started) == 1 and started[0].poll() is not None
