"""Servo trials in the simulator: random starts, scenario events, ground truth.

The desired camera pose is `depth` above the target centre, image plane parallel to the
target (`SimScene.camera_pose_above_target`).  A start is the desired pose moved by
(Δx, Δy, Δz) uniform in ±`offset` (camera frame), turned about the optical axis by ψ
uniform in ±`roll`, then tilted by an angle uniform in [0, `tilt`] about an axis drawn
uniformly in the image plane:

    R_start = R_d · Rz(ψ) · exp(τ·[cos β, sin β, 0]),   p_start = p_d + R_d·Δ

redrawn until the whole target lies `VIEW_MARGIN_PX` inside the image and the pose is
reachable within the joint limits (`SimScene.configuration_for_camera_pose`, seeded at the arm's home):
whatever the arm, its starts lie in its workspace around its home posture, above its target.

Trial i (`SimTrials.begin(i)`) draws its start and its image noise from streams of its own,
seeded by (seed, i) (`numpy.random.SeedSequence(seed, spawn_key=(i, stream))`): a trial is the same
whichever trials ran before it, in whichever process — so trials can run side by side.

Scenarios change what the camera sees during a trial: `effects` (noise σ = 6 grey levels,
blur σ = 1 px, lighting gain 1 → 0.7 from iteration 6), `dropout` (the target leaves the
view for iterations 5–8, then comes back), `clutter` (the scene's clutter, `SimScene(clutter=True)`:
a textured table, dark distractors of the target's size class, a tool in the image's corner; plus a light
gradient, `ImageEffects.gradient` = 0.25: ±32 grey levels across the image).
With the camera in the loop of hardware (`SimCamera` following a chain's `joints`) the target's
moves show one frame later (`hal.sim.camera`); lighting, blur and noise from the same frame.

Ground truth: the camera pose reached, against the desired one,
position error ‖p − p_d‖, rotation error |log(R_dᵀR)|, tilt = angle between the optical axes.  For a
moving target the desired pose is carried with it: T_d(t) = T_base_target(t)·T_base_target(0)⁻¹·T_d
(`SimTrials.desired_pose_now`, the target as the last frame showed it); `SimTrials.tracking_error(q)` is
the camera's error against it at joint angles q (the arm model's FK and mount: the scene's own).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hal.sim.camera import SimCamera
from hal.sim.scene import SimScene
from hal.sim.target_path import TargetPath
from rigmodel.camera import Frame
from rigmodel.kinematics import rotation_exp, rotation_log

VIEW_MARGIN_PX = 5.0


@dataclass(frozen=True)
class Scenario:
    noise_std: float = 0.0
    blur_sigma: float = 0.0
    lighting_change: tuple[int, float] | None = None   # (from iteration, gain)
    dropout: tuple[int, int] | None = None              # iterations [first, last] without the target
    clutter: bool = False                               # the scene must have been built with clutter=True
    gradient: float = 0.0                               # `ImageEffects.gradient` from frame 0
    path: TargetPath | None = None                      # the target's motion from frame 0 (a tracking run)


SCENARIOS = {"clean": Scenario(),
             "effects": Scenario(noise_std=6.0, blur_sigma=1.0, lighting_change=(6, 0.7)),
             "dropout": Scenario(dropout=(5, 8)),
             "clutter": Scenario(clutter=True, gradient=0.25),
             "moving": Scenario(path=TargetPath())}


#: The largest start distribution drawn: offset m, roll and tilt degrees.
START_BOUNDS = {"offset": 0.5, "roll_deg": 180.0, "tilt_deg": 60.0}


@dataclass(frozen=True)
class StartDistribution:
    """± `offset` m per camera axis, ± `roll_deg` about the optical axis, tilt up to `tilt_deg`."""

    offset: float = 0.03
    roll_deg: float = 20.0
    tilt_deg: float = 0.0

    def __post_init__(self):
        for name, high in START_BOUNDS.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= high):
                raise ValueError(f"start distribution: {name} must be in [0, {high:g}], got {value}")


def pose_errors(T, T_desired) -> tuple[float, float, float]:
    """(position error mm, rotation error deg = |log(R_dᵀR)|, tilt deg = angle between optical axes)."""
    pos = 1e3 * float(np.linalg.norm(T[:3, 3] - T_desired[:3, 3]))
    rot = math.degrees(float(np.linalg.norm(rotation_log(T_desired[:3, :3].T @ T[:3, :3]))))
    tilt = math.degrees(math.acos(float(np.clip(T[:3, 2] @ T_desired[:3, 2], -1.0, 1.0))))
    return pos, rot, tilt


class ScenarioCamera:
    """A `SimCamera` whose frames follow a scenario: effects from the start, events by frame index; a
    scenario's `path` moves the target to T_base_target(k·`dt`) before frame k."""

    def __init__(self, camera: SimCamera, scenario: Scenario, *, dt: float | None = None):
        self.camera, self.scenario = camera, scenario
        self.scene = camera.scene
        if scenario.clutter and not self.scene.clutter:
            raise ValueError("scenario clutter: the scene must be built with SimScene(clutter=True)")
        if scenario.path is not None and not (dt is not None and math.isfinite(dt) and dt > 0):
            raise ValueError(f"a moving target's scenario needs the control period dt > 0 (s), got {dt}")
        self.intrinsics = camera.intrinsics
        self.dt = dt
        self._target = self.scene.target_pose()
        self._motion = None  # T_base_target(t)·T_base_target(0)⁻¹ of the last frame, None while at the start
        self.index = 0

    def carried(self, T_base) -> np.ndarray:
        """A base-frame pose carried with the target from its start to where the last frame showed it:
        T_base_target(t)·T_base_target(0)⁻¹·T_base (`T_base` itself while the target is at its start)."""
        return np.asarray(T_base, float) if self._motion is None else self._motion @ T_base

    def restart(self) -> None:
        """Back to frame 0: the scenario's effects at full lighting, the target in place; a camera
        in the loop of hardware returns no frame from before (`SimCamera.discard_frames`)."""
        self.index, self._motion = 0, None
        self.scene.set_effects(noise_std=self.scenario.noise_std, blur_sigma=self.scenario.blur_sigma, gain=1.0,
                               gradient=self.scenario.gradient)
        self.scene.set_target_pose(self._target)
        self.camera.discard_frames()

    def grab(self) -> Frame:
        sc, k = self.scenario, self.index
        if sc.lighting_change is not None and k == sc.lighting_change[0]:
            self.scene.set_effects(gain=sc.lighting_change[1])
        if sc.dropout is not None and k == sc.dropout[0]:
            away = self._target.copy()
            away[2, 3] -= 10.0  # 10 m below the table: out of the view
            self.scene.set_target_pose(away)
        if sc.dropout is not None and k == sc.dropout[1] + 1:
            self.scene.set_target_pose(self._target)
        if sc.path is not None:
            target = sc.path.pose(self._target, k * self.dt)
            self.scene.set_target_pose(target)
            self._motion = target @ np.linalg.inv(self._target)
        self.index += 1
        return self.camera.grab()

    def close(self) -> None:
        self.camera.close()


def _in_view(uv: np.ndarray, k) -> bool:
    """Every pixel of `uv` at least VIEW_MARGIN_PX inside the image of `k`."""
    return bool((uv.min(axis=0) >= VIEW_MARGIN_PX).all() and uv[:, 0].max() <= k.width - 1 - VIEW_MARGIN_PX
                and uv[:, 1].max() <= k.height - 1 - VIEW_MARGIN_PX)


def _outline_points(scene: SimScene, step: float = 0.002) -> np.ndarray:
    """The target's outline (base frame) sampled every ≤ `step` m."""
    v = scene.target_outline()
    out = [a + np.linspace(0.0, 1.0, max(1, int(np.ceil(np.linalg.norm(b - a) / step))), endpoint=False)[:, None] * (b - a)
           for a, b in zip(v, np.roll(v, -1, axis=0), strict=True)]
    return np.concatenate(out)


class SimTrials:
    """Random starts around the desired pose of `scene`, placed on a robot, and their ground truth.

    `robot_is_scene`: the robot is the scene's own `SimRobot` (a start is set kinematically);
    otherwise the robot is driven to each start by a point move, and the scene follows its
    joint angles through the camera.
    """

    def __init__(self, scene: SimScene, camera: ScenarioCamera, *, depth: float = 0.10,
                 starts: StartDistribution = StartDistribution(), seed: int = 0, robot_is_scene: bool = True):
        self.scene, self.camera, self.starts = scene, camera, starts
        self.desired_pose = scene.camera_pose_above_target(depth)
        self.desired_configuration = scene.configuration_for_camera_pose(self.desired_pose)
        self.robot_is_scene = robot_is_scene
        self.seed = seed
        self.trial = 0  # the trial begun last (`begin`)
        self._rng = np.random.default_rng(seed)

    def begin(self, trial: int) -> None:
        """Trial number `trial` from here on: its start draws and its image noise from its own streams (module doc)."""
        if isinstance(trial, bool) or not isinstance(trial, (int, np.integer)) or trial < 0:
            raise ValueError(f"trial must be an integer >= 0, got {trial!r}")
        self.trial = int(trial)
        self._rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(int(trial), 0)))
        self.scene.seed_noise(np.random.SeedSequence(self.seed, spawn_key=(int(trial), 1)))

    def desired_image(self) -> Frame:
        """The frame seen at the desired pose (scenario at frame 0), for s*."""
        self.scene.set_configuration(self.desired_configuration)
        self.camera.restart()
        joints, self.camera.camera.joints = self.camera.camera.joints, None
        try:
            return self.camera.camera.grab()
        finally:
            self.camera.camera.joints = joints

    def desired_roi(self, margin: int = 3) -> tuple[int, int, int, int]:
        """(x, y, w, h) pixels: the box of the target's outline in the desired image, `margin` px wider on every
        side, clipped to the image — the ground truth a tracked target acquires from in a cluttered view."""
        k = self.scene.intrinsics
        uv = self.scene.project(self.scene.target_outline(), self.desired_pose)
        lo = np.maximum(np.floor(uv.min(axis=0)) - margin, 0).astype(int)
        hi = np.minimum(np.ceil(uv.max(axis=0)) + margin, (k.width - 1, k.height - 1)).astype(int)
        return int(lo[0]), int(lo[1]), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1)

    def draw_start(self, attempts: int = 200) -> np.ndarray:
        """A start configuration (module doc), the whole target in view: in the image the lens makes and,
        for a scene with distortion, in the undistorted one the pipeline sees; with clutter, clear of the
        tool in the image (`SimScene.occluded`) by VIEW_MARGIN_PX."""
        scene, s, rng, k = self.scene, self.starts, self._rng, self.scene.intrinsics
        T_d = self.desired_pose
        for _ in range(attempts):
            roll = math.radians(rng.uniform(-s.roll_deg, s.roll_deg))
            tilt, beta = 0.0, 0.0
            if s.tilt_deg > 0:  # drawn only then, so untilted starts keep their random stream
                tilt, beta = math.radians(rng.uniform(0.0, s.tilt_deg)), rng.uniform(0.0, 2 * math.pi)
            T = T_d.copy()
            T[:3, :3] = (T_d[:3, :3] @ rotation_exp(np.array([0.0, 0.0, roll]))
                         @ rotation_exp(tilt * np.array([math.cos(beta), math.sin(beta), 0.0])))
            T[:3, 3] = T_d[:3, 3] + T_d[:3, :3] @ rng.uniform(-s.offset, s.offset, 3)
            try:
                q = scene.configuration_for_camera_pose(T)
            except ValueError:
                continue
            scene.set_configuration(q)
            corners = scene.target_corners()
            if all(_in_view(scene.project(corners, distorted=d), k) for d in (True, False)) and not (
                    scene.clutter and scene.occluded(scene.project(_outline_points(scene)), VIEW_MARGIN_PX).any()):
                return q
        raise RuntimeError(f"no start with the target in view after {attempts} draws")

    def place(self, robot, q0) -> None:
        """Put `robot` at q0 and restart the scenario."""
        if self.robot_is_scene:
            self.scene.set_configuration(q0)
            robot.reset()
        else:
            robot.point_move(q0)
        self.camera.restart()

    def desired_pose_now(self) -> np.ndarray:
        """The desired camera pose carried with the target as the last frame showed it (module doc)."""
        return self.camera.carried(self.desired_pose)

    def tracking_error(self, q) -> tuple[float, float]:
        """(position error mm, rotation error deg) of the camera at joint angles q against
        `desired_pose_now` (the camera pose from the arm model's FK and the scene's mount)."""
        T = self.scene.arm.fk(np.asarray(q, float)) @ self.scene.hand_eye
        pos, rot, _ = pose_errors(T, self.desired_pose_now())
        return pos, rot

    def outcome(self, q) -> dict:
        """Ground truth at joint angles q: camera pose errors against the desired pose (carried with a
        moving target)."""
        self.scene.set_configuration(q)
        pos, rot, tilt = pose_errors(self.scene.camera_pose(), self.desired_pose_now())
        return {"position_error_mm": pos, "rotation_error_deg": rot, "tilt_deg": tilt}
