"""`vservo servo`: closed-loop eye-in-hand servoing — simulator trials, or one live servo.

With `--camera sim` (the default) the run is the paper's experiment in the simulator: the
desired pose is `--depth` above the target (image plane parallel to it), s* is rendered
there, and each trial starts from a random pose around it (`hal.sim.trials`): ±`--start-offset`
per camera axis, ±`--start-roll` about the optical axis, tilted up to `--start-tilt`.  The
robot is the simulator itself (`--backend sim`) or a CAN chain (`--backend powercube|cia402`)
driven to each start and then servoed, the simulated camera rendering the chain's joint
angles (hardware in the loop; `--interface virtual` starts an emulated chain in-process).
The arm is `--robot NAME|FILE.urdf` (`--base-link`, `--tip-link`; default the PowerCube): the
simulator loads its URDF, mounts the camera on its tip by its hand–eye transform and puts the target
where the model says, the starts drawn around the desired pose above it (reached from the arm's home).

    success ⇔ features converged and the camera within 1 mm and 0.5° of the desired pose

An `--intrinsics` with lens distortion describes the simulated camera too: the scene renders that
lens (its pinhole render remapped through the distortion, `hal.sim.scene`) and the pipeline
undistorts each frame, as it does a real camera's.  A frame without a usable target is counted as
lost, and the summary says in how many frames and why.

Targets (`vservo.settings`: `--target SPEC`, `--roi X,Y,W,H`, `--tag-size M`, `--law ibvs|pbvs`): by default
the dark region is found anew in every frame (today's); a spec (region, dots, apriltag, aruco) is acquired
once — in the ROI, else by matching s* — then tracked; a tag is servoed on its 4 corners (the points set)
with the image law, or on its pose with `--law pbvs`, Z* then being the tag's depth.  In the simulator the
scene shows the tag `--target` names; every target is drawn at exact pixel coverage (`--render exact`, the
default; `--render supersampled` is the former render, pybullet's, 4× supersampled for a 6-DOF set), and
`--scenario clutter` tracks the region (its desired-image target taken in the box the scene projects,
`SimTrials.desired_roi`; each start acquires it by matching s*).

A moving target (`--scenario moving`, `hal.sim.target_path`): the target goes round a closed lap in the
table plane at `--target-speed` m/s, its heading swinging about its normal at up to `--target-turn` °/s, and
each trial tracks it for `--duration` s (duration/dt iterations; it does not stop at convergence; one trial
unless --trials).  The summary adds `tracking` (median and p95 of the centroid, area and α errors and of the
camera's pose error to the desired pose carried with the target, from the 5th second on, half-way in a
shorter run), `min_joint_margin_rad`, `min_manipulability`, `joints_clamped` and `rss_mb`
(`vservo.loop.servo.run_metrics`); a progress line every `PROGRESS_EVERY_S` s of the run; `--plot` draws
the long run (joint margins, manipulability, tracking errors over time).  A tracking trial succeeds when it
lasted its duration with the target seen in every frame.  `--feedforward` feeds the target's motion forward
in the image law (`vservo.vision.control.FeedForward`); `--secondary limits|manipulability|posture` gives the
resolver an objective in the null space of the task (`vservo.resolution.secondary`), recorded in the settings.

With a live camera (`--camera INDEX|PATH|URL`) the run is one servo from wherever the arm
is, towards s* from `--desired IMAGE` taken at depth `--depth`, until the features converge
or `--max-iter`.

Exit status: 0 when every run succeeded (simulator trials: converged and within the pose
tolerance; a live servo: converged), 1 when one did not, or when a fault ended the run after the
first motion (the move to the first start counts); 2 for bad usage or a refusal before any motion
(the error escapes to `vservo.cli.main`); 128 + the signal for SIGINT, SIGTERM.

Safety: on any interface but `virtual` the arm is shown and confirmation asked unless
`--yes`; `--dry-run` runs camera, features, law and resolver and logs the joint targets
without sending one motion command (in trial mode on a chain, each trial's loop sees its random
start instead: `run_trial`); every way out (Ctrl-C, SIGTERM, an exception, a lost camera or bus)
halts the arm first, says why, prints the summary so far and exits non-zero; recordings and CAN
logs are closed complete.  The run cut short is left out of the trials and their medians and
listed apart ("1 trial incomplete (interrupted), not counted"; JSON "incomplete").

Defaults are stated once: the pipeline's flags (--gain, --dt, --resolver, --task, --features) take
theirs from `vservo.settings.DEFAULTS` and are checked by `ServoSettings` (`servo_settings`, naming
the flag); the simulator-trial flags default to None, so a live servo can refuse those typed, and
are filled from `TRIAL_DEFAULTS`.

Scale-out (`--workers N`, `--ray ADDRESS`; simulator trials only — a real arm is one arm): trial i
runs in a worker process with its own DIRECT scene (`SimTrialJob`), and since every trial draws its
start and image noise from streams seeded by (seed, i) (`hal.sim.trials`), the per-trial results and
the summary are those of the serial run (timings aside).  `--record DIR` is written by the workers
(DIR/trial_NNN each); `--video`, `--plot` and `--gui` show the runs from this process and are
refused with workers.  A stop signal ends the workers.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import math
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from rigmodel import DEFAULT_ARM
from vservo.cli import add_json_flag
from vservo.cli_types import SECONDARY_HELP, finite_float, output_folder, output_path, seed
from vservo.cli_types import add_robot_arguments as add_arm_arguments
from vservo.cli_types import add_target_arguments as _target_arguments
from vservo.commands.rig_options import add_robot_arguments, check_robot_arguments
from vservo.parallel import add_scaleout_flags
from vservo.settings import (
    CRITIC_STEPS,
    DEFAULTS,
    FEATURE_SETS,
    LAWS,
    RESOLVERS,
    SECONDARIES,
    TAG_FEATURES,
    TASKS,
    ServoSettings,
    SettingsError,
)

if TYPE_CHECKING:  # the loop (numpy, the pipeline) is imported when a run starts
    from vservo.loop.servo import Servo

logger = logging.getLogger(__name__)

TOL_POSITION_MM, TOL_ROTATION_DEG = 1.0, 0.5
DEFAULT_DEPTH = 0.10
SCENARIOS_HELP = {"clean": "the rendered view", "effects": "noise, blur, a lighting change",
                  "dropout": "the target lost for 4 frames",
                  "clutter": "a textured table, look-alike distractors, a tool in view, a light gradient: the "
                             "target is tracked (region:dark unless --target)",
                  "moving": "the target goes round a closed lap (--target-speed, --target-turn) and is tracked for "
                            "--duration"}
SCENARIO_NAMES = tuple(SCENARIOS_HELP)
#: The supersampling of `--render supersampled` for a 6-DOF set (the paper's set: 1, the aliased render).
SIX_DOF_SUPERSAMPLE = 4
#: Consecutive converged frames that end a run: the paper's one in the simulator, three on a live camera.
SIM_SETTLE, LIVE_SETTLE = 1, 3
#: How the summary names a run cut short by a stop signal.
STOP_WORDS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}
#: The simulator-trial options and their defaults.  Their flags default to None, so that what the user
#: typed is known (a live servo refuses them); the start bounds are `hal.sim.trials.StartDistribution`'s
#: defaults (tests/test_settings.py checks), used when a flag is not given.
TRIAL_DEFAULTS = {"trials": 5, "scenario": "clean", "start_offset": 0.03, "start_roll": 20.0, "start_tilt": 0.0}
START_FIELDS = {"start_offset": "offset", "start_roll": "roll_deg", "start_tilt": "tilt_deg"}
#: The moving target's options (`--scenario moving` only; their flags default to None) and their defaults.
MOVING_DEFAULTS = {"target_speed": 0.02, "target_turn": 5.0, "duration": 60.0}
MOVING_HELP = {"target_speed": ("M/S", "the target's speed along its lap"),
               "target_turn": ("DEG/S", "the target's peak turn rate about its normal"),
               "duration": ("S", "how long each trial tracks the target")}
MAX_DURATION_S = 86_400.0
PROGRESS_EVERY_S = 30.0  # s of a tracking run between its progress lines
DEFAULT_MAX_ITER = 100
#: The flag of each `ServoSettings` field the command sets.
SETTINGS_FLAGS = {"gain": "--gain", "dt": "--dt", "resolver": "--resolver", "critic": "--critic", "task": "--task",
                  "features": "--features", "hand_eye": "--hand-eye", "target": "--target", "roi": "--roi",
                  "tag_size": "--tag-size", "law": "--law", "robot": "--robot", "base_link": "--base-link",
                  "tip_link": "--tip-link", "feedforward": "--feedforward", "secondary": "--secondary",
                  "critic_step": "--critic-step"}
#: The simulator's target looks besides tags (`hal.sim.shapes.SHAPES`; tests/test_integration_targets_cli.py checks).
SCENE_TARGETS = ("rectangle", "arrow")
RENDERS_HELP = {"exact": "the target drawn at exact pixel coverage over an unsupersampled render of the rest "
                         "(hal.sim.coverage)",
                "supersampled": "the former render: pybullet draws the target too, 4× supersampled for a 6-DOF "
                                "set, aliased for the paper's"}
RENDERS = tuple(RENDERS_HELP)
DEFAULT_RENDER = "exact"
LAWS_HELP = {"ibvs": "the image law on --features", "pbvs": "position-based, on a tag's pose (--target apriltag:… "
                                                            "or aruco:… with --tag-size)"}
FEATURES_HELP = {"moments": "Tahri & Chaumette's 6-DOF set, the simulator then renders anti-aliased",
                 "paper": "x_g, y_g, a, α: the paper's 4-DOF law, without ω_x, ω_y",
                 "points": "the 4 corners, IBVS"}
TASKS_HELP = {"pose": "the camera twist as a 6-D step on all the arm's joints: a 6-DOF feature set servoes the tilt "
                      "away, with --features paper the tilt of the start is held",
              "position": "the paper's 3-D step + tool roll, --features paper only"}
#: Integer and real options with their accepted ranges: [low, high] for integers, (low, high] for reals.
INT_RANGES = {"trials": (1, 10_000), "max_iter": (1, 100_000), "settle": (1, 1_000)}
REAL_RANGES = {"depth": (1e-3, 100.0), "camera_timeout": (1e-3, 60.0)}


def _choices_help(texts: dict, default: str) -> str:
    return "; ".join(f"{name} ({text}{'; default' if name == default else ''})" for name, text in texts.items())


def register(sub):
    p = sub.add_parser("servo", help="closed-loop eye-in-hand servoing (simulator trials or a live camera)")
    add_robot_arguments(p)
    add_arm_arguments(p.add_argument_group("arm"))
    c = p.add_argument_group("camera and target")
    c.add_argument("--camera", default="sim", metavar="sim|INDEX|PATH|URL",
                   help="sim (default: the simulator's camera, random-start trials), or a live source: "
                        "device index, video file, stream URL (one servo from the current pose)")
    c.add_argument("--intrinsics", metavar="FILE|fx,fy,cx,cy",
                   help="camera intrinsics: OpenCV FileStorage YAML/XML or ROS camera_info YAML, or fx,fy,cx,cy "
                        "(with --camera sim the simulator renders the lens distortion it states)")
    c.add_argument("--hand-eye", metavar="FILE", help='JSON {"T_flange_camera": 4×4} (default: the built-in mount)')
    c.add_argument("--desired", metavar="IMAGE", help="live camera: the image seen at the desired pose (s*)")
    c.add_argument("--depth", type=finite_float, default=DEFAULT_DEPTH,
                   help=f"distance of the target at the desired pose, m (default {DEFAULT_DEPTH})")
    add_target_arguments(c)
    c.add_argument("--camera-timeout", type=finite_float, default=1.0,
                   help="live camera: seconds without a fresh frame before the camera counts as lost (default 1)")
    d = TRIAL_DEFAULTS
    t = p.add_argument_group("simulator trials (--camera sim)")
    t.add_argument("--trials", type=int, help=f"random starts (default {d['trials']})")
    t.add_argument("--seed", type=seed, default=0, help="random seed of the starts and image noise (default 0)")
    t.add_argument("--scenario", choices=SCENARIO_NAMES, help=_choices_help(SCENARIOS_HELP, d["scenario"]))
    t.add_argument("--start-offset", type=finite_float, metavar="M",
                   help=f"start position ± M per camera axis (default {d['start_offset']:g})")
    t.add_argument("--start-roll", type=finite_float, metavar="DEG",
                   help=f"start rotation ± DEG about the optical axis (default {d['start_roll']:g})")
    t.add_argument("--start-tilt", type=finite_float, metavar="DEG",
                   help=f"start tilt up to DEG about a random axis in the image plane (default {d['start_tilt']:g})")
    for name, (metavar, text) in MOVING_HELP.items():
        t.add_argument(f"--{name.replace('_', '-')}", type=finite_float, metavar=metavar,
                       help=f"--scenario moving: {text} (default {MOVING_DEFAULTS[name]:g})")
    t.add_argument("--render", choices=RENDERS,
                   help="the simulator's render of the target: " + _choices_help(RENDERS_HELP, DEFAULT_RENDER))
    t.add_argument("--scene-target", choices=SCENE_TARGETS,
                   help="the simulator's target: rectangle (default; a tag when --target names one) or arrow "
                        "(not centrally symmetric: servoed over the whole turn)")
    add_scaleout_flags(p)
    s = p.add_argument_group("servo")
    s.add_argument("--max-iter", type=int, help=f"iterations per run (default {DEFAULT_MAX_ITER}; a moving "
                                                "target's run lasts --duration)")
    s.add_argument("--settle", type=int, metavar="N",
                   help=f"stop after N consecutive converged frames (default {SIM_SETTLE} for simulator trials, "
                        f"{LIVE_SETTLE} for a live camera, whose noise can make one frame look converged)")
    s.add_argument("--resolver", choices=RESOLVERS, default=DEFAULTS.resolver,
                   help=f"joint resolver (default {DEFAULTS.resolver})")
    s.add_argument("--critic", metavar="F.npz", help="critic file (default: the shipped one for the task)")
    s.add_argument("--secondary", choices=SECONDARIES, default=DEFAULTS.secondary, help=SECONDARY_HELP)
    s.add_argument("--critic-step", choices=CRITIC_STEPS,
                   help="how the critic forms its step from λ̂ (default: what its file names; the PowerCube's: plain, "
                        "any other arm's: steered, which hands a joint nearing its limit's share to the others)")
    s.add_argument("--task", choices=TASKS, default=DEFAULTS.task, help=_choices_help(TASKS_HELP, DEFAULTS.task))
    s.add_argument("--features", choices=FEATURE_SETS,
                   help="visual features: " + _choices_help(FEATURES_HELP, DEFAULTS.features)
                        + f" ({TAG_FEATURES} for a tag target)")
    s.add_argument("--law", choices=LAWS, default=DEFAULTS.law, help=_choices_help(LAWS_HELP, DEFAULTS.law))
    s.add_argument("--gain", type=finite_float, default=DEFAULTS.gain,
                   help=f"servo gain K, 1/s (default {DEFAULTS.gain:g})")
    s.add_argument("--dt", type=finite_float, default=DEFAULTS.dt, help=f"control period, s (default {DEFAULTS.dt:g})")
    s.add_argument("--feedforward", action="store_true",
                   help="feed the target's own motion forward in the image law (a filtered estimate of ∂e/∂t; "
                        "not with --law pbvs)")
    s.add_argument("--dry-run", action="store_true",
                   help="compute and log the joint targets without sending one motion command")
    o = p.add_argument_group("output")
    o.add_argument("--record", type=output_folder(), metavar="DIR", help="write each run as a vservo-sequence/1 "
                   "(DIR itself for one run, DIR/trial_NNN for several)")
    o.add_argument("--force", action="store_true", help="overwrite existing outputs (--record, --plot, --video)")
    o.add_argument("--plot", type=output_path((".png", ".pdf", ".svg")), metavar="F.png",
                   help="feature errors and joint velocities of the first run (a moving target's: joint margins, "
                        "manipulability and tracking errors over time)")
    o.add_argument("--video", type=output_path((".mp4", ".avi")), metavar="F.mp4",
                   help="annotated camera video of every run (contours, centroid path, errors; in the simulator "
                        "beside a third-person view of the arm)")
    o.add_argument("--profile", action="store_true", help="time per stage of an iteration")
    add_json_flag(o)
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------- checks
def check_arguments(args) -> None:
    """Every option by its meaning, before anything is opened (the pipeline's settings are checked by
    `servo_settings`); fills the defaults that depend on the camera (--settle, the trial options)."""
    check_robot_arguments(args)
    _check_mode(args)
    _check_moving(args)
    _check_ranges(args)
    _check_scale_out(args)


def _check_mode(args) -> None:
    """A live servo takes --desired and none of the trial options; simulator trials take no --desired
    and their start bounds within `hal.sim.trials.START_BOUNDS`.  Fills --settle and --trials/--scenario."""
    live = args.camera != "sim"
    typed = [name for name in (*TRIAL_DEFAULTS, "scene_target", "render") if getattr(args, name) is not None]
    if live:
        if args.desired is None:
            raise ValueError("a live camera needs --desired IMAGE (the view at the desired pose) and --depth")
        if typed:
            raise ValueError(f"--{typed[0].replace('_', '-')} applies to simulator trials (--camera sim) only")
    elif args.desired is not None:
        raise ValueError("--desired is for a live camera; the simulator renders s* at the desired pose")
    else:
        _check_start_bounds(args, [name for name in typed if name in START_FIELDS])
        if args.scene_target is not None and _is_tag(args.target):
            raise ValueError(f"--scene-target {args.scene_target}: the scene shows the tag --target {args.target} "
                             f"names; give one of them")
    if args.settle is None:
        args.settle = LIVE_SETTLE if live else SIM_SETTLE
    moving = args.scenario == "moving"
    for name in ("trials", "scenario"):  # a live servo is one run of the rendered view, a tracking run one trial
        if getattr(args, name) is None:
            setattr(args, name, 1 if (live or moving) and name == "trials" else TRIAL_DEFAULTS[name])


def _check_moving(args) -> None:
    """--target-speed, --target-turn, --duration only with --scenario moving, by meaning (the lap a
    `hal.sim.target_path.TargetPath` can make, iterations = duration/dt within --max-iter's range); they
    and --max-iter are filled: a tracking run lasts duration/dt iterations, any other `DEFAULT_MAX_ITER`."""
    given = [name for name in MOVING_DEFAULTS if getattr(args, name) is not None]
    if args.scenario != "moving":
        if given:
            raise ValueError(f"--{given[0].replace('_', '-')} applies to --scenario moving only")
        args.max_iter = DEFAULT_MAX_ITER if args.max_iter is None else args.max_iter
        return
    if args.max_iter is not None:
        raise ValueError("--max-iter: a moving target's run lasts --duration S (iterations = duration/dt)")
    for name, value in MOVING_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    from hal.sim.target_path import MAX_SPEED, MAX_TURN_DEG, TargetPath
    if not 0 < args.target_speed <= MAX_SPEED:
        raise ValueError(f"--target-speed must be in (0, {MAX_SPEED:g}] m/s (a faster target outruns the camera), "
                         f"got {args.target_speed}")
    if not 0 <= args.target_turn <= MAX_TURN_DEG:
        raise ValueError(f"--target-turn must be in [0, {MAX_TURN_DEG:g}] °/s, got {args.target_turn}")
    try:
        TargetPath(args.target_speed, args.target_turn)
    except ValueError as exc:
        raise ValueError(f"--target-speed {args.target_speed:g}, --target-turn {args.target_turn:g}: {exc}") from None
    if not 0 < args.duration <= MAX_DURATION_S:
        raise ValueError(f"--duration must be in (0, {MAX_DURATION_S:g}] s, got {args.duration}")
    if not args.dt > 0:
        return  # --dt is refused with the pipeline's settings
    args.max_iter = max(1, round(args.duration / args.dt))
    high = INT_RANGES["max_iter"][1]
    if args.max_iter > high:
        raise ValueError(f"--duration {args.duration:g} s at --dt {args.dt:g} s is {args.max_iter} iterations: at "
                         f"most {high}")


def _check_start_bounds(args, given: list[str]) -> None:
    """The start options given, each within [0, `hal.sim.trials.START_BOUNDS`]."""
    if not given:
        return
    from hal.sim.trials import START_BOUNDS  # the simulator's (pybullet), only for its trials
    for name in given:
        bound, unit, value = START_BOUNDS[START_FIELDS[name]], "m" if name == "start_offset" else "°", getattr(args, name)
        if not 0.0 <= value <= bound:
            raise ValueError(f"--{name.replace('_', '-')} must be in [0, {bound:g}] {unit}, got {value}")


def _check_ranges(args) -> None:
    for name, (low, high) in INT_RANGES.items():
        if not low <= getattr(args, name) <= high:
            raise ValueError(f"--{name.replace('_', '-')} must be in {low}..{high}, got {getattr(args, name)}")
    for name, (low, high) in REAL_RANGES.items():
        if not low < getattr(args, name) <= high:
            raise ValueError(f"--{name.replace('_', '-')} must be in ({low:g}, {high:g}], got {getattr(args, name)}")


def _check_scale_out(args) -> None:
    """--workers/--ray run simulator trials side by side, each in its own process."""
    if args.workers <= 1 and args.ray is None:
        return
    if args.backend != "sim":
        raise ValueError(f"--workers/--ray run simulator trials side by side (--backend sim); --backend "
                         f"{args.backend} drives one arm: run it without them")
    if args.camera != "sim":
        raise ValueError("--workers/--ray run simulator trials (--camera sim), not a live servo")
    shown = [f for f, v in (("--video", args.video), ("--plot", args.plot), ("--gui", args.gui)) if v]
    if shown:
        raise ValueError(f"{shown[0]} shows the runs from this process: run it without --workers/--ray")


def add_target_arguments(group, *, law: bool = False) -> None:
    """`cli_types.add_target_arguments` for a servo (and --law with `law`), checked by `ServoSettings` when the
    command runs."""
    _target_arguments(group, absent="the dark region found anew in every frame")
    if law:
        group.add_argument("--law", choices=LAWS, default=DEFAULTS.law, help=_choices_help(LAWS_HELP, DEFAULTS.law))


def _is_tag(spec) -> bool:
    return isinstance(spec, str) and spec.strip().split(":")[0].lower() in ("apriltag", "aruco")


def run_target(args) -> str | None:
    """The target spec of the run: --target, else in the clutter scenario the dark region acquired then tracked
    (today's, found anew in every frame, would be lost among the distractors), else None (today's)."""
    if args.target is None and args.camera == "sim" and args.scenario == "clutter":
        return "region:dark"
    return args.target


def servo_settings(args, hand_eye) -> ServoSettings:
    """The pipeline's settings from the flags (the others at `DEFAULTS`), checked by meaning: a
    ValueError naming the flag; a critic is checked to be one that solves the task's step."""
    from vservo.resolution.resolver import load_critic, shipped_critic
    critic = None if args.critic is None else str(shipped_critic(args.critic).resolve())
    try:
        settings = dataclasses.replace(DEFAULTS, gain=args.gain, dt=args.dt, resolver=args.resolver, task=args.task,
                                       features=args.features, critic=critic, hand_eye=hand_eye,
                                       target=run_target(args), roi=args.roi, tag_size=args.tag_size, law=args.law,
                                       robot=args.robot, base_link=args.base_link, tip_link=args.tip_link,
                                       feedforward=args.feedforward, secondary=args.secondary,
                                       critic_step=args.critic_step)
    except SettingsError as exc:
        raise ValueError(f"{SETTINGS_FLAGS.get(exc.field, exc.field)} {exc.problem}") from None
    if settings.resolver == "critic":
        load_critic(args.critic, settings.task)  # the file exists, is a critic, and solves the task's step
    return settings


def _intrinsics_arg(text, width=None, height=None):
    from rigmodel.calibration_files import intrinsics_arg
    return intrinsics_arg(text, width, height)


# ---------------------------------------------------------------------------- recording
class Recorder:
    """`--record`: one vservo-sequence/1 per run; every run's file is closed complete, whatever happens."""

    def __init__(self, root, runs: int, intrinsics, depth: float, desired_image, meta: dict):
        self.root, self.runs, self.intrinsics, self.depth = Path(root), runs, intrinsics, depth
        self.desired_image, self.meta = desired_image, meta
        self.writer = None

    def start(self, i: int) -> None:
        from vservo.loop.sequence import SequenceWriter
        directory = self.root if self.runs == 1 else self.root / f"trial_{i:03d}"
        self.writer = SequenceWriter(directory, self.intrinsics, self.depth, desired_image=self.desired_image,
                                     meta={**self.meta, "trial": i})

    def add(self, rec, frame, dt: float) -> None:
        self.writer.add(frame.image, rec.index * dt, rec.q, valid=rec.valid, v_c=rec.v_c.tolist(),
                        dq=None if rec.dq is None else rec.dq.tolist())

    def finish(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


# ---------------------------------------------------------------------------- summary
def _long_run(results) -> dict:
    """What a tracking run adds to the summary (`vservo.loop.servo.run_metrics`), and the resident memory
    at the first run's start and the last one's end."""
    from vservo.loop.servo import run_metrics
    rss = {"start": results[0].rss_mb.get("start"), "end": results[-1].rss_mb.get("end")} if results else None
    return {**run_metrics(results), "rss_mb": rss}


def _trial_entry(i: int, result, truth: dict | None, *, tracking: bool = False) -> dict:
    """One run's line of the summary; a tracking run's (`tracking`) with its `_long_run` keys, a success
    when it lasted its duration with the target seen in every frame."""
    d = result.to_dict()
    t = {"trial": i, "iterations": d["iterations"], "converged": d["converged"], "stop_reason": d["stop_reason"],
         "centroid_error_px": d["centroid_error_px"], "area_error_pct": d["area_error_pct"],
         "alpha_error_deg": d["alpha_error_deg"], "lost_frames": d["lost_frames"], "lost_reasons": d["lost_reasons"],
         "limit_clamps": d["limit_clamps"], "scaled_steps": d["scaled_steps"],
         "joint_motion_rad": d["joint_motion_rad"], "measured_joint_motion_rad": d["measured_joint_motion_rad"]}
    if tracking:
        t.update(_long_run([result]))
    if truth is not None:
        t.update(truth)
        t["success"] = (d["stop_reason"] == "max_iter" and not d["lost_frames"] if tracking else
                        bool(d["converged"] and truth["position_error_mm"] < TOL_POSITION_MM
                             and truth["rotation_error_deg"] < TOL_ROTATION_DEG))
    return t


def summarize(args, trials: list[dict], results: list) -> dict:
    import numpy as np

    from vservo.loop.servo import timing_summary
    col = lambda k: np.array([t[k] for t in trials], float)  # noqa: E731
    loop_time = sum(r.loop_time for r in results)
    n_iter = sum(r.iterations for r in results)
    out = {"backend": args.backend, "robot": args.robot, "camera": args.camera, "resolver": args.resolver, "task": args.task,
           "features": args.features, "target": run_target(args), "law": args.law, "scenario": args.scenario,
           "seed": args.seed, "dry_run": args.dry_run, "feedforward": args.feedforward, "secondary": args.secondary,
           "critic_step": args.critic_step, "trials": len(trials),
           "converged": int(sum(t["converged"] for t in trials)),
           "median_iterations": float(np.median(col("iterations"))) if trials else None,
           "median_joint_motion_rad": float(np.median(col("joint_motion_rad"))) if trials else None,
           "iterations_per_s": n_iter / loop_time if loop_time > 0 else None, "per_trial": trials}
    if trials and "success" in trials[0]:
        out.update({"success": int(sum(t["success"] for t in trials)),
                    "final_position_error_mm": float(np.median(col("position_error_mm"))),
                    "final_rotation_error_deg": float(np.median(col("rotation_error_deg"))),
                    "max_position_error_mm": float(col("position_error_mm").max()),
                    "max_rotation_error_deg": float(col("rotation_error_deg").max()),
                    "median_tilt_deg": float(np.median(col("tilt_deg"))), "max_tilt_deg": float(col("tilt_deg").max())})
    else:
        out["success"] = out["converged"]
    if args.scenario == "moving":
        out.update({"target_speed": args.target_speed, "target_turn": args.target_turn, "duration_s": args.duration,
                    **_long_run(results)})
    timing = timing_summary(results, args.dt)
    if args.profile and timing["stage_ms"]:
        out["profile_ms"] = timing["stage_ms"]
    out.update({k: timing[k] for k in ("command_period_ms", "frame_to_command_ms") if timing[k] is not None})
    return out


def render_text(s: dict) -> str:
    target = "" if s.get("target") is None else f"target {s['target']}, "
    law = "" if s.get("law", "ibvs") == "ibvs" else f"law {s['law']}, "
    robot = "" if s.get("robot", DEFAULT_ARM) == DEFAULT_ARM else f" --robot {s['robot']}"
    ff = (", feed-forward" if s.get("feedforward") else "") + (
        "" if s.get("secondary", "none") == "none" else f", secondary {s['secondary']}")
    moving = (f" at {s['target_speed']:g} m/s, {s['target_turn']:g} °/s for {s['duration_s']:g} s"
              if "duration_s" in s else "")
    head = (f"vservo servo --backend {s['backend']}{robot} --camera {s['camera']} ({target}{law}features {s['features']}, "
            f"resolver "
            f"{s['resolver']}{ff}, scenario {s['scenario']}{moving}, seed {s['seed']}{', DRY RUN' if s['dry_run'] else ''})")
    lines = [head]
    if "duration_s" in s:
        lines += _long_run_lines(s)
    elif "final_position_error_mm" in s:
        lines += [f"  success {s['success']}/{s['trials']}  (features converged {s['converged']}/{s['trials']}; "
                  f"success = converged and camera within {TOL_POSITION_MM} mm, {TOL_ROTATION_DEG}°)",
                  f"  median iterations {s['median_iterations']:.0f}",
                  f"  final camera pose error: position median {s['final_position_error_mm']:.3f} mm "
                  f"(max {s['max_position_error_mm']:.3f}), rotation median {s['final_rotation_error_deg']:.3f}° "
                  f"(max {s['max_rotation_error_deg']:.3f}), of which tilt median {s['median_tilt_deg']:.3f}°"]
    else:
        for t in s["per_trial"]:
            errors = (f"centroid {t['centroid_error_px']:.3f} px, area {t['area_error_pct']:.3f} %, "
                      f"α {t['alpha_error_deg']:.3f}°" if math.isfinite(t["centroid_error_px"])
                      else "the target was never seen")
            lines.append(f"  {'CONVERGED' if t['converged'] else 'not converged'} after {t['iterations']} iterations "
                         f"({t['stop_reason']}): {errors}")
    lost = _lost_line(s["per_trial"] + s.get("incomplete", []))
    if lost:
        lines.append(lost)
    if s["camera"] == "sim" and not s["trials"]:
        lines.append("  no trial completed")
    for t in s.get("incomplete", ()):
        run = "trial" if s["camera"] == "sim" else "run"
        lines.append(f"  1 {run} incomplete ({t['why']}), not counted: {run} {t['trial'] + 1} stopped after "
                     f"{t['iterations']} iterations")
    if s.get("iterations_per_s"):
        lines.append(f"  {s['iterations_per_s']:.1f} iterations/s")
    if "command_period_ms" in s:
        cp, lat = s["command_period_ms"], s.get("frame_to_command_ms")
        lines.append(f"  command period median {cp['median']:.2f} ms (p99 jitter {cp['p99_jitter']:.2f} ms)"
                     + (f"; frame to command median {lat['median']:.2f} ms" if lat else ""))
    if "profile_ms" in s:
        lines.append("  per iteration (median ms): " + ", ".join(f"{k} {v:.2f}" for k, v in s["profile_ms"].items()))
    return "\n".join(lines)


def _spread_text(spread: dict | None, unit: str) -> str:
    return "n/a" if spread is None else f"median {spread['median']:.3g}{unit} (p95 {spread['p95']:.3g})"


def _long_run_lines(s: dict) -> list[str]:
    """A tracking run's summary lines: success, the tracking errors, the posture minima, the memory."""
    lines = [f"  success {s['success']}/{s['trials']}  (tracked for the whole {s['duration_s']:g} s with the target "
             f"in every frame)"]
    tr = s["tracking"]
    if tr is not None:
        lines += [f"  tracking from {tr['after_s']:g} s ({tr['iterations']} iterations): centroid "
                  f"{_spread_text(tr['centroid_px'], ' px')}, area {_spread_text(tr['area_pct'], ' %')}, "
                  f"α {_spread_text(tr['alpha_deg'], '°')}",
                  f"  camera pose error to the moving desired pose: {_spread_text(tr['camera_mm'], ' mm')}, "
                  f"{_spread_text(tr['camera_deg'], '°')}"]
    margin, w, rss = s["min_joint_margin_rad"], s["min_manipulability"], s["rss_mb"]
    lines.append(f"  smallest joint margin {'n/a' if margin is None else f'{margin:.3f} rad'}, smallest "
                 f"manipulability {'n/a' if w is None else f'{w:.4g}'}, joints clamped {s['joints_clamped']}"
                 + ("" if rss is None else f"; memory {rss['start']:.0f} → {rss['end']:.0f} MB"))
    return lines


def _tracking_progress(result, done: int, total: int, window: int, dt: float) -> None:
    """A tracking run's progress line: its time so far, the medians over the last `window` iterations,
    its posture minima and clamps, and its iterations per second over the window (the stages' time)."""
    import numpy as np

    from vservo.loop.servo import run_metrics
    tr = result.trace.arrays()
    last = slice(-window, None)
    centroid, camera = tr["errors"][last, 0], tr["camera"][last]
    busy = sum(sum(t.values()) for t in result.timings[-window:])
    metrics = run_metrics([result], after_s=0.0)
    med = lambda x: float(np.median(x[np.isfinite(x)])) if np.isfinite(x).any() else float("nan")  # noqa: E731
    margin = metrics["min_joint_margin_rad"]
    print(f"run {done + 1}/{total}: {result.iterations * dt:.0f} s, last {window * dt:.0f} s: centroid median "
          f"{med(centroid):.2f} px, camera {med(camera[:, 0]):.2f} mm {med(camera[:, 1]):.3f}°; smallest margin "
          f"{float('nan') if margin is None else margin:.3f} rad, clamps {metrics['joints_clamped']}, "
          f"{window / busy if busy > 0 else float('nan'):.1f} it/s", file=sys.stderr, flush=True)


def _lost_line(runs: list[dict]) -> str | None:
    """"target lost in N of M frames (in K runs): why × frames, …", or None if it never was."""
    lost = [t for t in runs if t["lost_frames"]]
    if not lost:
        return None
    reasons: dict[str, int] = {}
    for t in lost:
        for why, n in t["lost_reasons"].items():
            reasons[why] = reasons.get(why, 0) + n
    frames = sum(t["iterations"] for t in runs)
    where = f" (in {len(lost)} of {len(runs)} runs)" if len(runs) > 1 else ""
    return (f"  target lost in {sum(t['lost_frames'] for t in lost)} of {frames} frames{where}: "
            + "; ".join(f"{why} × {n}" for why, n in sorted(reasons.items(), key=lambda r: -r[1])))


def _progress(t: dict, total: int) -> None:
    if "tracking" in t:
        tr = t["tracking"] or {}
        errors = "" if tr.get("centroid_px") is None else f", centroid {_spread_text(tr['centroid_px'], ' px')}"
        camera = "" if tr.get("camera_mm") is None else f", camera {_spread_text(tr['camera_mm'], ' mm')}"
        lost = f", target lost in {t['lost_frames']} frames" if t["lost_frames"] else ""
        verdict = "" if "success" not in t else f" → {'success' if t['success'] else 'FAIL'}"
        print(f"run {t['trial'] + 1}/{total}: {t['iterations']} iterations tracked{errors}{camera}{lost}{verdict}",
              file=sys.stderr, flush=True)
        return
    truth = ""
    if "success" in t:
        truth = (f", camera pose error {t['position_error_mm']:.3f} mm {t['rotation_error_deg']:.3f}° "
                 f"(tilt {t['tilt_deg']:.3f}°) → {'success' if t['success'] else 'FAIL'}")
    lost = f", target lost in {t['lost_frames']} frames" if t["lost_frames"] else ""
    print(f"run {t['trial'] + 1}/{total}: {t['iterations']:3d} iterations, "
          f"{'converged' if t['converged'] else 'NOT converged'}{lost}{truth}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- the runs
class Session:
    """One `vservo servo` invocation: what ran so far, so that any way out can report it."""

    def __init__(self, args):
        from vservo.commands.rig import load_hand_eye_arg
        self.args = args
        self.trials: list[dict] = []
        self.results: list = []
        self.incomplete: list[dict] = []  # runs cut short by a signal or a fault (`partial`)
        self.servo: Servo | None = None
        self.first_records = None
        self.hand_eye = load_hand_eye_arg(args.hand_eye)
        self.settings = servo_settings(args, self.hand_eye)
        # the set in use (a tag's default when --features is not given), the target's canonical spec
        args.features, args.target = self.settings.features, self.settings.target
        #: True from the first motion on (after the confirmation): a failure is then a fault during the run.
        self.running = False

    def _servo(self, pipeline, camera, robot, recorder: Recorder | None, video=None, trials=None) -> Servo:
        """The loop of the runs; a moving target's (`--scenario moving`, with the simulator's `trials` for the
        ground truth) tracks for its whole duration, keeps only its last record and prints its progress."""
        from vservo.loop.servo import Servo, ServoConfig
        args = self.args
        tracking = args.scenario == "moving"
        window = max(1, round(PROGRESS_EVERY_S / pipeline.dt))

        def on_iteration(rec, frame):
            if recorder is not None:
                recorder.add(rec, frame, pipeline.dt)
            if video is not None:
                video.add(frame.image, rec)
            if tracking and (rec.index + 1) % window == 0:
                run = len(self.trials) if trials is None else trials.trial  # a worker's session has no trials
                _tracking_progress(self.servo.result, run, args.trials, window, pipeline.dt)
        config = ServoConfig(max_iter=args.max_iter, max_speed=args.max_speed, dry_run=args.dry_run,
                             settle=args.settle, stop_when_converged=not tracking, keep_records=not tracking)
        self.servo = Servo(pipeline, camera, robot, config, on_iteration=on_iteration,
                           ground_truth=trials.tracking_error if tracking and trials is not None else None)
        return self.servo

    def _finish_run(self, i: int, result, truth, recorder) -> None:
        if recorder is not None:
            recorder.finish()
        self.results.append(result)
        self.trials.append(_trial_entry(i, result, truth, tracking=self.args.scenario == "moving"))
        self.first_records = self.first_records or result.records
        _progress(self.trials[-1], self.args.trials if self.args.camera == "sim" else 1)

    def partial(self, why: str) -> None:
        """Note the run that was cut short (`why`: "interrupted", or the fault) in `incomplete`: it is left
        out of the trials and their medians (its ground truth was never taken)."""
        r = None if self.servo is None else self.servo.result
        if r is None or not r.iterations or any(r is done for done in self.results):
            return
        self.incomplete.append({**_trial_entry(len(self.trials), r, None, tracking=self.args.scenario == "moving"),
                                "why": why})

    # -------------------------------------------------------------- simulator trials
    def run_trials(self) -> None:
        from hal.sim.robot import SimRobot
        from vservo.commands import rig
        args = self.args
        if args.workers > 1 or args.ray is not None:
            return self._run_trials_scaled_out()
        intr = _sim_intrinsics(args)
        with contextlib.ExitStack() as stack:
            sim = args.backend == "sim"
            scene, camera, trials, desired, pipeline = _sim_setup(args, self.settings, intr, stack)
            if sim:
                robot = SimRobot(scene, kinematic=args.kinematic)
            else:  # an emulated chain starts at the first start: the first trial (or a dry run) begins there
                trials.begin(0)
                first_start = trials.draw_start()
                robot = stack.enter_context(rig.bus_robot(args, first_start))
                camera.camera.joints = robot.joint_positions
                rig.confirm(robot, args)
            recorder = self._recorder(intr, desired.image, stack, pipeline.desired_roi)
            video = self._video(pipeline, desired.image, stack, lambda: scene.third_person_view(160, 120))
            servo = self._servo(pipeline, camera, robot, recorder, video, trials)
            self.running = True
            with rig.halting(robot):
                for i in range(args.trials):  # a dry run on a chain moves nothing: the loop sees each start
                    result, truth = run_trial(i, trials, robot, servo, recorder, place=sim or not args.dry_run,
                                              start=first_start if i == 0 and not sim else None)
                    self._finish_run(i, result, truth, None)

    def _run_trials_scaled_out(self) -> None:
        """--workers/--ray: trial i in a worker (`SimTrialJob`), reported here in trial order as they finish."""
        from vservo.parallel import open_executor
        from vservo.resolution.resolver import shipped_critic
        args = argparse.Namespace(**vars(self.args))  # files named as the workers will find them
        args.critic = args.critic and str(shipped_critic(args.critic).resolve())
        for name in ("record", "hand_eye"):
            if getattr(args, name) is not None:
                setattr(args, name, str(Path(getattr(args, name)).resolve()))
        job = SimTrialJob(args, _sim_intrinsics(args))
        with open_executor(args.workers, args.ray) as executor:
            self.running = True
            for i, (result, truth) in enumerate(executor.imap(run_sim_trial, range(args.trials), shared=job)):
                self._finish_run(i, result, truth, None)

    # -------------------------------------------------------------- one live servo
    def run_live(self) -> None:
        from hal import open_camera
        from vservo.commands import rig
        from vservo.loop.pipeline import build_pipeline
        from vservo.outputs.safe_io import read_image
        args = self.args
        desired_image = read_image(args.desired, what="--desired")
        intr = _intrinsics_arg(args.intrinsics, desired_image.shape[1], desired_image.shape[0])
        pipeline = build_pipeline(self.settings, intr, args.depth, desired_image=desired_image)
        arm = self.settings.arm()
        with contextlib.ExitStack() as stack:
            if args.backend == "sim":
                from hal import open_robot
                robot = open_robot("sim", kinematic=args.kinematic, gui=args.gui, intrinsics=intr, arm=arm,
                                   hand_eye=self.settings.hand_eye_matrix())
                stack.callback(robot.close)
            else:
                robot = stack.enter_context(rig.bus_robot(args, arm.home))  # an emulated chain starts at home
            camera = open_camera(args.camera, intrinsics=intr, timeout=args.camera_timeout)
            stack.callback(camera.close)
            pipeline.step(desired_image, robot.feedback_positions())  # compiles the resolver before timing
            rig.confirm(robot, args)
            recorder = self._recorder(intr, desired_image, stack)
            servo = self._servo(pipeline, camera, robot, recorder, self._video(pipeline, desired_image, stack))
            self.running = True
            with rig.halting(robot):
                if recorder is not None:
                    recorder.start(0)
                self._finish_run(0, servo.run(), None, recorder)

    def _video(self, pipeline, desired_image, stack, third_person=None):
        if not self.args.video:
            return None
        from vservo.outputs.annotate import RunVideo
        video = RunVideo(self.args.video, pipeline.intrinsics, pipeline.law.desired, fps=1.0 / pipeline.dt,
                         desired_image=desired_image, polarity=pipeline.polarity, third_person=third_person,
                         trials=self.args.trials if self.args.camera == "sim" else None)
        stack.callback(video.close)
        return video

    def _recorder(self, intr, desired_image, stack, desired_roi=None) -> Recorder | None:
        """`--record`'s writer; "desired_roi" (the box the desired image's target was taken in, in clutter)
        is recorded so that a replay takes the same target."""
        args = self.args
        if not args.record:
            return None
        meta = {"servo": self.settings.to_dict(),
                "source": f"vservo servo --backend {args.backend} --camera {args.camera}",
                "scenario": args.scenario, "seed": args.seed,
                **({} if args.scenario != "moving" else {"target_path": dataclasses.asdict(_scenario(args).path)}),
                **({} if desired_roi is None else {"desired_roi": list(desired_roi)})}
        rec = Recorder(args.record, args.trials if args.camera == "sim" else 1, intr, args.depth, desired_image,
                       meta)
        stack.callback(rec.finish)
        return rec


def _sim_intrinsics(args):
    from hal.sim.scene import DEFAULT_INTRINSICS
    return DEFAULT_INTRINSICS if args.intrinsics is None else _intrinsics_arg(args.intrinsics, 320, 240)


def _sim_setup(args, settings: ServoSettings, intr, stack: contextlib.ExitStack):
    """(scene, scenario camera, trials, s* frame, pipeline) of the simulator trials; the scene closed by `stack`,
    the resolver compiled before timing."""
    from hal.sim.camera import SimCamera
    from hal.sim.scene import SimScene
    from hal.sim.trials import ScenarioCamera, SimTrials, StartDistribution
    from vservo.loop.pipeline import build_pipeline
    starts = StartDistribution(**{field: getattr(args, name) for name, field in START_FIELDS.items()
                                  if getattr(args, name) is not None})  # the others at their defaults
    # the simulated camera is the one described (a perfect calibration): its pinhole and its lens, on the arm's mount
    scene_kw = {"seed": args.seed, "gui": args.gui, "intrinsics": dataclasses.replace(intr, dist=()),
                "distortion": intr.dist, "arm": settings.arm(), "hand_eye": settings.hand_eye_matrix(),
                **_scene_look(args, settings)}
    scene = SimScene(**scene_kw)
    stack.callback(scene.close)
    camera = ScenarioCamera(SimCamera(scene, grey=True), _scenario(args), dt=settings.dt)
    stack.callback(camera.close)
    trials = SimTrials(scene, camera, depth=args.depth, starts=starts, seed=args.seed,
                       robot_is_scene=args.backend == "sim")
    desired = trials.desired_image()
    # in clutter the desired view has look-alikes too: its target is the one at the scene's target
    desired_roi = trials.desired_roi() if settings.target is not None and args.scenario == "clutter" else None
    pipeline = build_pipeline(settings, intr, args.depth, desired_image=desired.image, desired_roi=desired_roi)
    pipeline.step(desired.image, trials.desired_configuration)  # compiles the resolver before timing
    return scene, camera, trials, desired, pipeline


def _scenario(args):
    """The `hal.sim.trials.Scenario` of --scenario; a moving target's path at --target-speed, --target-turn."""
    from hal.sim.target_path import TargetPath
    from hal.sim.trials import SCENARIOS
    scenario = SCENARIOS[args.scenario]
    if scenario.path is None:
        return scenario
    return dataclasses.replace(scenario, path=TargetPath(args.target_speed, args.target_turn))


def _scene_look(args, settings: ServoSettings) -> dict:
    """The `SimScene` options of the target's look and the scenario: a tag when the target is one (its
    --tag-size, else the scene's), --scene-target, the clutter, --render.  By default (exact) the target is
    drawn at exact pixel coverage (`SimScene(exact_target=True)`) over an unsupersampled render: edges
    resolved to the exact area at the cost of an aliased frame (320×240: ~10 ms instead of ~150 ms for the
    4× supersampled one).  --render supersampled is pybullet's render, 4× supersampled for a 6-DOF set (a
    1° tilt shows only in edge pixels: an aliased render hides it), aliased for the paper's set."""
    look: dict = {}
    if settings.is_tag:
        look["scene_target"] = settings.target
        if settings.tag_size is not None:
            look["tag_size"] = settings.tag_size
    elif args.scene_target is not None:
        look["scene_target"] = args.scene_target
    if (args.render or DEFAULT_RENDER) == "exact":
        look.update(exact_target=True, supersample=1)
    else:
        look["supersample"] = 1 if settings.features == "paper" else SIX_DOF_SUPERSAMPLE
    if args.scenario == "clutter":
        look["clutter"] = True
    return look


class SimTrialJob:
    """Simulator trials in worker processes (`vservo.parallel`): each process builds its own DIRECT scene,
    pipeline, robot and recorder on its first trial and keeps them for the next (never pickled);
    `run(i)` is trial i of the serial loop, recorded in its own trial_NNN folder."""

    def __init__(self, args, intrinsics):
        self.args, self.intrinsics = args, intrinsics
        self._built = None

    def __getstate__(self):
        return {"args": self.args, "intrinsics": self.intrinsics, "_built": None}

    def _build(self):
        from hal.sim.robot import SimRobot
        stack = contextlib.ExitStack()  # lives as long as the worker process
        session = Session(self.args)
        scene, camera, trials, desired, pipeline = _sim_setup(self.args, session.settings, self.intrinsics, stack)
        robot = SimRobot(scene, kinematic=self.args.kinematic)
        recorder = session._recorder(self.intrinsics, desired.image, stack, pipeline.desired_roi)
        return stack, trials, robot, recorder, session._servo(pipeline, camera, robot, recorder, trials=trials)

    def run(self, i: int):
        """(ServoResult, ground truth) of trial i."""
        if self._built is None:
            self._built = self._build()
        _, trials, robot, recorder, servo = self._built
        return run_trial(i, trials, robot, servo, recorder)


def run_trial(i: int, trials, robot, servo, recorder: Recorder | None, *, place: bool = True, start=None):
    """(ServoResult, ground truth) of trial i: its own random streams (`SimTrials.begin`), its own
    recording, its start (`start`, else one drawn), one servo, ground truth at the joint angles it ends at.

    The start is placed on the robot; with `place` False (a dry run on a chain, which sends no motion)
    the loop sees it instead: the simulated camera renders it, the joint angles the loop reads are
    it, and ground truth is taken there (a dry run moves nothing, so it ends where it started)."""
    import numpy as np
    trials.begin(i)
    if recorder is not None:
        recorder.start(i)
    try:
        q0 = trials.draw_start() if start is None else np.array(start, dtype=float)
        if place:
            trials.place(robot, q0)
        else:
            trials.camera.camera.joints = servo.joints = q0.copy
            trials.camera.restart()
        result = servo.run()
    finally:
        if recorder is not None:
            recorder.finish()
    return result, trials.outcome(robot.joint_positions() if place else q0)


def run_sim_trial(job: SimTrialJob, i: int):
    """One worker task: trial i of `job`."""
    return job.run(i)


def run(args) -> dict:
    from vservo.loop.servo import Interrupted, stop_on_signals
    check_arguments(args)
    if args.dry_run:  # the joint targets are the point of a dry run: shown without -v
        logging.getLogger("vservo.loop.servo").setLevel(logging.INFO)
    session = Session(args)
    stopped = None
    with stop_on_signals():
        try:
            session.run_trials() if args.camera == "sim" else session.run_live()
        except Interrupted as exc:
            stopped, args.status = f"stopped by {signal.Signals(exc.signum).name}", 128 + exc.signum
            why = STOP_WORDS.get(exc.signum, signal.Signals(exc.signum).name)
        except Exception as exc:
            if not session.running:
                raise  # refused before any motion: an error (exit 2 for ValueError, OSError, RobotError)
            stopped, args.status = f"stopped by {type(exc).__name__}: {exc}", 1  # a fault during the run
            why = f"{type(exc).__name__}: {exc}"
    if stopped is not None:
        session.partial(why)
        aftermath = "the arm was halted" if session.running else "nothing had moved"
        print(f"vservo servo: {stopped}; {aftermath}", file=sys.stderr, flush=True)
    summary = summarize(args, session.trials, session.results)
    if session.incomplete:
        summary["incomplete"] = session.incomplete
    if stopped is not None:
        summary["stopped"] = stopped
    else:  # 0 only when every run converged (simulator trials: succeeded)
        args.status = 0 if summary["trials"] and summary["success"] == summary["trials"] else 1
    if args.plot and session.first_records and args.scenario == "moving":
        from vservo.outputs.servo_plots import plot_long_run
        plot_long_run(session.results[0].trace, args.plot,
                      title=f"{args.resolver}{', feed-forward' if args.feedforward else ''}"
                            f"{'' if args.secondary == 'none' else ', secondary ' + args.secondary}")
        summary["plot"] = args.plot
    elif args.plot and session.first_records:
        from vservo.outputs.plots import plot_run
        plot_run(session.first_records, session.servo.pipeline.law.features.names, args.dt, args.plot)
        summary["plot"] = args.plot
    args.text = render_text(summary)
    return summary

