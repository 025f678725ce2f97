"""`vservo servo`: the paper's eye-in-hand experiment, closed through the simulator or the CAN bus.

Desired pose: the camera 10 cm above the target centre, image plane parallel to it; s* is
taken from an image rendered there.  Each trial starts from a random camera pose — the
desired one moved by (Δx, Δy, Δz) uniform in ±3 cm (camera frame) and turned about the
optical axis by ψ uniform in ±20° — redrawn until the whole target lies at least 5 px inside
the image and the pose is reachable (`SimScene.configuration_for_camera_pose`).  The loop
(`vservo.pipeline`) then runs until the features converge or `--max-iter` iterations:

    converged ⇔ ‖(Δx_g f_x, Δy_g f_y)‖ < 1 px,  |Δa|/a* < 1 %,  |Δα| < 0.5°
    success   ⇔ converged and the camera pose is within 1 mm and 0.5° of the desired one

(rotation error = angle of R_dᵀR; "tilt" = angle between the optical axes: the 4-DOF law
[v, ω_z] does not command it; the pose task holds it, the position task lets it drift).

Backends: `sim` — a pybullet `SimRobot` (joint position control; `--kinematic` sets the
joints exactly); `powercube --interface virtual` — an `EmulatedChain` on a python-can virtual
channel driven by the `PowerCubeChain` driver (`open_powercube`), the emulator's joint
angles placed in a `SimScene` used only as the camera.  Frames are rendered RGB and handed
to the pipeline in grey (what `--record` stores, so a replay sees the same pixels).

Scenarios: `clean`; `effects` (noise σ = 6 grey levels, blur σ = 1 px, lighting gain
1 → 0.7 from iteration 6); `dropout` (the target is taken out of the view for
iterations 5–8, which gives zero velocity, then put back).
"""
from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vservo.cli import add_json_flag
from vservo.kinematics import rotation_exp, rotation_log
from vservo.pipeline import DEFAULT_DT, DEFAULT_GAIN, DEFAULT_SETTINGS, STAGES, TASKS, ServoLoop, build_pipeline
from vservo.resolver import RESOLVERS
from vservo.sequence import SequenceWriter

DESIRED_HEIGHT = 0.10      # m, camera above the target at the desired pose
START_OFFSET = 0.03        # m, ± per camera axis
START_YAW_DEG = 20.0       # ± about the optical axis
VIEW_MARGIN_PX = 5.0
TOL_CENTROID_PX, TOL_AREA, TOL_ALPHA_DEG = 1.0, 0.01, 0.5
TOL_POSITION_MM, TOL_ROTATION_DEG = 1.0, 0.5
POWERCUBE_MOVE_S = 0.01    # s, shortest CAN step (longer when the velocity limit needs it)


@dataclass(frozen=True)
class Scenario:
    noise_std: float = 0.0
    blur_sigma: float = 0.0
    lighting_change: tuple[int, float] | None = None   # (from iteration, gain)
    dropout: tuple[int, int] | None = None              # iterations [first, last] without the target


SCENARIOS = {"clean": Scenario(),
             "effects": Scenario(noise_std=6.0, blur_sigma=1.0, lighting_change=(6, 0.7)),
             "dropout": Scenario(dropout=(5, 8))}


def register(sub):
    p = sub.add_parser("servo", help="closed-loop eye-in-hand servoing from random starts (sim or CAN)")
    p.add_argument("--backend", choices=("sim", "powercube"), default="sim")
    p.add_argument("--interface", default="virtual", help="python-can interface for --backend powercube "
                   "(only 'virtual': the emulated chain and the simulated camera)")
    p.add_argument("--can-log", metavar="F.asc|F.blf|F.log", help="--backend powercube: record the bus traffic "
                   "with python-can's logger (one file per trial, F_trialNNN.ext, when --trials > 1)")
    p.add_argument("--trials", type=int, default=5, help="random starts (default 5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iter", type=int, default=100, help="iterations per trial (default 100)")
    p.add_argument("--resolver", choices=tuple(RESOLVERS), default="critic")
    p.add_argument("--critic", metavar="F.npz", help="critic file (default: the shipped one for the task)")
    p.add_argument("--task", choices=TASKS, default="pose",
                   help="resolver task: pose (6-D step on 7 joints; holds the camera tilt, default) or "
                        "position (the paper's 3-D step + tool roll; the tilt drifts)")
    p.add_argument("--scenario", choices=tuple(SCENARIOS), default="clean")
    p.add_argument("--gain", type=float, default=DEFAULT_GAIN, help=f"servo gain K, 1/s (default {DEFAULT_GAIN})")
    p.add_argument("--dt", type=float, default=DEFAULT_DT, help=f"control period, s (default {DEFAULT_DT})")
    p.add_argument("--kinematic", action="store_true", help="sim: set joint angles exactly (no dynamics)")
    p.add_argument("--gui", action="store_true", help="show the pybullet GUI (needs a display; default: DIRECT, headless)")
    p.add_argument("--record", metavar="DIR", help="write each trial as a vservo-sequence/1 "
                   "(DIR itself for one trial, DIR/trial_NNN for several)")
    p.add_argument("--plot", metavar="F.png", help="feature errors and joint velocities of the first trial")
    p.add_argument("--profile", action="store_true", help="time per stage of an iteration")
    add_json_flag(p)
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------- camera and starts
class SceneCamera:
    """Frame source: renders the scene (after `configuration()` if given, e.g. emulator angles),
    applies the scenario's events for the iteration, returns the grey image."""

    def __init__(self, scene, scenario: Scenario, configuration=None):
        self.scene, self.scenario, self.configuration = scene, scenario, configuration
        self.intrinsics = scene.intrinsics
        self._target = scene.target_pose()
        self.index = 0

    def restart(self) -> None:
        self.index = 0
        self.scene.set_effects(noise_std=self.scenario.noise_std, blur_sigma=self.scenario.blur_sigma, gain=1.0)
        self.scene.set_target_pose(self._target)

    def grab(self) -> np.ndarray:
        sc, k = self.scenario, self.index
        if self.configuration is not None:
            self.scene.set_configuration(self.configuration())
        if sc.lighting_change is not None and k == sc.lighting_change[0]:
            self.scene.set_effects(gain=sc.lighting_change[1])
        if sc.dropout is not None and k == sc.dropout[0]:
            away = self._target.copy()
            away[2, 3] -= 10.0  # 10 m below the table: out of the view
            self.scene.set_target_pose(away)
        if sc.dropout is not None and k == sc.dropout[1] + 1:
            self.scene.set_target_pose(self._target)
        self.index += 1
        return cv2.cvtColor(self.scene.render(), cv2.COLOR_RGB2GRAY)


def random_start(scene, T_desired, rng: np.random.Generator, attempts: int = 200) -> np.ndarray:
    """A start configuration: the desired camera pose offset and turned (module docstring), target in view."""
    k = scene.intrinsics
    for _ in range(attempts):
        T = T_desired.copy()
        yaw = math.radians(rng.uniform(-START_YAW_DEG, START_YAW_DEG))
        T[:3, :3] = T_desired[:3, :3] @ rotation_exp(np.array([0.0, 0.0, yaw]))
        T[:3, 3] = T_desired[:3, 3] + T_desired[:3, :3] @ rng.uniform(-START_OFFSET, START_OFFSET, 3)
        try:
            q = scene.configuration_for_camera_pose(T)
        except ValueError:
            continue
        scene.set_configuration(q)
        uv = scene.project(scene.target_corners())
        if (uv.min(axis=0) >= VIEW_MARGIN_PX).all() and (uv[:, 0].max() <= k.width - 1 - VIEW_MARGIN_PX
                                                        and uv[:, 1].max() <= k.height - 1 - VIEW_MARGIN_PX):
            return q
    raise RuntimeError(f"no start with the target in view after {attempts} draws")


def pose_errors(T, T_desired) -> tuple[float, float, float]:
    """(position error mm, rotation error deg = |log(R_dᵀR)|, tilt deg = angle between optical axes)."""
    pos = 1e3 * float(np.linalg.norm(T[:3, 3] - T_desired[:3, 3]))
    rot = math.degrees(float(np.linalg.norm(rotation_log(T_desired[:3, :3].T @ T[:3, :3]))))
    tilt = math.degrees(math.acos(float(np.clip(T[:3, 2] @ T_desired[:3, 2], -1.0, 1.0))))
    return pos, rot, tilt


def feature_errors(error, desired_area: float, intrinsics) -> tuple[float, float, float]:
    """(centroid error px, area error fraction, α error deg) of e = s − s*."""
    return (float(math.hypot(error[0] * intrinsics.fx, error[1] * intrinsics.fy)),
            float(abs(error[2]) / desired_area), float(abs(math.degrees(error[3]))))


def converged(rec, desired_area: float, intrinsics) -> bool:
    if not rec.valid:
        return False
    c, a, al = feature_errors(rec.error, desired_area, intrinsics)
    return c < TOL_CENTROID_PX and a < TOL_AREA and al < TOL_ALPHA_DEG


# ---------------------------------------------------------------------------- backends
class SimBackend:
    """Trials on a pybullet SimRobot; the scene is also the camera."""

    def __init__(self, scene, kinematic: bool):
        from hal.sim.robot import SimRobot  # hal imports are deferred: `vservo` starts without pybullet
        self.scene, self.kinematic, self._robot_cls = scene, kinematic, SimRobot

    def trial(self, q0, camera: SceneCamera):
        self.scene.set_configuration(q0)
        return _Trial(robot=self._robot_cls(self.scene, kinematic=self.kinematic), frames=camera)


class PowerCubeBackend:
    """Trials through the CAN driver and an in-process emulated chain on a virtual channel."""

    def __init__(self, scene, interface: str, can_log: str | None = None, trials: int = 1):
        if interface != "virtual":
            raise ValueError(f"--interface {interface!r}: servo closes the CAN loop only on 'virtual' "
                             "(the emulated chain and the simulated camera)")
        if can_log is not None and Path(can_log).suffix.lower() not in (".asc", ".blf", ".log"):
            raise ValueError(f"--can-log {can_log}: use a .asc, .blf or .log file")
        self.scene, self.can_log, self.trials = scene, can_log, trials
        self.channel = f"vservo-servo-{os.getpid()}"
        self.index = 0

    def _log_path(self) -> str | None:
        if self.can_log is None or self.trials == 1:
            return self.can_log
        path = Path(self.can_log)
        return str(path.with_name(f"{path.stem}_trial{self.index:03d}{path.suffix}"))

    def trial(self, q0, camera: SceneCamera):
        from hal.powercube.driver import open_powercube
        from hal.powercube.emulator import EmulatedChain
        emu = EmulatedChain({"interface": "virtual", "channel": self.channel}, range(1, 8),
                            initial_positions=q0, poll_interval=0.005).start()
        try:
            chain = open_powercube("virtual", channel=self.channel, module_ids=list(range(1, 8)),
                                   can_log=self._log_path())
            self.index += 1
        except BaseException:
            emu.stop()
            raise
        camera.configuration = emu.positions
        return _Trial(robot=chain, frames=camera, closers=(chain.close, emu.stop), move_duration=POWERCUBE_MOVE_S)


@dataclass
class _Trial:
    robot: object
    frames: SceneCamera
    closers: tuple = ()
    move_duration: float | None = None

    def close(self) -> None:
        for c in self.closers:
            c()


# ---------------------------------------------------------------------------- the experiment
def _record_dir(root: Path, trials: int, i: int) -> Path:
    return root if trials == 1 else root / f"trial_{i:03d}"


def run_experiment(args, progress=None) -> dict:
    """Run the trials of `args` (the servo options); return the summary dict (see `run`)."""
    from hal.sim.scene import SimScene
    for name, low in (("trials", 1), ("max_iter", 1)):
        if getattr(args, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be >= {low}, got {getattr(args, name)}")
    scenario = SCENARIOS[args.scenario]
    settings = {**DEFAULT_SETTINGS, "gain": args.gain, "dt": args.dt, "resolver": args.resolver, "task": args.task,
                "critic": None if args.critic is None else str(Path(args.critic).resolve())}
    scene = SimScene(seed=args.seed, gui=args.gui)
    try:
        backend = (SimBackend(scene, args.kinematic) if args.backend == "sim"
                   else PowerCubeBackend(scene, args.interface, args.can_log, args.trials))
        camera = SceneCamera(scene, scenario)
        T_desired = scene.camera_pose_above_target(DESIRED_HEIGHT)
        scene.set_configuration(scene.configuration_for_camera_pose(T_desired))
        camera.restart()
        desired_image = camera.grab()
        pipeline = build_pipeline(settings, scene.intrinsics, DESIRED_HEIGHT, desired_image=desired_image)
        a_star = pipeline.law.desired.a
        pipeline.step(desired_image, scene.configuration())  # compiles the resolver kernel before any timing
        rng = np.random.default_rng(args.seed)
        trials, all_timings, first = [], [], None
        loop_time = 0.0
        for i in range(args.trials):
            q0 = random_start(scene, T_desired, rng)
            camera.restart()
            trial = backend.trial(q0, camera)
            writer = None
            if args.record:
                writer = SequenceWriter(_record_dir(Path(args.record), args.trials, i), scene.intrinsics,
                                        DESIRED_HEIGHT, desired_image=desired_image,
                                        meta={"servo": settings, "source": f"vservo servo --backend {args.backend}",
                                              "scenario": args.scenario, "seed": args.seed, "trial": i})

            def record(rec, image, writer=writer):
                if writer is not None:
                    writer.add(image, rec.index * settings["dt"], rec.q, valid=rec.valid, v_c=rec.v_c.tolist(),
                               dq=rec.dq.tolist())
            records = []
            try:
                loop = ServoLoop(pipeline, robot=trial.robot, frames=trial.frames,
                                 move_duration=trial.move_duration, on_iteration=record)
                t0 = time.perf_counter()
                for rec in loop.run(args.max_iter):
                    records.append(rec)
                    if converged(rec, a_star, scene.intrinsics):
                        break
                loop_time += time.perf_counter() - t0
                if args.backend == "powercube":
                    scene.set_configuration(camera.configuration())
            finally:
                trial.close()
                if writer is not None:
                    writer.close()
            ok = converged(records[-1], a_star, scene.intrinsics)
            pos, rot, tilt = pose_errors(scene.camera_pose(), T_desired)
            c, a, al = feature_errors(records[-1].error, a_star, scene.intrinsics)
            t = {"trial": i, "iterations": len(records), "converged": ok,
                 "success": ok and pos < TOL_POSITION_MM and rot < TOL_ROTATION_DEG,
                 "position_error_mm": pos, "rotation_error_deg": rot, "tilt_deg": tilt,
                 "centroid_error_px": c, "area_error_pct": 100 * a, "alpha_error_deg": al,
                 "lost_frames": sum(not r.valid for r in records),
                 "limit_clamps": sum(r.violations for r in records)}
            trials.append(t)
            all_timings += [r.timings for r in records]
            first = first or records
            if progress:
                progress(t, args.trials)
    finally:
        scene.close()
    summary = summarize(trials, all_timings, loop_time, args)
    if args.plot:
        plot_trial(first, a_star, scene.intrinsics, settings["dt"], args.plot)
        summary["plot"] = args.plot
    return summary


def summarize(trials: list[dict], timings: list[dict], loop_time: float, args) -> dict:
    col = lambda k: np.array([t[k] for t in trials], float)  # noqa: E731
    n_iter = int(col("iterations").sum())
    out = {"backend": args.backend, "resolver": args.resolver, "task": args.task, "scenario": args.scenario, "seed": args.seed,
           "trials": len(trials), "success": int(sum(t["success"] for t in trials)),
           "converged": int(sum(t["converged"] for t in trials)),
           "median_iterations": float(np.median(col("iterations"))),
           "final_position_error_mm": float(np.median(col("position_error_mm"))),
           "final_rotation_error_deg": float(np.median(col("rotation_error_deg"))),
           "max_position_error_mm": float(col("position_error_mm").max()),
           "max_rotation_error_deg": float(col("rotation_error_deg").max()),
           "median_tilt_deg": float(np.median(col("tilt_deg"))), "max_tilt_deg": float(col("tilt_deg").max()),
           "iterations_per_s": n_iter / loop_time if loop_time > 0 else float("nan"),
           "per_trial": trials}
    if args.profile:
        out["profile_ms"] = {s: 1e3 * float(np.median([t[s] for t in timings])) for s in STAGES}
    return out


def plot_trial(records, desired_area: float, intrinsics, dt: float, path) -> None:
    """The paper's Figs. 6–7 for one trial: feature errors and joint velocities per iteration."""
    from vservo.plots import plt, save_figure
    k = np.arange(len(records))
    err = np.array([r.error for r in records])
    qd = np.array([r.dq / dt for r in records])
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    ax[0].plot(k, err[:, 0] * intrinsics.fx, label="x_g (px)")
    ax[0].plot(k, err[:, 1] * intrinsics.fy, label="y_g (px)")
    ax[0].plot(k, 100 * err[:, 2] / desired_area, label="a (%)")
    ax[0].plot(k, np.degrees(err[:, 3]), label="α (°)")
    ax[0].set(xlabel="iteration", ylabel="feature error", title="feature errors s − s*")
    for j in range(7):
        ax[1].plot(k, qd[:, j], label=f"θ{j + 1}")
    ax[1].set(xlabel="iteration", ylabel="rad/s", title="joint velocities Δθ/dt")
    save_figure(fig, ax, path)


def _progress(t: dict, total: int) -> None:
    print(f"trial {t['trial'] + 1}/{total}: {t['iterations']:3d} iterations, "
          f"{'converged' if t['converged'] else 'NOT converged'}, camera pose error {t['position_error_mm']:.3f} mm "
          f"{t['rotation_error_deg']:.3f}° (tilt {t['tilt_deg']:.3f}°) → {'success' if t['success'] else 'FAIL'}",
          file=sys.stderr, flush=True)


def render_text(s: dict) -> str:
    lines = [f"vservo servo --backend {s['backend']} (resolver {s['resolver']}, scenario {s['scenario']}, "
             f"seed {s['seed']})",
             f"  success {s['success']}/{s['trials']}  (features converged {s['converged']}/{s['trials']}; "
             f"success = converged and camera within {TOL_POSITION_MM} mm, {TOL_ROTATION_DEG}°)",
             f"  median iterations {s['median_iterations']:.0f}",
             f"  final camera pose error: position median {s['final_position_error_mm']:.3f} mm "
             f"(max {s['max_position_error_mm']:.3f}), rotation median {s['final_rotation_error_deg']:.3f}° "
             f"(max {s['max_rotation_error_deg']:.3f}), of which tilt median {s['median_tilt_deg']:.3f}°",
             f"  {s['iterations_per_s']:.0f} iterations/s"]
    if "profile_ms" in s:
        lines.append("  per iteration (median ms): " + ", ".join(f"{k} {v:.2f}" for k, v in s["profile_ms"].items()))
    return "\n".join(lines)


def run(args) -> dict:
    from hal.errors import RobotError
    try:
        summary = run_experiment(args, progress=_progress)
    except RobotError as exc:  # a HAL fault is reported like bad input: one clear line
        raise OSError(f"robot: {type(exc).__name__}: {exc}") from exc
    args.text = render_text(summary)
    return summary
