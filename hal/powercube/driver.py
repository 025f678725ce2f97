"""`PowerCubeChain`: a `hal.Robot` over a chain of PowerCube modules on any python-can bus.

Init: Reset every module, optionally Home them, then read MinPos/MaxPos/MaxVel/MaxAcc
(`limits_from_modules`).  A control cycle (`move_to`) is one FSTEP_ACK to every module
sent first, then the answers collected (see `hal.powercube.link`).

Safety rules:
- Before any frame goes on the bus, targets are checked against the soft limits and the
  required step velocity |q − q_ref| / duration against MaxVel (`LimitViolation`); q_ref is
  the last commanded target (where a queued step starts), or the measured position when no
  step was commanded since reset or a velocity command.
- An extended acknowledge with NOT_OK makes the driver read that module's full state word;
  a state word with ERROR, HALTED, POWERFAULT/POW_*, BEYOND_SOFT or BEYOND_HARD raises
  `ModuleError`.  That, a `CommunicationTimeout` (after retries) or a `ProtocolError`
  (malformed answer) first broadcasts HaltAll (0x100, [0x02]); from then on the chain
  refuses motion (`ModuleError` naming the cause) until `reset()` succeeds.  `halt()`
  also latches the refusal.
- Optional watchdog: a thread broadcasting WatchdogRefreshAll every `watchdog_period` s.
"""
from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import can
import numpy as np

from hal.base import JointState, Robot, check_within, joint_vector
from hal.errors import CommunicationTimeout, ModuleError, ProtocolError
from hal.powercube import protocol as P
from hal.powercube.link import CanLink
from hal.powercube.protocol import FAULT_BITS, MOTION_BITS, AllCmd, CubeState, Mode, Param, ShortState
from rigmodel.kinematics import DEFAULT_LOWER, DEFAULT_UPPER, JointLimits

LOG_SUFFIXES = (".asc", ".blf", ".log")
_HALT_ALL = P.broadcast(AllCmd.HALT_ALL)
_WATCHDOG = P.broadcast(AllCmd.WATCHDOG_REFRESH_ALL)
_MAX_STEP_MS = 0xFFFF


def _get_requests(module_ids, params) -> dict:
    return {(m, P.Cmd.GET_EXTENDED, p): P.get_extended(m, p) for m in module_ids for p in params}


class PowerCubeChain(Robot):
    """PowerCube modules `module_ids` (joint 1 first) on `bus`.

    `timeout` (s) per attempt and `retries` bound every exchange.  `log` is a
    `can.Listener` recording the traffic; `owns_bus` makes `close()` shut the bus down.
    """

    def __init__(self, bus: can.BusABC, module_ids, *, timeout: float = 0.05, retries: int = 2,
                 home: bool = False, watchdog_period: float | None = None, limits_from_modules: bool = True,
                 log: can.Listener | None = None, owns_bus: bool = False):
        self.bus = bus
        self._link = CanLink(bus, log)
        self._owns_bus = owns_bus
        self._watchdog: threading.Thread | None = None
        self._watchdog_stop = threading.Event()
        try:
            self.module_ids = [int(m) for m in module_ids]
            if not self.module_ids or len(set(self.module_ids)) != len(self.module_ids) or not all(
                    P.MIN_MODULE <= m <= P.MAX_MODULE for m in self.module_ids):
                raise ValueError(f"PowerCubeChain: module ids must be distinct, in 1..31, got {self.module_ids}")
            if not timeout > 0 or retries < 0:
                raise ValueError(f"PowerCubeChain: timeout must be > 0 and retries ≥ 0 (got {timeout}, {retries})")
            self.timeout, self.retries = float(timeout), int(retries)
            self._init(home, watchdog_period, limits_from_modules)
        except BaseException:
            self.close()
            raise

    def _init(self, home: bool, watchdog_period: float | None, limits_from_modules: bool) -> None:
        self._fault: str | None = None
        self._positions = np.zeros(len(self.module_ids))
        self._short = [0] * len(self.module_ids)
        self._reference: np.ndarray | None = None
        self.reset()
        if home:
            self.home()
        self._limits = self._read_limits() if limits_from_modules else self._default_limits()
        #: MaxAcc of every module (rad/s²), or None when limits are not read from the modules.
        self.max_acceleration = self._read(Param.MAX_ACC) if limits_from_modules else None
        if watchdog_period is not None:
            self._start_watchdog(float(watchdog_period))

    # ------------------------------------------------------------ discovery
    @staticmethod
    def discover(bus: can.BusABC, ids=range(1, 32), timeout: float = 0.02, log: can.Listener | None = None) -> list[int]:
        """Ids of the modules answering GetExtended(DefCubeVersion) within `timeout` s, sorted."""
        requests = _get_requests([int(m) for m in ids], [Param.DEF_CUBE_VERSION])
        return sorted(key[0] for key in CanLink(bus, log).exchange(requests, timeout, 0, required=False))

    # ------------------------------------------------------------ Robot API
    @property
    def limits(self) -> JointLimits:
        return self._limits

    @property
    def acked_positions(self) -> np.ndarray:
        """Positions from the last extended acknowledge (no bus traffic)."""
        return self._positions.copy()

    @property
    def acked_states(self) -> list[tuple[str, ...]]:
        """Short-state flag names per joint from the last extended acknowledge (no bus traffic)."""
        return [P.short_state_names(b) for b in self._short]

    def joint_positions(self) -> np.ndarray:
        return self._read(Param.ACT_POS)

    def joint_velocities(self) -> np.ndarray:
        return self._read(Param.ACT_VEL)

    def state(self) -> list[JointState]:
        """Per joint (1..n): ActPos, ActVel and the CubeState flag names (reported, not raised)."""
        answers = self._exchange(_get_requests(self.module_ids, (Param.ACT_POS, Param.ACT_VEL, Param.CUBE_STATE)))
        get = P.Cmd.GET_EXTENDED
        return [JointState(j + 1, answers[(m, get, Param.ACT_POS)].value, answers[(m, get, Param.ACT_VEL)].value,
                           P.state_names(answers[(m, get, Param.CUBE_STATE)].value))
                for j, m in enumerate(self.module_ids)]

    def move_to(self, q, duration: float) -> None:
        """FSTEP_ACK to every module (reach q in `duration` s, rounded to ms); returns when all acknowledged."""
        q = joint_vector(q, len(self.module_ids), "target")
        ms = round(float(duration) * 1000.0)
        if not 1 <= ms <= _MAX_STEP_MS:
            raise ValueError(f"move_to: duration {duration!r} s outside 0.001..{_MAX_STEP_MS / 1000} s")
        lim = self._limits
        check_within(q, lim.lower, lim.upper, "position")
        ref = self._reference if self._reference is not None else self._positions
        vmax = lim.max_velocity
        check_within((q - ref) * (1000.0 / ms), -vmax, vmax, "step velocity")
        self._refuse_if_faulted()
        self._motion({(m, P.Cmd.SET_MOTION, Mode.FSTEP_ACK): P.set_motion(m, Mode.FSTEP_ACK, float(v), ms)
                      for m, v in zip(self.module_ids, q)})
        self._reference = q

    def set_velocities(self, qd) -> None:
        """FVEL_ACK to every module; |qd| must be within MaxVel."""
        qd = joint_vector(qd, len(self.module_ids), "velocity")
        vmax = self._limits.max_velocity
        check_within(qd, -vmax, vmax, "velocity")
        self._refuse_if_faulted()
        self._motion({(m, P.Cmd.SET_MOTION, Mode.FVEL_ACK): P.set_motion(m, Mode.FVEL_ACK, float(v))
                      for m, v in zip(self.module_ids, qd)})
        self._reference = None

    def wait(self, timeout: float | None = None, poll: float = 0.002) -> bool:
        """Poll the state words until no module is in motion; False if `timeout` s passed first.

        A fault seen while waiting halts the chain and raises `ModuleError`.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            words = self._state_words(self.module_ids)
            self._raise_on_faults(words)
            if not any(w & MOTION_BITS for w in words.values()):
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False
            time.sleep(poll)

    def halt(self) -> None:
        """Broadcast HaltAll; motion is refused until `reset()`."""
        self._link.send(_HALT_ALL)
        self._fault = self._fault or "halt() was called"

    def reset(self) -> None:
        """Reset every module (echo checked), then verify no fault bit remains; clears the motion refusal."""
        self._exchange({(m, P.Cmd.RESET, None): P.reset(m) for m in self.module_ids})
        words = self._state_words(self.module_ids)
        self._fault = None
        self._raise_on_faults(words)
        self._positions = self._read(Param.ACT_POS)
        self._reference = None

    def home(self, timeout: float = 60.0) -> None:
        """Home every module and wait (≤ `timeout` s) until all report HOME_OK and stand still."""
        self._refuse_if_faulted()
        self._exchange({(m, P.Cmd.HOME, None): P.home(m) for m in self.module_ids})
        deadline = time.monotonic() + timeout
        while True:
            words = self._state_words(self.module_ids)
            self._raise_on_faults(words)
            if all(w & CubeState.HOME_OK and not w & MOTION_BITS for w in words.values()):
                break
            if time.monotonic() >= deadline:
                self._halt_after(f"homing not finished after {timeout} s")
                raise CommunicationTimeout(f"homing not finished after {timeout} s")
            time.sleep(0.002)
        self._positions = self._read(Param.ACT_POS)
        self._reference = None

    def close(self) -> None:
        """Stop the watchdog, then release the log and (if owned) the bus.  Sends nothing."""
        if self._watchdog is not None:
            self._watchdog_stop.set()
            self._watchdog.join()
            self._watchdog = None
        if self._link.log is not None:
            self._link.log.stop()
            self._link.log = None
        if self._owns_bus:
            self.bus.shutdown()
            self._owns_bus = False

    @property
    def faulted(self) -> str | None:
        """Why motion is refused (until reset), or None."""
        return self._fault

    # ------------------------------------------------------------ internals
    def _refuse_if_faulted(self) -> None:
        if self._fault is not None:
            raise ModuleError("chain", ("HALTED",), f"motion refused until reset(): {self._fault}")

    def _halt_after(self, cause: str) -> None:
        self._fault = cause
        with contextlib.suppress(can.CanError, OSError):
            self._link.send(_HALT_ALL)

    def _exchange(self, requests: dict) -> dict:
        """An exchange that halts the chain on timeout or malformed answers."""
        try:
            return self._link.exchange(requests, self.timeout, self.retries)
        except (CommunicationTimeout, ProtocolError) as exc:
            self._halt_after(f"{type(exc).__name__}: {exc}")
            raise

    def _motion(self, requests: dict) -> None:
        """Send one motion command per module, decode the extended acks, halt on any fault."""
        answers = self._exchange(requests)
        suspects = []
        for j, key in enumerate(requests):
            ans = answers[key]
            self._positions[j] = ans.value
            self._short[j] = ans.state
            if ans.state & ShortState.NOT_OK:
                suspects.append(key[0])
        if suspects:
            self._raise_on_faults(self._state_words(suspects))

    def _state_words(self, module_ids) -> dict[int, int]:
        answers = self._exchange(_get_requests(module_ids, (Param.CUBE_STATE,)))
        return {key[0]: a.value for key, a in answers.items()}

    def _raise_on_faults(self, words: dict[int, int]) -> None:
        for m, w in words.items():
            if w & FAULT_BITS:
                names = P.state_names(w)
                self._halt_after(f"module {m} reported {', '.join(names)}")
                raise ModuleError(m, names, "fault reported; chain halted")

    def _read(self, param: int) -> np.ndarray:
        answers = self._exchange(_get_requests(self.module_ids, (param,)))
        return np.array([answers[(m, P.Cmd.GET_EXTENDED, param)].value for m in self.module_ids], float)

    def _read_limits(self) -> JointLimits:
        params = (Param.MIN_POS, Param.MAX_POS, Param.MAX_VEL)
        answers = self._exchange(_get_requests(self.module_ids, params))
        lo, hi, vel = (np.array([answers[(m, P.Cmd.GET_EXTENDED, p)].value for m in self.module_ids]) for p in params)
        for j, m in enumerate(self.module_ids):
            if not (lo[j] < hi[j] and vel[j] > 0):
                raise ProtocolError(f"module {m}: inconsistent limits MinPos={lo[j]} MaxPos={hi[j]} MaxVel={vel[j]}")
        return JointLimits(lo, hi, vel)

    def _default_limits(self) -> JointLimits:
        n = len(self.module_ids)
        if n > len(DEFAULT_LOWER):
            raise ValueError(f"PowerCubeChain: no default limits for {n} joints; use limits_from_modules=True")
        return JointLimits(DEFAULT_LOWER[:n], DEFAULT_UPPER[:n], JointLimits().max_velocity[:n])

    def _start_watchdog(self, period: float) -> None:
        if not period > 0:
            raise ValueError(f"watchdog_period must be > 0, got {period}")

        def refresh():
            while not self._watchdog_stop.wait(period):
                with contextlib.suppress(can.CanError, OSError):
                    self._link.send(_WATCHDOG)

        self._watchdog_stop.clear()
        self._watchdog = threading.Thread(target=refresh, name="powercube-watchdog", daemon=True)
        self._watchdog.start()


def open_powercube(interface: str = "virtual", channel="vservo", bitrate: int = 1_000_000, module_ids=None,
                   can_log: str | Path | None = None, **chain_kwargs) -> PowerCubeChain:
    """Open `can.Bus(interface=…, channel=…, bitrate=…)`, discover modules if `module_ids` is None,
    and return a `PowerCubeChain` that owns (and closes) the bus and the optional traffic log.

    `can_log`: a .asc, .blf or .log file written with python-can's `can.Logger`, readable by
    `can.LogReader`.
    """
    if can_log is not None and Path(can_log).suffix.lower() not in LOG_SUFFIXES:
        raise ValueError(f"can_log {str(can_log)!r}: suffix must be one of {', '.join(LOG_SUFFIXES)}")
    bus = can.Bus(interface=interface, channel=channel, bitrate=bitrate)
    log = None
    try:
        log = can.Logger(str(can_log)) if can_log is not None else None
        if module_ids is None:
            module_ids = PowerCubeChain.discover(bus, timeout=chain_kwargs.get("timeout", 0.05), log=log)
            if not module_ids:
                raise CommunicationTimeout(f"no PowerCube module answered on {interface}:{channel}")
    except BaseException:
        if log is not None:
            log.stop()
        bus.shutdown()
        raise
    return PowerCubeChain(bus, module_ids, log=log, owns_bus=True, **chain_kwargs)  # closes both on failure
