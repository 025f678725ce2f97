"""`PowerCubeChain`: a `hal.Robot` over a chain of PowerCube modules on any python-can bus.

Start-up in two steps (`hal.base`: start-up), `PowerCubeChain(bus, module_ids, enable=…)`:
1. opening only *reads* (module_ids None: discovery, `discover`, which asks again for up to
   `discovery_patience` s while no module answers): the modules' state words,
   MinPos/MaxPos/MaxVel/MaxAcc (and DefMaxVel/DefMaxAcc when `max_velocity=` /
   `max_acceleration=` are to be written: each positive and within them, else ValueError).
   No Reset, Home, SetExtended, motion, HaltAll or watchdog frame is sent; a fault while
   opening latches the chain without a HaltAll (nothing was commanded).  `needs_reset()` names
   the modules whose state word holds a fault bit (ERROR, HALTED, POWERFAULT/POW_*, BEYOND_*:
   after an emergency stop, a fault, or a power-on state that wants a Reset) with their flags;
   `describe()` shows each module as it is;
2. `enable(reset, home)`: a chain that needs a reset is reset (up to `reset_attempts` rounds of
   Reset and a state read, until no module reports a fault bit, else `ModuleError`) only with
   `reset=True`, else `RobotHalted` saying why; modules without HOME_OK are homed (the chain
   waits ≤ `home_timeout` s for their HOME_OK) only with `home=True`, else `ModuleError`
   naming the first; then the limits are written and read again.  `enable=True` (the default)
   runs both steps with `reset=False`: opening a chain never clears an emergency stop.
Arm model (`arm=`, a `rigmodel.ArmModel`): one module per joint, so a chain of `arm.n` modules
(6 or more; another count is refused, `JointCountMismatch` naming both, before anything but the
discovery is read).  No arm: the PowerCube's model, whose first n joints a shorter chain (a bench
of modules) takes.  `model_limits` replaces the model's limits (one per module).
Limits: the modules' MinPos/MaxPos/MaxVel/MaxAcc intersected with the model's: lower = max,
upper = min, both rounded inwards to float32 (the wire type, so any target sent lies within
both), velocity limit = min(MaxVel, model), unscaled (a fraction of it is the caller's:
`vservo.loop.servo.ServoConfig.max_speed`); the acceleration limit a step is checked against
(`hal.base`) is the model's, where it states one; `max_acceleration` (what the servo loop keeps
its steps within) is min(MaxAcc, the model's).

Motion, after the shared checks of `hal.base.Robot`:
- `move_to(q, T)`: one FSTEP_ACK per module, T rounded to whole ms (1..65535); it returns
  on the acknowledgements, not at the end of the motion (`wait()` waits).  The step velocity
  is checked again for the rounded time and for every place the step may start (below).
  The positions the acknowledgements carry are `feedback_positions()` while at most
  `feedback_max_age` s old (a read of ActPos otherwise).
- Step buffer: a module runs one step and holds one more (FULLBUFFER); a step sent while one
  is queued replaces it.  The chain follows the steps it sent by host time and by the
  acknowledgements' FULLBUFFER, so `step_start()` is where the next step starts: the running
  step's target while a step is queued behind it, else the last target sent, else (after a
  reset, a halt, homing or a velocity command) the measured position.  Within 10 ms of the
  running step's end both places are possible, and both are checked (the step velocity; an
  acceleration limit of the model is checked from the likeliest start against the step sent last).
- `set_velocities(qd)`: one FVEL_ACK per module.
- `close()` stops the chain before it releases the bus (`_close`): velocity mode is ended with
  FVEL_ACK 0 to every module, and the chain waits ≤ `stop_timeout` s (the running and queued
  steps end in that time in a control loop) until no module reports motion; a chain still
  moving then, or whose stop fails, gets HaltAll.
  So a run ends at rest or halted, never mid-step.  A chain not enabled, or halted, is left as is.

Threads: one lock (`RLock`) serialises every exchange and every command with its bookkeeping, so
that several threads may share a chain (an answer is never collected by the wrong exchange).

Faults latch the chain (motion raises `RobotHalted` until `reset()`) and broadcast HaltAll
(0x100 [0x02]) at once; if the bus refuses that frame too, HaltAll is sent again before
anything else by the next call that reaches the bus, `reset()` included.  The faults: a send
or receive failure (`BusError`), an answer missing after retries (`CommunicationTimeout`), a
malformed or unpairable answer (`ProtocolError`), another master commanding the modules
(`BusConflict`), and a NOT_OK acknowledgement whose module then reports ERROR, HALTED,
POWERFAULT/POW_*, BEYOND_SOFT/HARD or has lost HOME_OK (`ModuleError`).

Watchdog (`watchdog=True`): the first `keep_alive()` after `enable()` broadcasts
WatchdogRefreshAll, which arms the modules' watchdog, and starts a refresher thread that
broadcasts it every `watchdog_period` s while the chain is attended: while `keep_alive()`, or
the chain's own waits (`wait()`, homing, `close()`), ran within `keep_alive_timeout` s.  So a
loop slowed down by load (a camera grab, a render) does not trip it; a loop stalled for longer
than `keep_alive_timeout`, a dead process or a lost bus does (the modules halt within their
watchdog time; `reset()` clears that).  Nothing before the first `keep_alive()` can trip it.
"""
from __future__ import annotations

import functools
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import can
import numpy as np

from hal.base import VELOCITY_TOLERANCE, JointState, Robot, arm_limits, check_timeout, check_within
from hal.errors import BusError, CommunicationTimeout, ModuleError, ProtocolError, RobotError, RobotHalted
from hal.powercube import protocol as P
from hal.powercube.link import CanLink
from hal.powercube.protocol import FAULT_BITS, MOTION_BITS, AllCmd, Cmd, CubeState, Mode, Param, ShortState
from rigmodel.kinematics import JointLimits

if TYPE_CHECKING:
    from rigmodel.arm import ArmModel

logger = logging.getLogger(__name__)

LOG_SUFFIXES = (".asc", ".blf", ".log")
_HALT_ALL = P.broadcast(AllCmd.HALT_ALL)
_WATCHDOG = P.broadcast(AllCmd.WATCHDOG_REFRESH_ALL)
_MAX_STEP_MS = 0xFFFF
_POLL = 0.002  # s between state polls while waiting
#: s: how far the host's view of a step's start and end may be off the module's (send latency, clocks)
_START_MARGIN = 0.01
#: State bits that make a module "fault" rather than "halted" in `describe()`.
_FAULT_ONLY = FAULT_BITS & ~CubeState.HALTED
#: The short-state bits the motion path tests, as plain ints (an IntFlag operation builds a flag object).
_NOT_OK, _FULLBUFFER = int(ShortState.NOT_OK), int(ShortState.FULLBUFFER)


def _get_requests(module_ids, params) -> dict:
    return {(m, Cmd.GET_EXTENDED, p): P.get_extended(m, p) for m in module_ids for p in params}


#: Discovery listens at least this long per round, twice (a loaded host answers late; it runs once).
DISCOVERY_TIMEOUT = 0.25
#: While no id at all has answered, discovery asks again, for up to this many seconds (a chain, or an
#: emulator process, that comes up late on a loaded host), before "no PowerCube module answered".
DISCOVERY_PATIENCE = 5.0


def _discover(link: CanLink, ids, timeout: float, patience: float = DISCOVERY_PATIENCE) -> list[int]:
    """The ids that answer a DEF_CUBE_VERSION read: rounds of asking each id and listening
    max(timeout, DISCOVERY_TIMEOUT) s, the silent ids asked twice; the rounds go on while none has
    answered, until `patience` s have passed (then the empty list)."""
    requests = _get_requests([int(m) for m in ids], [Param.DEF_CUBE_VERSION])
    deadline = time.monotonic() + patience
    while True:
        found = link.exchange(requests, max(timeout, DISCOVERY_TIMEOUT), 1, required=False)
        if found or time.monotonic() >= deadline:
            return sorted(key[0] for key in found)


def _f32_inward(lower: np.ndarray, upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[lower, upper] shrunk to float32 bounds, so that every float32 between them lies in the original."""
    lo, hi = lower.astype(np.float32), upper.astype(np.float32)
    lo = np.where(lo < lower, np.nextafter(lo, np.float32(np.inf)), lo)
    hi = np.where(hi > upper, np.nextafter(hi, np.float32(-np.inf)), hi)
    return lo.astype(float), hi.astype(float)


def _bus_info(bus: can.BusABC) -> dict:
    cls = type(bus).__name__
    interface = next((name for name, (_, c) in can.interfaces.BACKENDS.items() if c == cls), cls)
    return {"interface": interface, "channel": getattr(bus, "channel_info", None), "bitrate": None}


def module_state(word: int) -> str:
    """One word for a state word: "fault" (ERROR, POWERFAULT/POW_*, BEYOND_*), "halted" (HALTED only),
    "unreferenced" (no HOME_OK), else "ready"."""
    if word & _FAULT_ONLY:
        return "fault"
    if word & CubeState.HALTED:
        return "halted"
    return "ready" if word & CubeState.HOME_OK else "unreferenced"


def _why(words: dict[int, int]) -> str | None:
    """The modules with a fault bit, grouped by their flags (HOME_OK left out), e.g.
    "modules 1, 2, 3 HALTED; module 4 ERROR, TOW_ERROR"; None if none."""
    groups: dict[tuple[str, ...], list[int]] = {}
    for m, w in words.items():
        if w & FAULT_BITS:
            groups.setdefault(P.state_names(w & ~CubeState.HOME_OK), []).append(m)
    return "; ".join(f"module{'s' if len(ms) > 1 else ''} {', '.join(map(str, ms))} {', '.join(names)}"
                     for names, ms in groups.items()) or None


def _locked(method):
    """Run `method` holding the chain's lock (module doc: threads)."""
    @functools.wraps(method)
    def locked(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return locked


class _Step(NamedTuple):
    """A step sent: its target and its start and end, in host time (estimates)."""

    target: np.ndarray
    start: float
    end: float


class PowerCubeChain(Robot):
    """PowerCube modules `module_ids` (joint 1 first; None: discover) on `bus`, driving `arm` (module doc).

    `timeout` (s) per attempt and `retries` bound every exchange.  `enable` False: open only (module
    doc: start-up; `home` then goes to `enable()`).  `log` is a python-can writer recording the
    traffic; `owns_bus` makes `close()` shut the bus down; `bus_info` (interface, channel, bitrate)
    is what `describe()` reports of the bus (default: read from `bus`).
    """

    name = "powercube"
    realtime = True

    def __init__(self, bus: can.BusABC, module_ids=None, *, timeout: float = 0.05, retries: int = 2,
                 home: bool = False, home_timeout: float = 60.0, reset_attempts: int = 3, watchdog: bool = False,
                 arm: ArmModel | None = None, model_limits: JointLimits | None = None, max_velocity=None, max_acceleration=None,
                 feedback_max_age: float = 0.25, log: can.Listener | None = None, owns_bus: bool = False,
                 bus_info: dict | None = None, enable: bool = True, watchdog_period: float = 0.1,
                 keep_alive_timeout: float = 5.0, stop_timeout: float = 2.0,
                 discovery_patience: float = DISCOVERY_PATIENCE):
        super().__init__(arm)
        self._lock = threading.RLock()
        self.bus = bus
        self._link = CanLink(bus, log)
        self._owns_bus = owns_bus
        self._limits: JointLimits | None = None
        self._halt_owed = False
        self._steps: list[_Step] = []
        self._last_target: np.ndarray | None = None
        self._feedback: tuple[np.ndarray, float] | None = None
        self._velocity_mode = False
        self._moving = False  # motion commanded and not yet seen to end
        self._watchdog_armed = False
        self._refresher: threading.Thread | None = None
        self._refresher_stop = threading.Event()
        self._attended = 0.0
        self._short: list[int] = []
        self._unhomed: list[int] = []
        self._writes: list[tuple[int, list[float]]] = []
        self.enabled = False
        try:
            if not (timeout > 0 and retries >= 0 and reset_attempts >= 1 and home_timeout > 0
                    and feedback_max_age >= 0 and watchdog_period > 0 and keep_alive_timeout > 0
                    and stop_timeout > 0 and discovery_patience >= 0):
                raise ValueError("PowerCubeChain: timeout, home_timeout, watchdog_period, keep_alive_timeout, "
                                 "stop_timeout must be > 0, retries, feedback_max_age, discovery_patience >= 0, "
                                 f"reset_attempts >= 1 (got {timeout}, {home_timeout}, {watchdog_period}, "
                                 f"{keep_alive_timeout}, {stop_timeout}, {retries}, {feedback_max_age}, "
                                 f"{discovery_patience}, {reset_attempts})")
            self.timeout, self.retries, self.reset_attempts = float(timeout), int(retries), int(reset_attempts)
            self.home_timeout, self.feedback_max_age = float(home_timeout), float(feedback_max_age)
            self.watchdog, self.watchdog_period = bool(watchdog), float(watchdog_period)
            self.keep_alive_timeout, self.stop_timeout = float(keep_alive_timeout), float(stop_timeout)
            self.discovery_patience = float(discovery_patience)
            self.bus_info = dict(bus_info) if bus_info is not None else _bus_info(bus)
            if module_ids is None:
                module_ids = _discover(self._link, range(P.MIN_MODULE, P.MAX_MODULE + 1), self.timeout,
                                       self.discovery_patience)
                if not module_ids:
                    raise CommunicationTimeout(f"no PowerCube module answered on {self.bus_info['interface']} "
                                               f"channel {self.bus_info['channel']}")
            self.module_ids = [int(m) for m in module_ids]
            if not self.module_ids or len(set(self.module_ids)) != len(self.module_ids) or not all(
                    P.MIN_MODULE <= m <= P.MAX_MODULE for m in self.module_ids):
                raise ValueError(f"PowerCubeChain: module ids must be distinct, in 1..31, got {self.module_ids}")
            self._link.modules = frozenset(self.module_ids)
            self._fstep_keys = [(m, Cmd.SET_MOTION, Mode.FSTEP_ACK) for m in self.module_ids]
            self._model_limits = self._limits_of_model(arm, model_limits)
            self._writes = self._check_limit_writes(max_velocity, max_acceleration)
            words = self._state_words(self.module_ids)
            self._unhomed = [m for m in self.module_ids if not words[m] & CubeState.HOME_OK]
            self._set_limits(self._read_limits())
            if enable:
                self.enable(reset=False, home=home)
        except BaseException:
            self.close()
            raise

    @_locked
    def enable(self, reset: bool = False, home: bool = False) -> None:
        """Step 2 of the start-up (module doc): reset only with `reset`, home only with `home`, write the
        limits; then motion is allowed.  Idempotent."""
        why = self.needs_reset()
        if why is not None:
            if not reset:
                raise RobotHalted(f"{why}; enable(reset=True) resets the chain")
            self.reset()
        elif self.enabled:
            return
        if self._unhomed:
            if not home:
                m = self._unhomed[0]
                raise ModuleError(m, P.state_names(self._state_words([m])[m]),
                                  "not homed (no HOME_OK), so its limits are not valid: home the chain first, or "
                                  "enable it with home=True (--home)")
            self._home_modules(list(self._unhomed))
        for param, values in self._writes:
            self._exchange({(m, Cmd.SET_EXTENDED, param): P.set_extended(m, param, x)
                            for m, x in zip(self.module_ids, values)})
        self._set_limits(self._read_limits())
        self.enabled = True

    def _set_limits(self, limits: JointLimits) -> None:
        """The limits in force, and the step velocity bound the motion path checks (with its slack)."""
        self._limits = limits
        self._vmax = limits.max_velocity * (1.0 + VELOCITY_TOLERANCE)

    @staticmethod
    def discover(bus: can.BusABC, ids=range(1, 32), timeout: float = DISCOVERY_TIMEOUT,
                 log: can.Listener | None = None, patience: float = DISCOVERY_PATIENCE) -> list[int]:
        """Ids of the modules answering GetExtended(DefCubeVersion), sorted (`_discover`: each round listens
        max(timeout, DISCOVERY_TIMEOUT) s, the silent ones are asked twice; rounds go on for `patience` s
        while none answers)."""
        return _discover(CanLink(bus, log), ids, timeout, patience)

    # ------------------------------------------------------------ Robot: state
    @property
    def limits(self) -> JointLimits:
        return self._limits

    @property
    def acked_states(self) -> list[tuple[str, ...]]:
        """Short-state flag names per joint from the last motion acknowledgement (no bus traffic)."""
        return [P.short_state_names(b) for b in self._short]

    @_locked
    def joint_positions(self) -> np.ndarray:
        self._check_open()
        t = time.monotonic()
        q = self._read(Param.ACT_POS)
        if not self._velocity_mode:
            self._feedback = (q.copy(), t)
        return q

    @_locked
    def joint_velocities(self) -> np.ndarray:
        self._check_open()
        return self._read(Param.ACT_VEL)

    @_locked
    def state(self) -> list[JointState]:
        """Per joint (1..n): ActPos, ActVel and the CubeState flag names (reported, not raised)."""
        self._check_open()
        answers = self._exchange(_get_requests(self.module_ids, (Param.ACT_POS, Param.ACT_VEL, Param.CUBE_STATE)))
        get = Cmd.GET_EXTENDED
        return [JointState(j + 1, answers[(m, get, Param.ACT_POS)].value, answers[(m, get, Param.ACT_VEL)].value,
                           P.state_names(answers[(m, get, Param.CUBE_STATE)].value))
                for j, m in enumerate(self.module_ids)]

    def feedback_positions(self) -> np.ndarray:
        """The angles of the last FSTEP_ACKs (or position read) while ≤ `feedback_max_age` s old, else a read."""
        self._check_open()
        fb = self._feedback
        if fb is not None and time.monotonic() - fb[1] <= self.feedback_max_age:
            return fb[0].copy()
        return self.joint_positions()

    def step_start(self) -> np.ndarray:
        """Where the next step starts (module doc: step buffer)."""
        return self.step_starts()[0].copy()

    @_locked
    def needs_reset(self) -> str | None:
        """The modules reporting a fault bit, by id with their flags (their state words read, nothing
        written), and the chain's own latched halt in parentheses; None if the chain may move."""
        self._check_open()
        return self._reset_reason(self._state_words(self.module_ids))

    def _reset_reason(self, words: dict[int, int]) -> str | None:
        modules, latched = _why(words), self.halted
        if modules is None:
            return latched
        return modules if latched is None else f"{modules} ({latched})"

    @_locked
    def describe(self) -> dict:
        """`hal.base.Robot.describe`'s shape, read from the modules (positions and state words): each joint's
        id, angle, limits, state word in one word (`module_state`) and its flag names; the bus's known
        interface, channel and bitrate; and whether the watchdog is used."""
        self._check_open()
        q, words, lim = self._read(Param.ACT_POS), self._state_words(self.module_ids), self._limits
        joints = [{"joint": j + 1, "id": m, "position_deg": round(float(np.degrees(q[j])), 3),
                   "lower_deg": round(float(np.degrees(lim.lower[j])), 3),
                   "upper_deg": round(float(np.degrees(lim.upper[j])), 3),
                   "max_velocity_deg_s": round(float(np.degrees(lim.max_velocity[j])), 3),
                   "state": module_state(words[m]), "flags": list(P.state_names(words[m]))}
                  for j, m in enumerate(self.module_ids)]
        bus = {k: self.bus_info[k] for k in ("interface", "channel", "bitrate") if self.bus_info.get(k) is not None}
        return {"backend": self.name, "bus": bus, "halted": self._reset_reason(words), "joints": joints,
                "watchdog": self.watchdog}

    # ------------------------------------------------------------ Robot: motion hooks (and their lock)
    @_locked
    def move_to(self, q, duration: float) -> None:
        super().move_to(q, duration)

    @_locked
    def set_velocities(self, qd) -> None:
        super().set_velocities(qd)

    @_locked
    def halt(self) -> None:
        super().halt()

    @_locked
    def reset(self) -> None:
        super().reset()

    @_locked
    def home(self) -> None:
        super().home()

    def _move_to(self, q: np.ndarray, duration: float) -> float:
        ms = round(duration * 1000.0)
        if not 1 <= ms <= _MAX_STEP_MS:
            raise ValueError(f"move_to: duration {duration!r} s outside 0.001..{_MAX_STEP_MS / 1000} s")
        self._refuse_unhomed()
        vmax = self._vmax
        for start in self.step_starts():
            velocity = (q - start) * (1000.0 / ms)
            if not (np.abs(velocity) <= vmax).all():
                check_within(velocity, -vmax, vmax, "step velocity", self.joint_names)
        t = time.monotonic()
        answers = self._motion(dict(zip(self._fstep_keys, P.motion_frames(self.module_ids, Mode.FSTEP_ACK,
                                                                          q.tolist(), ms))))
        self._velocity_mode = False
        self._moving = True
        self._feedback = (np.array([a.value for a in answers], float), t)
        self._record_step(q, ms / 1000.0, t, any(a.state & _FULLBUFFER for a in answers))
        return ms / 1000.0

    def _set_velocities(self, qd: np.ndarray) -> None:
        self._refuse_unhomed()
        self._forget_motion()
        self._velocity_mode = self._moving = True
        self._motion({(m, Cmd.SET_MOTION, Mode.FVEL_ACK): P.set_motion(m, Mode.FVEL_ACK, float(v))
                      for m, v in zip(self.module_ids, qd)})

    def _halt(self) -> None:
        self._forget_motion()
        self._velocity_mode = self._moving = False
        self._send_halt_all(raise_error=True)

    def _reset(self) -> dict[int, int]:
        """Reset rounds until no fault bit remains; returns the state words.  Unhomed modules are noted
        (motion is refused for them), not an error: `home()` must stay possible."""
        try:
            self._settle_owed_halt()
            self._link.drain(lenient=True)  # what the fault left on the bus; pairing restarts here
        except RobotError as exc:
            self._fault(exc)
            raise
        self._forget_motion()
        self._velocity_mode = self._moving = False
        ids = self.module_ids
        for _ in range(self.reset_attempts):
            self._exchange({(m, Cmd.RESET, None): P.reset(m) for m in ids})
            words = self._state_words(ids)
            faulty = [m for m in ids if words[m] & FAULT_BITS]
            if not faulty:
                break
            logger.info("modules %s still faulted after Reset: %s", faulty,
                        {m: P.state_names(words[m]) for m in faulty})
        else:
            m = faulty[0]
            self._raise_fault(ModuleError(m, P.state_names(words[m]),
                                          f"fault remains after {self.reset_attempts} reset(s)"))
        self._unhomed = [m for m in ids if not words[m] & CubeState.HOME_OK]
        return words

    def _home(self) -> None:
        self._home_modules(self.module_ids)

    def wait(self, timeout: float | None = None) -> bool:
        """Poll the state words until no module is in motion; False if `timeout` s (None: no bound) passed
        first.  A fault seen while waiting halts an enabled chain and raises `ModuleError` (a halted
        chain waits for its modules to stand without raising).  Each poll holds the lock."""
        timeout = check_timeout(timeout, "wait")
        self._check_open()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock:
                self._check_open()
                self._attended = time.monotonic()
                words = self._state_words(self.module_ids)
                if self.halted is None and self.enabled:
                    self._check_words(words)
                if not any(w & MOTION_BITS for w in words.values()):
                    self._steps.clear()
                    self._moving = self._moving and self._velocity_mode
                    return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            time.sleep(_POLL)

    @_locked
    def keep_alive(self) -> None:
        """Read what the bus holds (another master, stray answers); with the watchdog and once enabled, the
        first call arms it (WatchdogRefreshAll) and starts the refresher (module doc: watchdog).  Every
        call marks the chain attended."""
        self._check_open()
        self._attended = time.monotonic()
        try:
            self._settle_owed_halt()
            self._link.drain()
            if self.watchdog and self.enabled and not self._watchdog_armed and self.halted is None:
                self._link.send(_WATCHDOG)
                self._watchdog_armed = True
                self._refresher = threading.Thread(target=self._refresh_loop, name="powercube-watchdog",
                                                   daemon=True)
                self._refresher.start()
        except RobotError as exc:
            self._fault(exc)
            raise

    def _refresh_loop(self) -> None:
        """The refresher thread: WatchdogRefreshAll every `watchdog_period` s while attended (module doc)."""
        while not self._refresher_stop.wait(self.watchdog_period):
            if time.monotonic() - self._attended > self.keep_alive_timeout:
                continue  # the loop stalled: the modules' watchdog is let run out
            with self._lock:
                if self._closed or self._refresher_stop.is_set():
                    return
                try:
                    self._link.send(_WATCHDOG)
                except BusError as exc:
                    self._fault(exc)
                    return

    def _close(self) -> None:
        """Stop the chain (module doc: `close()`), then end the refresher, the log and, if owned, the bus."""
        try:
            if self.enabled and self.halted is None and self._moving:
                self._stop_motion()
            elif self._halt_owed:
                with self._lock:
                    self._settle_owed_halt()
        except RobotError as exc:
            logger.error("PowerCube chain: stopping it on close failed: %s: %s", type(exc).__name__, exc)
        finally:
            self._refresher_stop.set()
            if self._refresher is not None and self._refresher is not threading.current_thread():
                self._refresher.join()
            with self._lock:
                self._link.close()
                if self._owns_bus:
                    self.bus.shutdown()
                    self._owns_bus = False

    def _stop_motion(self) -> None:
        """End velocity mode (FVEL_ACK 0), wait ≤ `stop_timeout` s for the modules to stand; HaltAll if not."""
        with self._lock:
            if self._velocity_mode:
                self._motion({(m, Cmd.SET_MOTION, Mode.FVEL_ACK): P.set_motion(m, Mode.FVEL_ACK, 0.0)
                              for m in self.module_ids})
                self._velocity_mode = False
        if not self.wait(self.stop_timeout):
            logger.warning("PowerCube chain still moving %g s after close(): HaltAll", self.stop_timeout)
            with self._lock:
                self._latch("still moving when closed")
                self._send_halt_all(raise_error=True)
        self._forget_motion()

    # ------------------------------------------------------------ step buffer
    @_locked
    def step_starts(self) -> list[np.ndarray]:
        """Where the next step may start, the likeliest first (module doc: step buffer): near the end
        of a running step with one queued, either target; a step must keep the limits from both."""
        self._check_open()
        now, margin = time.monotonic(), _START_MARGIN
        steps = self._steps
        while steps and steps[0].end + margin < now:
            steps.pop(0)
        if len(steps) == 2:
            running, queued = steps
            if running.end - margin > now:  # surely still running: the next step replaces the queued one
                return [running.target]
            both = [queued.target, running.target]
            return both if now >= running.end else both[::-1]
        if self._last_target is not None:
            return [self._last_target]
        return [self.feedback_positions()]

    def _record_step(self, q: np.ndarray, duration: float, t: float, queued: bool) -> None:
        if not queued:
            self._steps = [_Step(q, t, t + duration)]
        else:
            alive = [s for s in self._steps if s.end > t]
            last = self._last_target if self._last_target is not None else q
            running = alive[0] if alive else _Step(last, t, t)
            self._steps = [running, _Step(q, running.end, running.end + duration)]
        self._last_target = q

    def _forget_motion(self) -> None:
        self._steps = []
        self._last_target = None
        self._feedback = None

    # ------------------------------------------------------------ faults
    def _send_halt_all(self, raise_error: bool = False) -> None:
        try:
            self._link.send(_HALT_ALL)
            self._halt_owed = False
        except BusError as exc:
            self._halt_owed = True
            logger.error("HaltAll not sent (%s); it goes first at the next call that reaches the bus", exc)
            if raise_error:
                raise

    def _settle_owed_halt(self) -> None:
        if self._halt_owed:
            self._link.send(_HALT_ALL)
            self._halt_owed = False

    def _fault(self, exc: RobotError) -> None:
        """Latch, forget the motion and, once enabled, broadcast HaltAll (owed if the bus refuses it)."""
        self._latch(f"{type(exc).__name__}: {exc}")
        self._forget_motion()
        self._velocity_mode = self._moving = False
        logger.warning("PowerCube chain halted: %s: %s", type(exc).__name__, exc)
        if self.enabled:
            self._send_halt_all()

    def _raise_fault(self, exc: RobotError):
        self._fault(exc)
        raise exc

    def _refuse_unhomed(self) -> None:
        if self._unhomed:
            raise ModuleError(self._unhomed[0], (), "not homed (no HOME_OK): call home() first")

    def _check_words(self, words: dict[int, int]) -> None:
        for m, w in words.items():
            if w & FAULT_BITS:
                self._raise_fault(ModuleError(m, P.state_names(w), "fault reported; chain halted"))
            if not w & CubeState.HOME_OK and m not in self._unhomed:
                self._raise_fault(ModuleError(m, P.state_names(w), "lost HOME_OK (its limits are no longer "
                                                                   "valid); chain halted"))

    # ------------------------------------------------------------ bus work
    def _exchange(self, requests: dict) -> dict:
        """A paired exchange (`hal.powercube.link`) under the lock; any failure latches the chain and, once
        enabled, sends HaltAll."""
        with self._lock:
            try:
                self._settle_owed_halt()
                return self._link.exchange(requests, self.timeout, self.retries)
            except RobotError as exc:
                self._fault(exc)
                raise

    def _motion(self, requests: dict) -> list:
        """One motion command per module; the extended acks in joint order, NOT_OK ones checked."""
        answers = self._exchange(requests)
        acks = [answers[key] for key in requests]
        self._short = [a.state for a in acks]
        suspects = [key[0] for key, a in zip(requests, acks) if a.state & _NOT_OK]
        if suspects:
            self._check_words(self._state_words(suspects))
        return acks

    def _state_words(self, module_ids) -> dict[int, int]:
        answers = self._exchange(_get_requests(module_ids, (Param.CUBE_STATE,)))
        return {key[0]: a.value for key, a in answers.items()}

    def _read(self, param: int) -> np.ndarray:
        answers = self._exchange(_get_requests(self.module_ids, (param,)))
        return np.array([answers[(m, Cmd.GET_EXTENDED, param)].value for m in self.module_ids], float)

    def _home_modules(self, ids: list[int]) -> None:
        """Home `ids` and wait (≤ `home_timeout` s) until each reports HOME_OK and stands."""
        self._forget_motion()
        self._exchange({(m, Cmd.HOME, None): P.home(m) for m in ids})
        deadline = time.monotonic() + self.home_timeout
        while True:
            self._attended = time.monotonic()
            words = self._state_words(ids)
            for m, w in words.items():
                if w & FAULT_BITS:
                    self._raise_fault(ModuleError(m, P.state_names(w), "fault while homing; chain halted"))
            busy = [m for m in ids if not words[m] & CubeState.HOME_OK or words[m] & MOTION_BITS]
            if not busy:
                break
            if time.monotonic() >= deadline:
                self._raise_fault(ModuleError(busy[0], P.state_names(words[busy[0]]),
                                              f"homing not finished after {self.home_timeout} s; chain halted"))
            time.sleep(_POLL)
        self._unhomed = [m for m in self._unhomed if m not in ids]

    def _check_limit_writes(self, max_velocity, max_acceleration) -> list[tuple[int, list[float]]]:
        """The MaxVel / MaxAcc writes `enable()` makes: (parameter, one value per module), each checked
        positive and within the module's DefMaxVel / DefMaxAcc (read) now, before anything is written."""
        ids, n = self.module_ids, len(self.module_ids)
        writes = []
        for value, param, factory, what in ((max_velocity, Param.MAX_VEL, Param.DEF_MAX_VEL, "max_velocity"),
                                            (max_acceleration, Param.MAX_ACC, Param.DEF_MAX_ACC, "max_acceleration")):
            if value is None:
                continue
            v = np.asarray(value, float)
            if v.shape not in ((), (n,)):
                raise ValueError(f"{what}: one value or {n} (one per module), got shape {v.shape}")
            v = np.broadcast_to(v, (n,))
            bad = np.flatnonzero(~(np.isfinite(v) & (v > 0)))
            if bad.size:
                j = int(bad[0])
                raise ValueError(f"{what}: joint {j + 1} (module {ids[j]}) must be a positive number, got {v[j]}")
            limit = self._read(factory)
            over = np.flatnonzero(v > limit)
            if over.size:
                j = int(over[0])
                raise ValueError(f"{what}: joint {j + 1} (module {ids[j]}) {v[j]:.6g} is above the module's "
                                 f"factory limit {limit[j]:.6g}")
            writes.append((param, [float(x) for x in v]))
        return writes

    def _limits_of_model(self, arm: ArmModel | None, model_limits: JointLimits | None) -> JointLimits:
        """The model's limits for the chain's modules (module doc: arm model)."""
        n = len(self.module_ids)
        if model_limits is None:
            return arm_limits(arm, n, "powercube", "modules" if n > 1 else "module")
        if len(model_limits.lower) != n:
            raise ValueError(f"PowerCubeChain: {n} modules but model limits for {len(model_limits.lower)} joints; "
                             "pass model_limits= for this chain")
        return model_limits

    def _read_limits(self) -> JointLimits:
        """The modules' limits read and intersected with the model's (module doc: limits)."""
        ids, model = self.module_ids, self._model_limits
        params = (Param.MIN_POS, Param.MAX_POS, Param.MAX_VEL, Param.MAX_ACC)
        answers = self._exchange(_get_requests(ids, params))
        lo, hi, vel, acc = (np.array([answers[(m, Cmd.GET_EXTENDED, p)].value for m in ids], float) for p in params)
        for j, m in enumerate(ids):
            if not (lo[j] < hi[j] and vel[j] > 0 and acc[j] > 0):
                raise ProtocolError(f"module {m}: inconsistent limits MinPos={lo[j]} MaxPos={hi[j]} MaxVel={vel[j]} "
                                    f"MaxAcc={acc[j]}")
        lower, upper = _f32_inward(np.maximum(lo, model.lower), np.minimum(hi, model.upper))
        for j in np.flatnonzero(~(lower < upper)):
            raise ValueError(f"joint {j + 1} (module {ids[j]}): the module's limits [{lo[j]:.6g}, {hi[j]:.6g}] and "
                             f"the model's [{model.lower[j]:.6g}, {model.upper[j]:.6g}] do not overlap")
        #: MaxAcc of every module, within the model's acceleration limit where it states one (rad/s²), and the
        #: module's own limits, as read.
        self.max_acceleration = acc if model.max_acceleration is None else np.minimum(acc, model.max_acceleration)
        self.module_limits = JointLimits(lo, hi, vel)
        return JointLimits(lower, upper, np.minimum(vel, model.max_velocity), model.max_acceleration)


def _open_bus(given: dict) -> tuple[can.BusABC, dict]:
    """`can.Bus(**given)` and the configuration python-can resolves for it (config file, CAN_* variables)."""
    try:
        config = can.util.load_config(config=dict(given))
    except can.CanInterfaceNotImplementedError as exc:
        raise BusError(f"no usable CAN interface ({exc}): give one, or configure python-can (a config file such "
                       "as ~/.canrc, or CAN_INTERFACE / CAN_CHANNEL)") from None
    try:
        return can.Bus(**given), config
    except (can.CanError, OSError) as exc:
        raise BusError(f"cannot open the CAN bus (interface {config.get('interface')}, channel "
                       f"{config.get('channel')}): {type(exc).__name__}: {exc}") from exc


def open_powercube(interface: str | None = None, channel=None, bitrate: int | None = None, module_ids=None,
                   bus_options: dict | None = None, can_log: str | Path | None = None, home: bool = False,
                   watchdog: bool | None = None, enable: bool = True, arm: ArmModel | None = None,
                   **chain_kwargs) -> PowerCubeChain:
    """Open the bus, discover the modules if `module_ids` is None, and return a `PowerCubeChain` of the arm
    model `arm` (None: the PowerCube's) that owns (and closes) the bus and the optional traffic log.

    Only the bus settings given (`interface`, `channel`, `bitrate`, `bus_options` — any other
    `can.Bus` keyword) go to `can.Bus`, so python-can's own configuration supplies the rest as
    for every python-can tool.  `watchdog` None: on for every interface but the in-process
    `virtual` one.  `can_log`: a .asc, .blf or .log file written by python-can's `can.Logger`,
    readable with `can.LogReader`.  `enable` False: open only (module doc: start-up).  Other
    keywords go to `PowerCubeChain`.
    """
    if can_log is not None and Path(can_log).suffix.lower() not in LOG_SUFFIXES:
        raise ValueError(f"can_log {str(can_log)!r}: suffix must be one of {', '.join(LOG_SUFFIXES)}")
    given = {k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate)) if v is not None}
    options = dict(bus_options or {})
    if given.keys() & options.keys():
        raise ValueError(f"bus_options: {', '.join(sorted(given.keys() & options.keys()))} given twice")
    bus, config = _open_bus({**given, **options})
    try:
        log = can.Logger(str(can_log)) if can_log is not None else None
    except BaseException:
        bus.shutdown()
        raise
    info = {k: config.get(k) for k in ("interface", "channel", "bitrate")}
    if watchdog is None:
        watchdog = info["interface"] != "virtual"
    return PowerCubeChain(bus, module_ids, home=home, watchdog=watchdog, log=log, owns_bus=True, bus_info=info,
                          enable=enable, arm=arm, **chain_kwargs)  # closes both on failure
