"""The `Robot` interface every backend implements, and the backend registry.

Modelled on python-can's `BusABC` and `can.Bus(interface=…)`: one abstract class whose
concrete public methods do the shared work once — as `BusABC.recv` does around
`_recv_internal` — and call the backend's `_move_to`, `_set_velocities`, `_halt`,
`_reset`, `_home`; each backend in its own sub-package, chosen by name with
`open_robot(name, …)` from a registry that the entry-point group `vservo.robots` extends
(as `can.interface` extends python-can): `hal.registry`, which imports nothing heavy.

Rules every backend gets from here:
- a joint vector has `n_joints` finite entries, else ValueError naming the joint;
- the arm is a model (`rigmodel.ArmModel`, the `arm=` keyword of every backend; None: the
  PowerCube's), whose joint names the errors give ("joint 3 (panda_joint3): position …");
- a position target lies within `limits` and the step velocity v = (q − q_start) / T
  within `limits.max_velocity`, else `LimitViolation`, before anything is sent;
  q_start is where the step starts: the last commanded target (a queued step starts
  there), or the measured position after a reset, a velocity command or a point move;
- on a realtime robot, where `limits.max_acceleration` is stated, the step's implied
  acceleration |v − v_prev| / T is within it too (`check_step_acceleration`): v_prev is the
  velocity of the step sent last if this one follows it (is sent before that step's end plus
  half its duration), else 0 (the arm stands); T is the duration the backend used (rounded);
- once halted — by `halt()`, or by the backend latching a fault with `_latch(reason)` —
  every motion raises `RobotHalted` until `reset()` succeeds;
- after `close()` every call raises `RobotClosed` (a `RobotError`: "<name>: the chain is closed");
  `close()` stops the arm first (`_close`: a backend ends a velocity command, brings drives to a
  safe state) and is idempotent; a backend's own reading methods call `_check_open()`.

Start-up is in two steps, so that an operator sees the arm before anything changes it:
1. opening (`open_robot(name, …, enable=False)`, a backend's constructor with `enable=False`)
   only *reads*: ids, identities, positions, limits, state flags.  Nothing that changes a joint's
   state (a reset or fault reset, homing, a limit or configuration write, an enable, motion) is
   sent.  `describe()` and `needs_reset()` say what was found;
2. `enable(reset=…, home=…)`, once confirmed, makes it ready: it clears a halted or faulted arm
   only when `reset=True` (else `RobotHalted` saying why), homes unreferenced joints only when
   `home=True` (else `RobotError` naming them), writes limits, configures and enables.  Motion
   before `enable()` raises `RobotError`.  A constructor's default `enable=True` runs both steps
   with `reset=False`, so a library user never clears an emergency stop by opening a chain.
   A step, a velocity command, a point move or homing before `enable()` raises `RobotError`.
"""
from __future__ import annotations

import abc
import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hal.errors import JointCountMismatch, LimitViolation, RobotClosed, RobotError, RobotHalted, joint_label
from rigmodel.kinematics import JointLimits

if TYPE_CHECKING:
    from rigmodel.arm import ArmModel

#: Relative slack on the velocity and acceleration limits (the float round-off of Δq/duration).
VELOCITY_TOLERANCE = 1e-9


@functools.lru_cache(maxsize=1)
def default_arm() -> ArmModel:
    """The arm model a backend drives when given none: the PowerCube's (`rigmodel.load_arm("powercube")`)."""
    from rigmodel import load_arm

    return load_arm("powercube")


def arm_limits(arm: ArmModel | None, n: int, backend: str, what: str) -> JointLimits:
    """The limits a chain of n joints (modules, nodes: `what`) takes from its model: `arm.limits`, the count
    checked (`JointCountMismatch` naming both); with no arm, the PowerCube's first n joints (a bench of some
    of its modules; more than it has are refused the same way)."""
    model = arm if arm is not None else default_arm()
    lim = model.limits
    if n > model.n or (arm is not None and n != model.n):
        raise JointCountMismatch(backend, n, what, model.name, model.n)
    if n == model.n:
        return lim
    acc = None if lim.max_acceleration is None else lim.max_acceleration[:n]
    return JointLimits(lim.lower[:n], lim.upper[:n], lim.max_velocity[:n], acc)


def joint_vector(values, n: int, what: str, names: Sequence[str] | None = None) -> np.ndarray:
    """`values` as a float (n,) array of real numbers (not text, not complex, not bool); ValueError naming
    `what` and the first non-finite joint (with its name from `names`)."""
    raw = np.asarray(values)
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{what}: expected {n} real numbers (radians), got {raw.dtype.name} values")
    v = raw.astype(float)
    if v.shape != (n,):
        raise ValueError(f"{what}: expected {n} joint values ({n} finite numbers), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        j = int(np.flatnonzero(~np.isfinite(v))[0])
        raise ValueError(f"{what}: {joint_label(j + 1, names[j] if names else None)} is not finite")
    return v


def check_timeout(timeout, what: str) -> float | None:
    """`timeout` in seconds as a float (None: no bound); ValueError naming `what` unless a positive finite number."""
    if timeout is None:
        return None
    if isinstance(timeout, bool) or not isinstance(timeout, (int, float, np.integer, np.floating)):
        raise ValueError(f"{what}: timeout must be a number of seconds or None, got {timeout!r}")
    t = float(timeout)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"{what}: timeout must be a positive number of seconds, got {timeout!r}")
    return t


def check_within(values, lower, upper, what: str, names: Sequence[str] | None = None) -> None:
    """LimitViolation for the first joint (numbered from 1, named from `names`) whose value lies outside
    [lower, upper]."""
    bad = np.flatnonzero((values < lower) | (values > upper))
    if bad.size:
        j = int(bad[0])
        raise LimitViolation(j + 1, float(values[j]), float(lower[j]), float(upper[j]), what,
                             names[j] if names else None)


@dataclass(frozen=True)
class JointState:
    """Decoded state of one joint: position, velocity and its active flag names."""

    joint: int
    position: float
    velocity: float
    flags: tuple[str, ...]


class Robot(abc.ABC):
    """An arm of `n_joints` joints, the model `arm` (None: the PowerCube's).  Use as a context manager;
    `close()` releases the backend.

    `realtime` is True for a backend whose motion runs in wall-clock time (a CAN chain, real
    or emulated): the servo loop then streams one step per control period without waiting.
    False for the simulator, whose `move_to` advances simulated time itself.
    """

    name = "robot"
    realtime = True
    #: False between an `enable=False` opening and `enable()` (module doc: start-up).
    enabled = True
    #: Per-joint acceleration limits (rad/s², (n,)) the backend enforces between steps, or None.
    max_acceleration: np.ndarray | None = None

    def __init__(self, arm: ArmModel | None = None) -> None:
        self._arm = arm
        self._halt_reason: str | None = None
        self._commanded: np.ndarray | None = None
        #: The last step sent while a stream of steps runs: (velocity, host time of its end, duration).
        self._last_step: tuple[np.ndarray, float, float] | None = None
        self._closed = False

    # ------------------------------------------------------------------ backend hooks
    @property
    @abc.abstractmethod
    def limits(self) -> JointLimits:
        """`rigmodel.kinematics.JointLimits` in force."""

    @abc.abstractmethod
    def joint_positions(self) -> np.ndarray:
        """Measured joint angles (n,), rad (may exchange frames with the hardware)."""

    @abc.abstractmethod
    def joint_velocities(self) -> np.ndarray:
        """Measured joint velocities (n,), rad/s."""

    @abc.abstractmethod
    def state(self) -> list[JointState]:
        """Per-joint state with decoded flag names."""

    @abc.abstractmethod
    def _move_to(self, q: np.ndarray, duration: float) -> float | None:
        """Send one step reaching the checked target q in `duration` s; return the duration used where the
        hardware rounds it (None: exactly `duration`)."""

    @abc.abstractmethod
    def _set_velocities(self, qd: np.ndarray) -> None:
        """Command the checked joint velocities."""

    @abc.abstractmethod
    def _halt(self) -> None:
        """Stop every joint at once (emergency stop)."""

    @abc.abstractmethod
    def _reset(self) -> None:
        """Clear the hardware's faults and halts; raise if a fault remains."""

    @abc.abstractmethod
    def _home(self) -> None:
        """Run the homing procedure and wait for it to end."""

    # ------------------------------------------------------------------ shared work
    @property
    def n_joints(self) -> int:
        return len(self.limits.lower)

    @property
    def arm(self) -> ArmModel:
        """The arm model this robot drives (`default_arm()` when none was given)."""
        return self._arm if self._arm is not None else default_arm()

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The model's names of the n joints, joint 1 first ("joint<k>" past the model's own)."""
        n, names = self.n_joints, self.arm.joint_names
        return names[:n] + tuple(f"joint{k + 1}" for k in range(len(names), n))

    @property
    def halted(self) -> str | None:
        """Why motion is refused (until `reset()`), or None."""
        return self._halt_reason

    def feedback_positions(self) -> np.ndarray:
        """The freshest joint angles available without extra traffic (default: `joint_positions()`;
        a chain answering each step with its position returns those)."""
        return self.joint_positions()

    def step_start(self) -> np.ndarray:
        """Where the next step starts: the last commanded target, or the measured position."""
        return self._commanded.copy() if self._commanded is not None else self.feedback_positions()

    def step_starts(self) -> list[np.ndarray]:
        """Every place the next step may start, the likeliest (`step_start()`) first; a backend that
        cannot tell which of several it will be checks a step against all of them."""
        return [self.step_start()]

    def _latch(self, reason: str) -> None:
        """Refuse motion from now on until `reset()` (the first reason is kept)."""
        if self._halt_reason is None:
            self._halt_reason = reason

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        """RobotClosed once `close()` has run (every public call checks it first)."""
        if self._closed:
            raise RobotClosed(f"{self.name}: the chain is closed")

    def _refuse_if_halted(self) -> None:
        """RobotClosed after close(), RobotError before enable(), RobotHalted while halted."""
        self._check_open()
        if not self.enabled:
            raise RobotError(f"{self.name}: not enabled: call enable() once the operator has confirmed")
        if self._halt_reason is not None:
            raise RobotHalted(self._halt_reason)

    def move_to(self, q, duration: float) -> None:
        """One step reaching q (n,) in exactly `duration` s, started after any step in progress.

        Checks (module doc) come first; nothing is sent when one fails."""
        q = joint_vector(q, self.n_joints, "move_to target", self.joint_names)
        duration = float(duration)
        if not (math.isfinite(duration) and duration > 0):
            raise ValueError(f"move_to: duration must be a positive number of seconds, got {duration}")
        self._refuse_if_halted()
        lim, names, start = self.limits, self.joint_names, self.step_start()
        check_within(q, lim.lower, lim.upper, "position", names)
        vmax = lim.max_velocity * (1.0 + VELOCITY_TOLERANCE)
        check_within((q - start) / duration, -vmax, vmax, "step velocity", names)
        if self.realtime:
            self.check_step_acceleration(q - start, duration)
        used = self._move_to(q, duration)
        self._commanded = q
        used = duration if used is None else float(used)
        self._last_step = ((q - start) / used, time.monotonic() + used, used)

    def check_step_acceleration(self, dq: np.ndarray, duration: float) -> None:
        """LimitViolation ("step acceleration") unless |dq / T − v_prev| / T ≤ `limits.max_acceleration`
        (module doc; nothing to check where the limits state none)."""
        amax = self.limits.max_acceleration
        if amax is None:
            return
        step = self._last_step
        follows = self._commanded is not None and step is not None and time.monotonic() <= step[1] + 0.5 * step[2]
        v_prev = step[0] if follows else 0.0
        amax = amax * (1.0 + VELOCITY_TOLERANCE)
        check_within((dq / duration - v_prev) / duration, -amax, amax, "step acceleration", self.joint_names)

    def set_velocities(self, qd) -> None:
        """Command joint velocities (n,), rad/s, each within its limit."""
        qd = joint_vector(qd, self.n_joints, "joint velocities", self.joint_names)
        self._refuse_if_halted()
        vmax = self.limits.max_velocity * (1.0 + VELOCITY_TOLERANCE)
        check_within(qd, -vmax, vmax, "velocity", self.joint_names)
        self._set_velocities(qd)
        self._commanded = None

    def point_move(self, q, speed: float = 0.5, timeout: float | None = None) -> None:
        """Move to q in one step from rest and wait until it is there: T = max(max_i |Δq_i| / (speed·v_i),
        max_i √(|Δq_i| / (speed·a_i)) where an acceleration limit a is stated, 10 ms)."""
        self._refuse_if_halted()
        if not (isinstance(speed, (int, float, np.integer, np.floating)) and 0 < speed <= 1):
            raise ValueError(f"point_move: speed must be in (0, 1], got {speed}")
        q = joint_vector(q, self.n_joints, "point_move target", self.joint_names)
        dq = np.abs(q - self.feedback_positions())
        lim = self.limits
        duration = max(float(np.max(dq / lim.max_velocity)) / speed, 0.01)
        if lim.max_acceleration is not None:
            duration = max(duration, float(np.sqrt(np.max(dq / lim.max_acceleration) / speed)))
        self._commanded = None
        self.move_to(q, duration)
        self.wait(timeout)
        self._commanded = None

    def halt(self) -> None:
        """Emergency stop of every joint; motion is refused until `reset()` (latched even if the
        stop itself fails, which then raises)."""
        self._check_open()
        try:
            self._halt()
        finally:
            self._latch("halt() was called")

    def reset(self) -> None:
        """Clear faults and halts where the hardware allows; motion is allowed again."""
        self._check_open()
        self._reset()
        self._halt_reason = None
        self._commanded = None

    def home(self) -> None:
        """Run the homing procedure (refused while halted)."""
        self._refuse_if_halted()
        self._home()
        self._commanded = None

    def wait(self, timeout: float | None = None) -> None:
        """Block until the last commanded motion has finished (default: returns at once)."""

    def keep_alive(self) -> None:
        """Refresh the hardware's watchdog, if it has one (the servo loop calls it every period)."""

    def needs_reset(self) -> str | None:
        """Why the arm must be reset before it may move, read from the hardware without changing it:
        the halted or faulted joints by bus id with their state and the reason where known (a latched
        halt, a power-on state that needs a reset); None when it may move as it is."""
        return self.halted

    def enable(self, reset: bool = False, home: bool = False) -> None:
        """Make the arm ready to move after the operator's yes (module doc: start-up); idempotent.
        Default (a backend with nothing to enable): clear a latched halt only with `reset=True`."""
        why = self.needs_reset()
        if why is not None:
            if not reset:
                raise RobotHalted(why)
            self.reset()
        self.enabled = True

    def describe(self) -> dict:
        """What this robot is and how it stands, in a person's units, for the operator to confirm before
        it moves.  Every backend gives the same keys (values JSON-able, unknowns left out):
        `backend`; `bus` {interface, channel, bitrate} (bus backends); `halted` (`needs_reset()`);
        `joints`: one dict per joint {joint (1-based), id (bus id, bus backends), position_deg,
        lower_deg, upper_deg, max_velocity_deg_s, state (one word: ready, halted, fault, unreferenced,
        disabled), flags (the hardware's own flag or state names)}."""
        q, lim = self.joint_positions(), self.limits
        return {"backend": self.name, "halted": self.needs_reset(),
                "joints": [{"joint": j + 1, "position_deg": round(float(np.degrees(q[j])), 3),
                            "lower_deg": round(float(np.degrees(lim.lower[j])), 3),
                            "upper_deg": round(float(np.degrees(lim.upper[j])), 3),
                            "max_velocity_deg_s": round(float(np.degrees(lim.max_velocity[j])), 3),
                            "state": "halted" if self.halted else "ready", "flags": []}
                           for j in range(self.n_joints)]}

    def close(self) -> None:
        """Stop the arm and release the backend (`_close`); later calls do nothing."""
        if self._closed:
            return
        try:
            self._close()
        finally:
            self._closed = True

    def _close(self) -> None:
        """Stop any motion in progress, bring the hardware to its documented safe state, release it
        (default: nothing to release)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
