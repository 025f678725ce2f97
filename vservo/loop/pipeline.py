"""One eye-in-hand servo iteration, and the loop that runs it live (HAL robot) or offline (frames).

One iteration (`ServoPipeline.step`), the data flow of DESIGN.md:

1. features  extract_features(image), or target.measure(image)  (normalized moments, corners; a
             `vservo.vision.targets.Target` given to the pipeline acquires then tracks its target); α
             unwrapped across frames modulo π (`AlphaTracker`), or, for a target whose orientation is
             known over the whole turn (not centrally symmetric, or a tag: the law's `Alpha.turn`),
             α* + its rotation from the desired view, unwrapped over whole turns
2. control   v_c = −K L̂⁻¹ (s − s*)                           (camera body twist, `vservo.vision.control`,
                                                               for the set `settings.features`)
             − L̂⁻¹ d_k with `settings.feedforward`           (the target's motion fed forward, d_k the filtered
                                                               estimate of ∂e/∂t, `FeedForward`)
3. frames    V_f = Ad(T_flange_camera) v_c                    (flange body twist)
             V_b = [R v_f; R ω_f], R = R_base_flange(q)       (flange twist in the base frame, FK of q)
4. resolver  task "pose" (default):  e = [v_b·dt; ω_b·dt + K·dt·φ_tilt]   (6-D base-frame step)
             task "position":        e = [v_b·dt, ω_z,tool·dt]    (the paper's 3-D task + tool roll)
             dq = resolver.solve(q, e),  q_target = q + dq

Why e = twist·dt: the resolvers take a Cartesian *step* (metres, radians) and the servo law
gives a *velocity*; over one control period dt the first-order displacement of the flange is
V_b·dt, so the step handed to the resolver is exactly the motion the law asks for in one
period.  The product K·dt (gain × period) is then the fraction of the feature error removed
per iteration.

Feature sets (`vservo.vision.visual_features`): "moments" (default, Tahri & Chaumette's
[x_n, y_n, a_n, s_x, s_y, α]) and "points" (the 4 corners) control all six axes, so ω_x, ω_y
come from the law and the camera's tilt is servoed away; they need the pose task (the
position task cannot execute ω_x, ω_y).  "paper" ([x_g, y_g, a, α], the paper's 4-DOF law)
has ω_x = ω_y = 0 in v_c.  With the pose task that zero is a command: the resolver (the
pose-task critic, on all n joints with the 6×n Jacobian) is asked for no tilt, and, for this
set only, a tilt hold keeps the optical axis where it was at the start of the run:
φ_tilt = angle·(z × z_ref)/|z × z_ref| is the rotation taking the current flange axis z back
to z_ref (FK of the first q), removed at the servo's rotational rate K_ωz·dt.  Without the
hold, the tilt that any non-deadbeat resolver lets in through its coupling (the critic's
J W is not diagonal) would accumulate.  With the position task only the tool roll
ω_z,tool = ω_f[2] joins the 3-D step and the tilt is left to the redundancy resolution,
where it drifts (measured: median 1.7°, up to 3.9° over 50 starts, enough to miss a
0.5° / 1 mm final pose though the features converge).

A lost target (invalid features) gives v_c = 0, hence dq = 0 (the arm holds still).

The feed-forward's executed twist: with q given at frames k−1 and k, the camera twist over the period is
taken from FK and the hand–eye mount, T_c = T_base_tip(q)·T_tip_camera:

    ξ_{k−1} = [R_{k−1}ᵀ (p_k − p_{k−1});  log(R_{k−1}ᵀ R_k)] / dt      (camera body axes at k−1)

(what the arm did, clamps and velocity limits included); without q the law uses the twist it commanded.

Records: `error` is [Δx_g, Δy_g, Δa, Δα] for every set (what `converged` and the recordings'
fields mean), `feature_error` the set's own e = s − s*.  `converged(rec, tolerances)` judges
a record by the set's criterion (`FeatureSet.converged`).  A sequence that records no
feature set was made with the paper's (`recorded_settings`).

`vservo.loop.servo.Servo` runs iterations against a robot and a camera (or offline on recorded
frames) and adds the time of the stages it owns, grab and hal, to each `IterationRecord`.
"""
from __future__ import annotations

import logging
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from rigmodel.camera import CameraIntrinsics
from rigmodel.frames import adjoint, check_transform, flange_twist_to_base
from rigmodel.kinematics import rotation_log
from rigmodel.robots import load_arm
from vservo.resolution.resolver import make_resolver
from vservo.settings import DEFAULTS, RECORDED_FEATURES, TASKS, ServoSettings
from vservo.vision.control import FeedForward, ServoLaw, VisualServoLaw
from vservo.vision.features import AlphaTracker, Features, extract_features
from vservo.vision.visual_features import EXTRACTION

if TYPE_CHECKING:
    from rigmodel.arm import ArmModel
    from vservo.vision.targets import Target

logger = logging.getLogger(__name__)

STAGES = ("grab", "features", "control", "resolver", "hal")
MOMENT_ORDER = 5  # of the desired view: enough for every feature set's interaction matrix


def recorded_settings(settings: dict) -> dict:
    """The settings a recording was made with: its own, the paper's feature set if it names none
    (`vservo.settings.RECORDED_FEATURES`)."""
    return {"features": RECORDED_FEATURES, **settings}


@dataclass
class IterationRecord:
    """What one iteration saw and commanded.  Arrays are None where they could not be formed
    (no q: no base twist, step or joint target)."""

    index: int
    features: Features
    valid: bool
    reason: str
    error: np.ndarray            # [Δx_g, Δy_g, Δa, Δα] (4,), NaN when lost
    v_c: np.ndarray              # camera body twist (6,)
    saturated: bool
    feature_error: np.ndarray | None = None  # the feature set's e = s − s*, NaN when lost
    ambiguous: bool = False               # the run's start was a near half turn (visual_features)
    q: np.ndarray | None = None           # joint angles the step was resolved at (n,)
    twist_base: np.ndarray | None = None  # flange twist in the base frame (6,)
    step: np.ndarray | None = None        # resolver input: (6,) pose task, (4,) position task
    dq: np.ndarray | None = None          # joint step (n,)
    q_target: np.ndarray | None = None    # q + dq
    violations: int = 0                   # joints the resolver clamped at a limit
    timings: dict[str, float] = field(default_factory=dict)  # stage → seconds


class _TurnTracker:
    """Unwraps an angle defined modulo 2π across frames (AlphaTracker's rule over whole turns): each output
    is θ + 2kπ, k making it nearest the previous output."""

    def __init__(self):
        self._last: float | None = None

    def update(self, angle: float) -> float:
        if self._last is not None:
            angle += 2 * math.pi * round((self._last - angle) / (2 * math.pi))
        self._last = angle
        return angle


class ServoPipeline:
    """image (+ q) → features → v_c → base twist → resolver step → q target (module docstring).

    `arm` (default: the resolver's, else `load_arm("powercube")`) gives the flange (tip) pose of q, its n
    joints and, through the resolver, their limits; `hand_eye` (default the arm's mount) T_tip_camera."""

    def __init__(self, law: ServoLaw, intrinsics: CameraIntrinsics, resolver=None, *, dt: float = DEFAULTS.dt,
                 hand_eye=None, arm: ArmModel | None = None, polarity: str = DEFAULTS.polarity,
                 task: str = DEFAULTS.task, target: Target | None = None):
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"control period dt must be a positive number of seconds, got {dt}")
        self.law, self.intrinsics, self.resolver = law, intrinsics, resolver
        self.dt = float(dt)
        self.arm = arm or (resolver.arm if resolver is not None else load_arm("powercube"))
        self.hand_eye = check_transform(self.arm.hand_eye if hand_eye is None else hand_eye,
                                        "hand-eye transform T_flange_camera")
        self._flange_from_camera = adjoint(self.hand_eye)  # Ad(T_flange_camera), constant
        self.polarity = polarity
        self.target = target
        self.desired_roi = None  # where s* was acquired in the desired image, when not the whole of it
        if task not in TASKS:
            raise ValueError(f"servo task {task!r}: choose one of {', '.join(TASKS)}")
        if task == "position" and not law.tilt_hold:
            raise ValueError(f"feature set {law.feature_set!r} commands ω_x, ω_y, which the position task "
                             f"cannot execute: use task 'pose' (or the feature set 'paper')")
        self.task = task
        self.reset()

    def reset(self) -> None:
        """Start a new run: α is tracked afresh, the law's α branch and corner matching are set by the
        next valid frame, the next q with a step sets the tilt-hold reference, and a `target` acquires
        again."""
        self._axis_reference = None
        self._camera_pose = None  # T_base_camera at the last q, for the feed-forward's executed twist
        if self.target is not None:
            self.target.reset()
        self._alpha, self._turns = AlphaTracker(), _TurnTracker()
        self.law.reset()
        self._warned = False

    def converged(self, rec: IterationRecord, tolerances) -> bool:
        """The record within `tolerances` (centroid_px, area, alpha_deg) by the feature set's criterion."""
        return rec.valid and self.law.features.converged(rec.error, rec.feature_error, tolerances, self.intrinsics)

    def _tilt_correction(self, axis) -> np.ndarray:
        """φ_tilt: the rotation vector (base frame) taking the flange axis back to its reference."""
        if self._axis_reference is None:
            self._axis_reference = axis.copy()
        cross = np.cross(axis, self._axis_reference)
        sin = np.linalg.norm(cross)
        if sin < 1e-15:
            return np.zeros(3)
        return math.atan2(sin, float(axis @ self._axis_reference)) / sin * cross

    def _executed_twist(self, q) -> np.ndarray | None:
        """ξ_{k−1} (module docstring) from the previous q to `q`, or None (no feed-forward, no q, or the
        first q of the run)."""
        if self.law.feedforward is None or q is None:
            return None
        T, previous = self.arm.fk(q) @ self.hand_eye, self._camera_pose
        self._camera_pose = T
        if previous is None:
            return None
        R = previous[:3, :3]
        return np.concatenate([R.T @ (T[:3, 3] - previous[:3, 3]), rotation_log(R.T @ T[:3, :3])]) / self.dt

    def step(self, image, q=None) -> IterationRecord:
        """One iteration on `image`; with q (n,) and a resolver, also the base twist and joint step."""
        if q is not None:
            q = np.array(q, dtype=float)
            if q.shape != (self.arm.n,):
                raise ValueError(f"joint positions must have {self.arm.n} entries (arm {self.arm.name!r}), "
                                 f"got shape {q.shape}")
        t0 = time.perf_counter()
        if self.target is None:
            f = extract_features(image, self.intrinsics, polarity=self.polarity, order=self.law.order, corners=True,
                                 weights=self.law.weights)
        else:
            f = self.target.measure(image, self.intrinsics, order=self.law.order, corners=True,
                                    weights=self.law.weights)
        alpha = getattr(self.law.features, "alpha", None)  # the pose law has none
        theta = alpha.turn(f) if f.valid and alpha is not None else None
        if theta is not None:  # a full-turn target: α* + its rotation, unwrapped over whole turns
            f = replace(f, alpha=self._turns.update(alpha.s_star[0] + theta))
        elif f.valid:  # α is an axis (mod π): unwrapped across frames, so records do not jump
            f = replace(f, alpha=self._alpha.update(f.alpha))
        t1 = time.perf_counter()
        out = self.law.compute(f, self._executed_twist(q))
        roll = self.law.features.roll
        rec = IterationRecord(0, f, out.valid, out.reason, out.moment_error, out.v_c, out.saturated,
                              feature_error=out.error, ambiguous=roll is not None and roll.ambiguous)
        if rec.ambiguous and not self._warned:
            logger.warning("the start is nearly a half turn about the optical axis from the desired pose "
                           "(camera roll %.1f°): servoing to the nearer of the two symmetric poses",
                           math.degrees(roll.phi))
            self._warned = True
        if q is not None:
            rec.q = q
            v_f = self._flange_from_camera @ out.v_c      # = camera_twist_to_flange(v_c, hand_eye)
            T_base_flange = self.arm.fk(rec.q)
            rec.twist_base = flange_twist_to_base(v_f, T_base_flange)
            if self.task == "pose":
                rec.step = rec.twist_base * self.dt
                if out.valid and self.law.tilt_hold:  # a lost target stops the arm, tilt hold included
                    rec.step[3:] += self.law.gain[5] * self.dt * self._tilt_correction(T_base_flange[:3, 2])
            else:
                rec.step = np.append(rec.twist_base[:3], v_f[5]) * self.dt
        t2 = time.perf_counter()
        if rec.step is not None and self.resolver is not None:
            rec.dq = self.resolver.solve(rec.q, rec.step)
            rec.violations = int(self.resolver.last_violations)
            rec.q_target = rec.q + rec.dq
        t3 = time.perf_counter()
        rec.timings = {"features": t1 - t0, "control": t2 - t1, "resolver": t3 - t2}
        return rec


def build_pipeline(settings: ServoSettings | Mapping, intrinsics: CameraIntrinsics, depth: float, *,
                   desired_image=None, desired_features: Features | None = None,
                   desired_roi=None) -> ServoPipeline:
    """The pipeline described by `settings` (a `ServoSettings`, or a dict of its fields for
    `ServoSettings.from_dict`: missing ones take the defaults, unknown ones are refused), its s* from
    `desired_features` or the features of `desired_image`, taken at depth Z* = `depth`.

    The target (`settings.target`): None is today's untracked region (`extract_features` on every frame,
    the desired image's too); a spec is measured in the desired image by a target of its own (acquired in
    `desired_roi` when given, else in `settings.roi`, else the only candidate), and the run's
    `vservo.vision.targets.Target` (`parse_target(spec, roi=settings.roi, tag_size=…, reference=s*)`) acquires from
    the ROI or by matching s*, then tracks.  A tag seen with its size gives its pose: Z* is then the tag's
    depth at the desired pose, T_cd_o[2, 3], not `depth`.  The law (`settings.law`): "ibvs", the image law
    on `settings.features` (`VisualServoLaw`); "pbvs", `PoseServoLaw.from_features(s*)` on the tag's pose.
    `settings.feedforward` gives the image law a `FeedForward` at the period dt (the target's motion fed forward);
    `settings.secondary` the resolver's null-space objective (`vservo.resolution.secondary`), `settings.critic_step`
    the critic's step (None: its file's).

    The arm is the settings' (`ServoSettings.arm()`: --robot, --base-link, --tip-link), handed to the
    resolver and the pipeline; the camera mount is `settings.hand_eye_matrix()` (the arm's unless given).
    The same settings rebuild the same pipeline: `vservo servo --record` stores them (the robot too) in the
    sequence and `vservo replay` rebuilds from them (through `recorded_settings`)."""
    cfg = settings if isinstance(settings, ServoSettings) else ServoSettings.from_dict(settings)
    weights = EXTRACTION[cfg.features]["weights"]
    if cfg.target is not None:
        from vservo.vision.targets import check_roi, parse_target
        for roi in (cfg.roi, desired_roi):
            if roi is not None:
                check_roi(roi, intrinsics.width, intrinsics.height)
    if desired_features is None:
        if desired_image is None:
            raise ValueError("build_pipeline: give a desired image or desired features")
        if cfg.target is None:
            desired_features = extract_features(desired_image, intrinsics, polarity=cfg.polarity, order=MOMENT_ORDER,
                                                corners=True, weights=weights)
        else:
            finder = parse_target(cfg.target, roi=cfg.roi if desired_roi is None else desired_roi,
                                  tag_size=cfg.tag_size)
            desired_features = finder.measure(desired_image, intrinsics, order=MOMENT_ORDER, corners=True,
                                              weights=weights)
        if not desired_features.valid:
            raise ValueError(f"desired image: no usable target ({desired_features.reason})")
    if desired_features.T_camera_target is not None:
        depth = float(np.asarray(desired_features.T_camera_target, float)[2, 3])
    if cfg.law == "pbvs":
        from vservo.vision.pbvs import PoseServoLaw
        law = PoseServoLaw.from_features(desired_features, gain=cfg.gain, max_linear=cfg.max_linear,
                                         max_angular=cfg.max_angular)
    else:
        law = VisualServoLaw(desired_features, depth, gain=cfg.gain, interaction=cfg.interaction,
                             max_linear=cfg.max_linear, max_angular=cfg.max_angular, feature_set=cfg.features,
                             feedforward=FeedForward(cfg.dt) if cfg.feedforward else None)
    target = None if cfg.target is None else parse_target(cfg.target, roi=cfg.roi, tag_size=cfg.tag_size,
                                                          reference=desired_features)
    arm = cfg.arm()
    step = {} if cfg.critic_step is None else {"step": cfg.critic_step}
    resolver = make_resolver(cfg.resolver, critic_path=cfg.critic, arm=arm, task=cfg.task, secondary=cfg.secondary,
                             **step)
    pipeline = ServoPipeline(law, intrinsics, resolver, dt=cfg.dt, hand_eye=cfg.hand_eye_matrix(), arm=arm,
                             polarity=cfg.polarity, task=cfg.task, target=target)
    pipeline.desired_roi = None if desired_roi is None or cfg.target is None else tuple(desired_roi)
    return pipeline
