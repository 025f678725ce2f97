"""The closed loop as a library object: `Servo` runs a pipeline against a robot and a camera.

One iteration k (control period dt = `pipeline.dt`):

    frame = camera.grab()                  the latest frame (a camera never hands out a queued one)
    q     = robot.feedback_positions()     angles carried by the last step's acknowledgement, where
                                           the bus gives them (else a read)
    rec   = pipeline.step(frame.image, q)  features → v_c → base twist → resolver → q_target
    send  q_target                         see below
    robot.keep_alive()                     the hardware watchdog's refresh

Sending:

- a realtime robot (a CAN chain, real or emulated) gets `move_to(q₀ + Δθ, dt)` without any
  waiting, q₀ = `robot.step_start()` being where the step starts (the running step's
  target: the chain queues the new one behind it; chaining from the measured q, which lags
  one step, would undo half of every step).  Δθ/dt is first kept within max_speed·v_max and,
  where the robot states it (`max_acceleration`), within the acceleration limit from the
  previous step (`_limited_velocity`).  The loop then sleeps until the next period boundary
  t₀ + (k+1)·dt, so commands leave at the period the law assumes (a late iteration is not
  made up for: the next boundary is taken from now).  A loop that cannot keep its period says
  so, once per `Servo` (logging.warning): when, after `PERIOD_CHECK_AFTER` periods, the median
  period between iteration starts exceeds (1 + `PERIOD_SLACK`)·dt, with the stage whose median
  time per iteration is largest (grab, features, control, resolver, hal = the send);
- the simulator gets `move_to(q_target, T)` then `wait()`, T = max(dt, 1.01·max|Δq/v_max| + 1 ms):
  its motion runs in simulated time.

A lost target (invalid features) gives dq = 0: nothing is sent and the arm finishes the
step it has, then stands.

Joint motion (`ServoResult`): `joint_motion_rad` = Σ_k Σ_i |Δθ_i(k)| of what was commanded, Δθ(k) =
target − step start of each step sent (after the velocity and acceleration limits; in a dry run,
of each step that would have been sent), or of the resolver's steps offline (nothing is sent);
`measured_joint_motion_rad` = Σ_k Σ_i |q_i(k) − q_i(k−1)| of the angles the loop read back
(`feedback_positions()` each iteration, `joint_positions()` once the last step ended): what the
arm reached.  `dry_run` computes everything and logs each joint target without
sending one motion command; since nothing moves, each step is taken from the q the loop read.

Stopping: any exception leaving an iteration — a lost camera, a bus fault (also one the robot
latched in the background, e.g. a lost heartbeat: `robot.halted` is checked every iteration, so a
dry run, which meets no fault through a motion command, stops on it too), a signal turned
into `Interrupted` by `stop_on_signals()` — first halts the robot (HaltAll on a chain), then
propagates; `result` always holds the summary so far.  Offline (no robot), the run ends
when the frame source raises `EOFError` (a recording that has ended).

Converged ⇔ ‖(Δx_g f_x, Δy_g f_y)‖ < 1 px, |Δa|/a* < 1 %, |Δα| < 0.5° (`Tolerances`).

A tracking run (a moving target) does not stop at convergence (`ServoConfig.stop_when_converged`
False) and keeps only its last record (`keep_records` False: memory stays flat over a long run);
every run keeps a `RunTrace`, a few numbers per iteration, and `run_metrics` sums it up:
`tracking`, the median and p95 of each error over the iterations from `TRACKING_AFTER_S` on
(from half-way in a shorter run; centroid px, area %, α ° of the valid frames; the camera's pose error in mm and ° where a
`ground_truth(q)` gives it), `min_joint_margin_rad` = min_k min_i min(q_i − q_i,min, q_i,max − q_i)
over the q read, `min_manipulability` = min_k √det(J(q_k) J(q_k)ᵀ) (the 6×n Jacobian), and
`joints_clamped` (the resolver's limit clamps).  `rss_mb` is the process's resident memory
(/proc/self/status VmRSS) when the run starts and when it ends.
"""
from __future__ import annotations

import contextlib
import logging
import math
import resource
import signal
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from hal.errors import RobotHalted
from vservo.loop.pipeline import STAGES, IterationRecord, ServoPipeline

logger = logging.getLogger(__name__)

TRACKING_AFTER_S = 5.0  # s: the tracking errors are measured from here on (the first seconds converge)
DURATION_SLACK = 1e-3  # s: covers backends that round step times to milliseconds (the PowerCube)
PERIOD_CHECK_AFTER = 5  # periods measured before the loop's period is judged
PERIOD_SLACK = 0.1      # a median period above (1 + this)·dt is a loop that cannot keep its period
#: How the period warning names each stage of `STAGES`.
STAGE_NAMES = {"grab": "grab (the camera)", "features": "features", "control": "control (the law)",
               "resolver": "resolve (the resolver)", "hal": "send (the robot)"}


@dataclass(frozen=True)
class Tolerances:
    """When the features count as converged (centroid px, area fraction, α degrees)."""

    centroid_px: float = 1.0
    area: float = 0.01
    alpha_deg: float = 0.5


@dataclass(frozen=True)
class ServoConfig:
    """How one servo run goes.  `max_speed` scales the robot's velocity limits (0, 1]; the run stops
    once `settle` consecutive frames are converged (more than one rides out a noisy live camera,
    and the servo keeps closing the error meanwhile)."""

    max_iter: int = 100
    max_speed: float = 1.0
    dry_run: bool = False
    stop_when_converged: bool = True
    tolerances: Tolerances = Tolerances()
    settle: int = 1
    keep_records: bool = True  # False: `ServoResult.records` holds only the last record (a long run)

    def __post_init__(self):
        for name, high in (("max_iter", 1_000_000), ("settle", 1_000)):
            value = getattr(self, name)
            if not (isinstance(value, int) and 1 <= value <= high):
                raise ValueError(f"{name} must be an integer in 1..{high}, got {value!r}")
        if not (math.isfinite(self.max_speed) and 0 < self.max_speed <= 1):
            raise ValueError(f"max_speed must be in (0, 1], got {self.max_speed}")


class Interrupted(BaseException):
    """A stop signal (SIGINT, SIGTERM) raised in the loop's thread; `signum` says which."""

    def __init__(self, signum: int):
        self.signum = signum
        super().__init__(signal.Signals(signum).name)


@contextlib.contextmanager
def stop_on_signals(signums=(signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """While active, SIGINT and SIGTERM raise `Interrupted` in the main thread (then restored)."""
    def handler(signum, _frame):
        raise Interrupted(signum)

    previous = {s: signal.signal(s, handler) for s in signums}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def feature_errors(error, desired_area: float, intrinsics) -> tuple[float, float, float]:
    """(centroid error px, area error fraction, α error deg) of e = s − s*."""
    return (float(math.hypot(error[0] * intrinsics.fx, error[1] * intrinsics.fy)),
            float(abs(error[2]) / desired_area), float(abs(math.degrees(error[3]))))


def timing_summary(results, dt: float) -> dict:
    """Timings pooled over runs (ms): the median of each stage, the command period against dt
    (median, p99 of |period − dt|, only where steps were streamed) and the frame-to-command latency."""
    timings = [t for r in results for t in r.timings]
    periods = 1e3 * np.concatenate([np.diff(r.command_times) for r in results] or [[]])
    latencies = 1e3 * np.array([x for r in results for x in r.latencies])
    return {"stage_ms": {s: float(np.median([t.get(s, 0.0) for t in timings])) * 1e3 for s in STAGES} if timings else {},
            "command_period_ms": {"median": float(np.median(periods)),
                                  "p99_jitter": float(np.percentile(np.abs(periods - 1e3 * dt), 99)),
                                  "max": float(periods.max()), "n": len(periods)} if len(periods) else None,
            "frame_to_command_ms": {"median": float(np.median(latencies)), "p99": float(np.percentile(latencies, 99)),
                                    "n": len(latencies)} if len(latencies) else None}


def rss_mb() -> float:
    """The process's resident memory now (MB): VmRSS of /proc/self/status, else the peak (getrusage)."""
    with contextlib.suppress(OSError):
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def joint_margins(arm, q) -> np.ndarray:
    """Each joint's distance to its nearer limit, min(q_i − q_i,min, q_i,max − q_i) (rad, n)."""
    return np.minimum(q - arm.limits.lower, arm.limits.upper - q)


def manipulability(arm, q) -> float:
    """Yoshikawa's manipulability √det(J Jᵀ) of the 6×n Jacobian at q."""
    J = arm.jacobian(q)
    return math.sqrt(max(float(np.linalg.det(J @ J.T)), 0.0))


class RunTrace:
    """A few numbers per iteration (module doc): time t = k·dt (s); the moment errors (centroid px,
    area %, α °; NaN when lost); the joint margins (rad, n; NaN without q) and the manipulability at the q
    read; the camera's pose error to the ground truth (mm, °; NaN without one).  Kept as rows of one float
    array that doubles when full: 8·(n + 7) bytes per iteration."""

    def __init__(self):
        self._rows, self._n = np.zeros((0, 0)), 0

    def __len__(self) -> int:
        return self._n

    def add(self, t: float, errors, margins: np.ndarray, w: float, camera) -> None:
        row = np.concatenate([[t], errors, [w], camera, margins])
        if self._n == len(self._rows):
            grown = np.empty((max(64, 2 * self._n), len(row)))
            if self._n:
                grown[: self._n] = self._rows
            self._rows = grown
        self._rows[self._n] = row
        self._n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The series as arrays (copies): t (N,), errors (N, 3), manipulability (N,), camera (N, 2), margins (N, n)."""
        r = self._rows[: self._n]
        if not self._n:
            r = np.zeros((0, 7))
        return {"t": r[:, 0].copy(), "errors": r[:, 1:4].copy(), "manipulability": r[:, 4].copy(),
                "camera": r[:, 5:7].copy(), "margins": r[:, 7:].copy()}


def _spread(x: np.ndarray) -> dict | None:
    """{"median", "p95"} of the finite entries of x, None if there are none."""
    x = x[np.isfinite(x)]
    return {"median": float(np.median(x)), "p95": float(np.percentile(x, 95))} if len(x) else None


def _least(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.min()) if len(x) else None


def run_metrics(results, after_s: float = TRACKING_AFTER_S) -> dict:
    """The runs' traces pooled (module doc): `tracking` (None without iterations) over each run's iterations
    from min(`after_s`, half its length) on (its "after_s": the earliest of these), `min_joint_margin_rad`,
    `min_manipulability` (None without q), `joints_clamped`."""
    traces = [tr for tr in (r.trace.arrays() for r in results) if len(tr["t"])]
    starts = [min(after_s, tr["t"][-1] / 2) for tr in traces]

    def pooled(key: str, width: int, late: bool) -> np.ndarray:
        parts = [tr[key][tr["t"] >= start - 1e-9] if late else tr[key] for tr, start in zip(traces, starts, strict=True)]
        return np.concatenate(parts).reshape(-1, width) if parts else np.zeros((0, width))

    errors, camera = pooled("errors", 3, True), pooled("camera", 2, True)
    tracking = None
    if len(errors):
        tracking = {"after_s": min(starts), "iterations": len(errors),
                    **{name: _spread(col) for name, col in zip(("centroid_px", "area_pct", "alpha_deg"), errors.T,
                                                               strict=True)},
                    "camera_mm": _spread(camera[:, 0]), "camera_deg": _spread(camera[:, 1])}
    return {"tracking": tracking, "min_joint_margin_rad": _least(pooled("margins", 1, False).ravel()),
            "min_manipulability": _least(pooled("manipulability", 1, False).ravel()),
            "joints_clamped": int(sum(r.limit_clamps for r in results))}


@dataclass
class ServoResult:
    """The summary of one run (kept up to date while it runs)."""

    iterations: int = 0
    converged: bool = False
    stop_reason: str = "not started"
    centroid_error_px: float = float("nan")
    area_error_pct: float = float("nan")
    alpha_error_deg: float = float("nan")
    lost_frames: int = 0
    lost_reasons: dict[str, int] = field(default_factory=dict)  # why the target was lost → frames
    limit_clamps: int = 0
    scaled_steps: int = 0
    joint_motion_rad: float = 0.0   # Σ_k Σ_i |Δθ_i(k)| commanded (after scaling; module doc)
    measured_joint_motion_rad: float | None = None  # Σ_k Σ_i |q_i(k) − q_i(k−1)| read back, None without a robot
    records: list[IterationRecord] = field(default_factory=list)
    timings: list[dict] = field(default_factory=list)
    command_times: list[float] = field(default_factory=list)
    latencies: list[float] = field(default_factory=list)
    loop_time: float = 0.0
    dt: float = 0.1  # the control period the run was paced at
    trace: RunTrace = field(default_factory=RunTrace)
    rss_mb: dict[str, float] = field(default_factory=dict)  # resident memory at the "start" and the "end"

    def to_dict(self) -> dict:
        return {"iterations": self.iterations, "converged": self.converged, "stop_reason": self.stop_reason,
                "centroid_error_px": self.centroid_error_px, "area_error_pct": self.area_error_pct,
                "alpha_error_deg": self.alpha_error_deg, "lost_frames": self.lost_frames,
                "lost_reasons": dict(self.lost_reasons),
                "limit_clamps": self.limit_clamps, "scaled_steps": self.scaled_steps,
                "joint_motion_rad": self.joint_motion_rad, "measured_joint_motion_rad": self.measured_joint_motion_rad,
                **timing_summary([self], self.dt), **run_metrics([self]), "rss_mb": dict(self.rss_mb),
                "iterations_per_s": self.iterations / self.loop_time if self.loop_time > 0 else None}


def _fit_starts(step: np.ndarray, start: np.ndarray, others: list[np.ndarray], bound: np.ndarray) -> np.ndarray:
    """The step s·Δ from `start`, s ∈ [0, 1] largest, such that from every other possible start c the
    move stays within `bound` per joint too:  |start + s·Δ − c| ≤ bound  (s = 0 satisfies it whenever
    the previous step did)."""
    s = 1.0
    for c in others:
        offset = start - c
        for j in np.flatnonzero(step):
            lo, hi = sorted(((-bound[j] - offset[j]) / step[j], (bound[j] - offset[j]) / step[j]))
            s = min(s, max(0.0, hi)) if lo <= s else 0.0
    return s * step


class Servo:
    """Runs `pipeline` with frames from `camera` and commands to `robot` (module doc).

    Without a robot the run is offline: `joints` (a callable, or None) gives the q of each frame.
    `on_iteration(rec, frame)` is called after each iteration (recording, video, progress);
    `ground_truth(q)`, when given, is the camera's (position mm, rotation deg) error at the q an iteration
    read, for the run's trace (a simulator knows it).
    """

    def __init__(self, pipeline: ServoPipeline, camera, robot=None, config: ServoConfig = ServoConfig(), *,
                 joints: Callable[[], np.ndarray] | None = None, on_iteration=None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 ground_truth: Callable[[np.ndarray], tuple[float, float]] | None = None):
        self.pipeline, self.camera, self.robot, self.config = pipeline, camera, robot, config
        self.ground_truth = ground_truth
        self.joints = joints if joints is not None or robot is None else robot.feedback_positions
        self.on_iteration = on_iteration
        self._clock, self._sleep = clock, sleep
        self.desired_area = pipeline.law.desired.a
        self.result = ServoResult()
        self._last_velocity: np.ndarray | None = None
        self._last_q: np.ndarray | None = None
        self._period_warned = False
        self._last_send: float | None = None

    # ------------------------------------------------------------------ one run
    def converged(self, rec: IterationRecord) -> bool:
        """The pipeline's feature set decides (every feature of the set within the tolerances)."""
        return self.pipeline.converged(rec, self.config.tolerances)

    def run(self) -> ServoResult:
        """One servo from wherever the arm is, until converged, `max_iter`, or the frames end."""
        self.result = res = ServoResult(stop_reason="running", dt=self.pipeline.dt, rss_mb={"start": rss_mb()})
        self.pipeline.reset()
        self._last_velocity = self._last_send = None
        self._last_q = None
        if self.robot is not None:
            res.measured_joint_motion_rad = 0.0
        realtime = self.robot is not None and self.robot.realtime
        dt = self.pipeline.dt
        t_start = self._clock()
        boundary = t_start
        starts: list[float] = []
        try:
            streak = 0
            for k in range(self.config.max_iter):
                if realtime:
                    wait = boundary - self._clock()
                    if wait > 0:
                        self._sleep(wait)
                    now = self._clock()
                    boundary = max(boundary, now - dt) + dt
                    starts.append(now)
                    self._check_period(starts)
                rec, frame = self._iteration(k, realtime)
                if rec is None:
                    res.stop_reason = "frames ended"
                    break
                streak = streak + 1 if self.converged(rec) else 0
                if streak >= self.config.settle and self.config.stop_when_converged:
                    res.converged, res.stop_reason = True, "converged"
                    break
            else:
                res.stop_reason = "max_iter"
            if self.robot is not None and not self.config.dry_run:
                self.robot.wait()
                self._measured(self.robot.joint_positions())
        except BaseException as exc:
            res.stop_reason = f"{type(exc).__name__}: {exc}"
            self._halt(res.stop_reason)
            raise
        finally:
            res.loop_time = self._clock() - t_start
            res.rss_mb["end"] = rss_mb()
        return res

    def _iteration(self, k: int, realtime: bool):
        t0 = self._clock()
        try:
            frame = self.camera.grab()
        except EOFError:
            if self.robot is not None:
                raise
            return None, None
        q = None if self.joints is None else self.joints()
        if self.robot is not None:
            self._measured(q)
        t1 = self._clock()
        rec = self.pipeline.step(frame.image, q)
        rec.index = k
        t2 = self._clock()
        if self.robot is not None and rec.q_target is not None and np.any(rec.dq):
            self._send(rec, realtime, frame)
        if self.robot is not None:
            self.robot.keep_alive()
            if self.robot.halted is not None:  # a fault seen in the background (a dry run sends nothing to meet it)
                raise RobotHalted(self.robot.halted)
        rec.timings["grab"] = t1 - t0
        rec.timings["hal"] = self._clock() - t2
        self._account(k, rec)
        if self.on_iteration is not None:
            self.on_iteration(rec, frame)
        return rec, frame

    def _account(self, k: int, rec: IterationRecord) -> None:
        """Iteration k's record into the result: counts, lost frames by reason, the last feature errors."""
        res = self.result
        if self.config.keep_records or not res.records:
            res.records.append(rec)
        else:
            res.records[-1] = rec
        res.timings.append(rec.timings)
        res.iterations = k + 1
        res.limit_clamps += rec.violations
        if self.robot is None and rec.dq is not None:
            res.joint_motion_rad += float(np.abs(rec.dq).sum())
        if rec.valid:
            c, a, al = feature_errors(rec.error, self.desired_area, self.pipeline.intrinsics)
            res.centroid_error_px, res.area_error_pct, res.alpha_error_deg = c, 100 * a, al
        else:
            res.lost_frames += 1
            why = rec.reason.removeprefix("target lost: ")
            res.lost_reasons[why] = res.lost_reasons.get(why, 0) + 1
        self._trace(k, rec)

    def _trace(self, k: int, rec: IterationRecord) -> None:
        """Iteration k into the run's `RunTrace`."""
        res, arm = self.result, self.pipeline.arm
        errors = (res.centroid_error_px, res.area_error_pct, res.alpha_error_deg) if rec.valid else (math.nan,) * 3
        if rec.q is None:
            margins, w, camera = np.full(arm.n, math.nan), math.nan, (math.nan, math.nan)
        else:
            margins, w = joint_margins(arm, rec.q), manipulability(arm, rec.q)
            camera = (math.nan, math.nan) if self.ground_truth is None else tuple(self.ground_truth(rec.q))
        res.trace.add(k * self.pipeline.dt, errors, margins, w, camera)

    def _send(self, rec: IterationRecord, realtime: bool, frame) -> None:
        robot, dt = self.robot, self.pipeline.dt
        vmax = robot.limits.max_velocity * self.config.max_speed
        dry = self.config.dry_run  # nothing moves: each step would start where the loop read q
        if realtime:
            velocity = self._limited_velocity(rec.dq / dt, vmax)
            start, *others = [rec.q] if dry else robot.step_starts()  # read last: it changes when a step ends
            target, duration = start + _fit_starts(velocity * dt, start, others, vmax * dt), dt
        else:
            start, target = rec.q if dry else robot.step_start(), rec.q_target
            duration = max(dt, 1.01 * float(np.max(np.abs(target - start) / vmax)) + DURATION_SLACK)
        self.result.joint_motion_rad += float(np.abs(target - start).sum())
        if dry:
            logger.info("dry run: iteration %d joint target %s (%.3f s)", rec.index,
                        np.array2string(target, precision=5), duration)
            return
        robot.move_to(target, duration)
        now = self._clock()
        self.result.latencies.append(now - frame.timestamp)
        if realtime:
            self.result.command_times.append(now)
            self._last_velocity, self._last_send = (target - start) / duration, now
        else:
            robot.wait()

    def _check_period(self, starts: list[float]) -> None:
        """Warn once if the median period between iteration starts exceeds (1 + PERIOD_SLACK)·dt,
        naming the stage with the largest median time per iteration (module doc)."""
        if self._period_warned or len(starts) <= PERIOD_CHECK_AFTER:
            return
        dt = self.pipeline.dt
        period = float(np.median(np.diff(starts)))
        if period <= (1 + PERIOD_SLACK) * dt:
            return
        timings = self.result.timings
        stage_s = {s: float(np.median([t.get(s, 0.0) for t in timings])) for s in STAGES}
        stage = max(stage_s, key=stage_s.get)
        logger.warning("the loop cannot keep its period: median %.0f ms against dt = %.0f ms; the time goes to "
                       "%s (median %.0f ms per iteration)", 1e3 * period, 1e3 * dt, STAGE_NAMES[stage],
                       1e3 * stage_s[stage])
        self._period_warned = True

    def _measured(self, q) -> None:
        """Adds |q − the previous read| to the measured joint motion."""
        q = np.asarray(q, dtype=float)
        if self._last_q is not None:
            self.result.measured_joint_motion_rad += float(np.abs(q - self._last_q).sum())
        self._last_q = q.copy()

    def _limited_velocity(self, v: np.ndarray, vmax: np.ndarray) -> np.ndarray:
        """The step velocity within the (scaled) velocity limit and, where the robot states one, its
        acceleration limit from the previous step's velocity (zero once a period has been skipped):

            v ← v / max(1, max_i |v_i| / v_max,i)                     (same direction)
            v ← v_prev + s (v − v_prev),  s = min(1, min_i a_max,i dt / |v_i − v_prev,i|)

        The second is a convex blend, so the velocity limit still holds."""
        dt = self.pipeline.dt
        need = float(np.max(np.abs(v) / vmax))
        limited = need > 1.0
        if limited:
            v = v / need
        amax = getattr(self.robot, "max_acceleration", None)
        if amax is not None:
            recent = self._last_send is not None and self._clock() - self._last_send <= 1.5 * dt
            v_prev = self._last_velocity if recent else np.zeros_like(v)
            dv = np.abs(v - v_prev)
            with np.errstate(divide="ignore"):
                s = float(np.min(np.where(dv > 0, 0.999 * np.asarray(amax) * dt / dv, np.inf), initial=1.0))
            if s < 1.0:
                v, limited = v_prev + s * (v - v_prev), True
        self.result.scaled_steps += limited
        return v

    def _halt(self, reason: str) -> None:
        if self.robot is None:
            return
        try:
            self.robot.halt()
            logger.warning("arm halted: %s", reason)
        except BaseException as exc:  # the original error still propagates
            logger.error("halting the arm failed (%s: %s) after: %s", type(exc).__name__, exc, reason)

    # ------------------------------------------------------------------ trials (simulator)
    def run_trials(self, trials, n: int) -> Iterator[tuple[ServoResult, dict]]:
        """`n` runs from the random starts of `trials` (e.g. `hal.sim.trials.SimTrials`): each start
        is placed on the robot, servoed from, and judged by `trials.outcome(q)` (ground truth)."""
        for _ in range(n):
            trials.place(self.robot, trials.draw_start())
            result = self.run()
            yield result, trials.outcome(self.robot.joint_positions())
