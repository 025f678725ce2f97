"""The `Servo` loop: pacing and streaming on a realtime robot, stepping in the simulator, the halt on
every way out, dry runs, velocity scaling, and the closed loop converging in sim and over CAN."""
import itertools
import uuid

import numpy as np
import pytest
from fakes import FakeRobot

from hal.errors import CameraLost, RobotHalted
from hal.sim import SimCamera, SimRobot, SimScene
from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials, StartDistribution
from rigmodel import load_arm
from rigmodel.camera import CameraIntrinsics, Frame
from rigmodel.kinematics import HOME, JointLimits
from vservo.loop.pipeline import STAGES, build_pipeline
from vservo.loop.servo import Interrupted, Servo, ServoConfig, Tolerances
from vservo.resolution.critic import FuzzyCritic
from vservo.resolution.resolver import CriticResolver

SMALL = CameraIntrinsics(fx=125.0, fy=125.0, cx=79.5, cy=59.5, width=160, height=120)
ARM = load_arm("powercube")


@pytest.fixture(scope="module")
def scene():
    with SimScene(SMALL) as s:
        yield s


@pytest.fixture(scope="module")
def desired_image(scene):
    trials = SimTrials(scene, ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"]))
    return trials.desired_image().image


def make_pipeline(desired_image, **settings):
    """The loop's tests run the paper's feature set: it converges on this aliased 160×120 render (the
    6-DOF sets need an anti-aliased one and are servoed in test_six_dof)."""
    pipe = build_pipeline({"resolver": "pinv", "features": "paper", **settings}, SMALL, 0.10,
                          desired_image=desired_image)
    pipe.resolver = CriticResolver(FuzzyCritic.from_riccati(ARM.jacobian(HOME)))
    return pipe


class FakeClock:
    """Virtual time: `sleep` advances it; each clock read costs `tick` s (the loop's own work)."""

    def __init__(self, tick=1e-3):
        self.t, self.tick = 0.0, tick

    def __call__(self):
        self.t += self.tick
        return self.t

    def sleep(self, s):
        self.t += s


class Frames:
    """A camera over a fixed image list (then EOFError, or `error` if given)."""

    def __init__(self, images, clock, error=None):
        self.images, self.clock, self.error = list(images), clock, error
        self.intrinsics, self.index = SMALL, 0

    def grab(self):
        if self.index >= len(self.images):
            raise self.error or EOFError("no more frames")
        self.index += 1
        return Frame(self.images[self.index - 1], self.clock(), self.index - 1)

    def close(self):
        pass


def shifted(image, dx):
    return np.roll(image, dx, axis=1)


def test_realtime_robot_is_streamed_one_step_per_period(desired_image):
    """Commands leave at the period boundaries, each a step of exactly dt, with no wait in between."""
    clock = FakeClock()
    robot = FakeRobot(clock)
    pipe = make_pipeline(desired_image)
    images = [shifted(desired_image, 6)] * 8
    servo = Servo(pipe, Frames(images, clock), robot, ServoConfig(max_iter=8), clock=clock, sleep=clock.sleep)
    servo.run()
    times = np.array([t for t, _, _ in robot.sent])
    assert len(robot.sent) == 8 and all(d == pipe.dt for _, _, d in robot.sent)
    np.testing.assert_allclose(np.diff(times), pipe.dt, atol=5e-3)
    assert robot.waits == 1  # only for the last step, after the loop
    d = servo.result.to_dict()
    assert abs(d["command_period_ms"]["median"] - 1e3 * pipe.dt) < 5 and d["frame_to_command_ms"]["n"] == 8
    assert set(d["stage_ms"]) == set(STAGES)


def test_steps_beyond_the_velocity_limit_are_shortened(desired_image):
    clock = FakeClock()
    robot = FakeRobot(clock)
    pipe = make_pipeline(desired_image, gain=30.0)  # K·dt = 3: asks far more than the arm can do
    servo = Servo(pipe, Frames([shifted(desired_image, 30)] * 3, clock), robot,
                  ServoConfig(max_iter=3, max_speed=0.1), clock=clock, sleep=clock.sleep)
    servo.run()
    vmax = 0.1 * JointLimits().max_velocity
    start = HOME
    for _, q, d in robot.sent:
        assert np.all(np.abs(q - start) / d <= vmax * (1 + 1e-9))
        start = q
    assert servo.result.scaled_steps >= 2


class MovingRobot(FakeRobot):
    """A FakeRobot that is where it was last sent (each step reached at once)."""

    def _move_to(self, q, duration):
        super()._move_to(q, duration)
        self.q = q.copy()


def test_joint_motion_is_what_was_sent_and_what_was_reached(desired_image):
    """joint_motion_rad sums the steps as sent (after the velocity scaling), not the resolver's larger
    ones; measured_joint_motion_rad sums the angles read back."""
    clock = FakeClock()
    robot = MovingRobot(clock)
    pipe = make_pipeline(desired_image, gain=30.0)
    servo = Servo(pipe, Frames([shifted(desired_image, 30)] * 4, clock), robot,
                  ServoConfig(max_iter=4, max_speed=0.1), clock=clock, sleep=clock.sleep)
    result = servo.run()
    sent = np.array([HOME] + [q for _, q, _ in robot.sent])
    travel = float(np.abs(np.diff(sent, axis=0)).sum())
    resolver = sum(float(np.abs(r.dq).sum()) for r in result.records)
    assert result.scaled_steps >= 2 and resolver > 1.5 * travel  # the scaling mattered
    assert result.joint_motion_rad == pytest.approx(travel, rel=1e-12)
    assert result.measured_joint_motion_rad == pytest.approx(travel, rel=1e-12)
    assert result.to_dict()["measured_joint_motion_rad"] == result.measured_joint_motion_rad


@pytest.mark.parametrize("error", [CameraLost("camera 0: no frame for 1.0 s"), Interrupted(15)])
def test_every_way_out_halts_the_arm(desired_image, error):
    clock = FakeClock()
    robot = FakeRobot(clock)
    servo = Servo(make_pipeline(desired_image), Frames([shifted(desired_image, 6)] * 3, clock, error=error), robot,
                  ServoConfig(max_iter=10), clock=clock, sleep=clock.sleep)
    with pytest.raises(type(error)):
        servo.run()
    assert robot.halts == 1 and robot.halted and servo.result.iterations == 3
    assert type(error).__name__ in servo.result.stop_reason


def test_a_bus_fault_halts_the_arm(desired_image):
    clock = FakeClock()
    robot = FakeRobot(clock, fail_at=2)
    servo = Servo(make_pipeline(desired_image), Frames([shifted(desired_image, 6)] * 5, clock), robot,
                  ServoConfig(max_iter=5), clock=clock, sleep=clock.sleep)
    with pytest.raises(OSError, match="bus off"):
        servo.run()
    assert robot.halts == 1 and len(robot.sent) == 2


def test_dry_run_sends_no_motion(desired_image, caplog):
    clock = FakeClock()
    robot = FakeRobot(clock)
    servo = Servo(make_pipeline(desired_image), Frames([shifted(desired_image, 6)] * 4, clock), robot,
                  ServoConfig(max_iter=4, dry_run=True), clock=clock, sleep=clock.sleep)
    with caplog.at_level("INFO", logger="vservo.loop.servo"):
        result = servo.run()
    assert robot.sent == [] and result.iterations == 4 and robot.waits == 0
    assert sum("dry run" in m for m in caplog.messages) == 4


class LatchingFrames(Frames):
    """Frames whose `after`-th grab makes the robot latch a fault, as a driver's background watch does."""

    def __init__(self, images, clock, robot, after):
        super().__init__(images, clock)
        self.robot, self.after = robot, after

    def grab(self):
        if self.index == self.after:
            self.robot._latch("HeartbeatLost: node 3: no heartbeat within 500 ms")
        return super().grab()


def test_a_fault_latched_in_the_background_stops_a_dry_run(desired_image):
    """A dry run sends no motion command, so it meets no fault through one: the latched halt stops it."""
    clock = FakeClock()
    robot = FakeRobot(clock)
    camera = LatchingFrames([shifted(desired_image, 6)] * 6, clock, robot, after=2)
    servo = Servo(make_pipeline(desired_image), camera, robot, ServoConfig(max_iter=6, dry_run=True),
                  clock=clock, sleep=clock.sleep)
    with pytest.raises(RobotHalted, match="HeartbeatLost"):
        servo.run()
    assert servo.result.iterations == 2 and robot.halts == 1 and robot.sent == []


def test_a_dry_run_on_a_chain_sees_each_trial_start(scene):
    """Trial mode, dry run on a chain (nothing moves): each trial's loop sees its own random start (the
    camera renders it, q is it), its targets are taken from it, and ground truth is taken there."""
    from vservo.commands.servo import run_trial
    camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
    trials = SimTrials(scene, camera, seed=3, robot_is_scene=False)
    pipe = make_pipeline(trials.desired_image().image)
    clock = FakeClock()
    robot = FakeRobot(clock)
    servo = Servo(pipe, camera, robot, ServoConfig(max_iter=2, dry_run=True), clock=clock, sleep=clock.sleep)
    truths = []
    for i in range(2):
        result, truth = run_trial(i, trials, robot, servo, None, place=False)
        trials.begin(i)
        start = trials.draw_start()
        assert all(np.array_equal(r.q, start) for r in result.records)
        assert truth == trials.outcome(start) and not result.converged
        truths.append(truth["position_error_mm"])
    assert truths[0] != truths[1] and min(truths) > 1.0 and robot.sent == []


class SlowFrames(Frames):
    """Frames whose grab takes `seconds` of the fake clock."""

    def __init__(self, images, clock, seconds):
        super().__init__(images, clock)
        self.seconds = seconds

    def grab(self):
        self.clock.t += self.seconds
        return super().grab()


def slow_features(pipe, clock, seconds):
    """The pipeline's feature stage takes `seconds` more of the fake clock (and says so in its timings)."""
    step = pipe.step

    def slow(image, q=None):
        rec = step(image, q)
        clock.t += seconds
        rec.timings["features"] += seconds
        return rec
    pipe.step = slow


@pytest.mark.parametrize("stage", ["grab", "features"])
def test_a_loop_that_cannot_keep_its_period_says_so_once(desired_image, caplog, stage):
    clock = FakeClock()
    pipe = make_pipeline(desired_image)
    images = [shifted(desired_image, 6)] * 12
    camera = SlowFrames(images, clock, 0.25) if stage == "grab" else Frames(images, clock)
    if stage == "features":
        slow_features(pipe, clock, 0.25)
    servo = Servo(pipe, camera, FakeRobot(clock), ServoConfig(max_iter=12, stop_when_converged=False),
                  clock=clock, sleep=clock.sleep)
    with caplog.at_level("WARNING", logger="vservo.loop.servo"):
        servo.run()
    warnings = [m for m in caplog.messages if "cannot keep its period" in m]
    assert len(warnings) == 1 and "against dt = 100 ms" in warnings[0]
    assert f"the time goes to {stage}" in warnings[0], warnings[0]


def test_a_loop_that_keeps_its_period_does_not_warn(desired_image, caplog):
    clock = FakeClock()
    servo = Servo(make_pipeline(desired_image), SlowFrames([shifted(desired_image, 6)] * 12, clock, 0.05),
                  FakeRobot(clock), ServoConfig(max_iter=12, stop_when_converged=False), clock=clock, sleep=clock.sleep)
    with caplog.at_level("WARNING", logger="vservo.loop.servo"):
        servo.run()
    assert not [m for m in caplog.messages if "period" in m]


def test_offline_run_ends_with_its_frames(desired_image):
    clock = FakeClock()
    servo = Servo(make_pipeline(desired_image), Frames([desired_image] * 3, clock), None,
                  ServoConfig(max_iter=10, stop_when_converged=False), joints=itertools.repeat(HOME).__next__)
    result = servo.run()
    assert result.iterations == 3 and result.stop_reason == "frames ended"
    assert all(r.dq is not None and not r.dq.any() for r in result.records)


def test_settle_stops_after_that_many_consecutive_converged_frames(desired_image):
    """Converged, off, converged, converged, converged: settle 1 stops at the first frame, settle 3 only at
    the fifth (the off frame restarts the count)."""
    frames = [desired_image, shifted(desired_image, 6)] + [desired_image] * 4
    for settle, iterations in ((1, 1), (3, 5)):
        clock = FakeClock()
        servo = Servo(make_pipeline(desired_image), Frames(frames, clock), None, ServoConfig(max_iter=10, settle=settle),
                      joints=itertools.repeat(HOME).__next__)
        result = servo.run()
        assert result.converged and result.iterations == iterations, settle
    with pytest.raises(ValueError, match="settle must be an integer in 1..1000"):
        ServoConfig(settle=0)


def test_lost_target_sends_nothing(desired_image):
    clock = FakeClock()
    robot = FakeRobot(clock)
    blank = np.full_like(desired_image, 255)
    servo = Servo(make_pipeline(desired_image), Frames([shifted(desired_image, 6), blank, blank], clock), robot,
                  ServoConfig(max_iter=3), clock=clock, sleep=clock.sleep)
    result = servo.run()
    assert len(robot.sent) == 1 and result.lost_frames == 2
    (why, frames), = result.lost_reasons.items()
    assert frames == 2 and why.startswith("uniform image"), why


@pytest.mark.parametrize("seed", [1, 2])
def test_sim_trials_converge_to_the_desired_pose(scene, seed):
    """Random starts placed on the simulator, servoed, judged by ground truth: < 1 mm, < 0.5°."""
    camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
    trials = SimTrials(scene, camera, seed=seed)
    pipe = make_pipeline(trials.desired_image().image)
    servo = Servo(pipe, camera, SimRobot(scene, kinematic=True), ServoConfig(max_iter=60))
    (result, truth), = servo.run_trials(trials, 1)
    assert result.converged and result.iterations < 60
    assert truth["position_error_mm"] < 1.0 and truth["rotation_error_deg"] < 0.5


def test_tilted_starts_are_drawn_within_the_bound(scene):
    camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
    trials = SimTrials(scene, camera, starts=StartDistribution(0.02, 10.0, 8.0), seed=4)
    tilts = []
    for _ in range(5):
        q = trials.draw_start()
        tilts.append(trials.outcome(q)["tilt_deg"])
    assert max(tilts) <= 8.0 + 1e-6 and max(tilts) > 1.0


def test_closed_loop_streams_over_the_virtual_can_bus(scene):
    """The PowerCube driver against the emulated chain: the simulated camera renders the bus's joint
    angles, steps stream at dt without waiting, and the camera ends at the desired pose."""
    from hal.powercube.driver import open_powercube
    from hal.powercube.emulator import start_emulated_chain
    camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
    trials = SimTrials(scene, camera, seed=1, robot_is_scene=False)
    pipe = make_pipeline(trials.desired_image().image, dt=0.04, gain=7.5)  # K·dt = 0.3, as the default
    channel = f"test-servo-{uuid.uuid4().hex[:8]}"
    emulator = start_emulated_chain("virtual", channel, list(range(1, 8)), trials.desired_configuration)
    try:
        with open_powercube(interface="virtual", channel=channel, module_ids=list(range(1, 8))) as chain:
            camera.camera.joints = chain.joint_positions
            # half the default centroid tolerance: 1 px is 0.8 mm at this 160×120 camera's 10 cm
            servo = Servo(pipe, camera, chain, ServoConfig(max_iter=80, tolerances=Tolerances(centroid_px=0.5)))
            (result, truth), = servo.run_trials(trials, 1)
    finally:
        emulator.stop()
    d = result.to_dict()
    assert result.converged and truth["position_error_mm"] < 1.0 and truth["rotation_error_deg"] < 0.5
    assert d["command_period_ms"]["median"] > 36.0   # paced: never faster than dt (a loaded machine is slower)


def test_joint_motion_over_the_virtual_can_bus_is_what_was_sent_and_reached(scene):
    """On the emulated PowerCube chain, at a fifth of the velocity limit: joint_motion_rad is the sum
    of |Δq| of the targets sent to the chain (after the scaling), measured_joint_motion_rad what
    the chain's angles travelled; both below the resolver's own steps."""
    from hal.powercube.driver import open_powercube
    from hal.powercube.emulator import start_emulated_chain
    camera = ScenarioCamera(SimCamera(scene, grey=True), SCENARIOS["clean"])
    trials = SimTrials(scene, camera, seed=1, robot_is_scene=False)
    pipe = make_pipeline(trials.desired_image().image, dt=0.04, gain=30.0)
    trials.begin(0)
    start = trials.draw_start()
    channel = f"test-servo-{uuid.uuid4().hex[:8]}"
    emulator = start_emulated_chain("virtual", channel, list(range(1, 8)), start)
    try:
        with open_powercube(interface="virtual", channel=channel, module_ids=list(range(1, 8))) as chain:
            camera.camera.joints = chain.joint_positions
            q0 = chain.joint_positions()
            sent, move_to = [], chain.move_to

            def recording(q, duration):
                move_to(q, duration)
                sent.append(np.array(q, dtype=float))
            chain.move_to = recording
            servo = Servo(pipe, camera, chain, ServoConfig(max_iter=8, max_speed=0.2, stop_when_converged=False))
            result = servo.run()
    finally:
        emulator.stop()
    travel = float(np.abs(np.diff([q0, *sent], axis=0)).sum())
    resolver = sum(float(np.abs(r.dq).sum()) for r in result.records)
    assert result.scaled_steps >= 3 and resolver > 1.2 * travel
    assert result.joint_motion_rad == pytest.approx(travel, rel=1e-6)
    assert result.measured_joint_motion_rad == pytest.approx(travel, rel=0.05)

