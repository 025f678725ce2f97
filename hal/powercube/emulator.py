"""A chain of emulated PowerCube modules answering the protocol on a python-can bus, in a thread.

    with EmulatedChain({"interface": "virtual", "channel": "test"}, range(1, 8)) as emu:
        ...                      # a driver on its own bus of the same channel talks to it
        emu.positions()          # emulated joint angles now (e.g. for a simulated camera)

`start_emulated_chain(interface, channel, module_ids, initial_positions)` starts one (the
in-process chain behind `--interface virtual`).  Motion is analytic (position as a function
of time since the command, `hal.motion`), so there is no simulation tick.

The emulator never stops answering: a frame on an identifier of its modules (put/get) or the
broadcast identifier that does not decode — remote frames included — is counted in
`malformed` and ignored, as a module ignores what it cannot parse; frames on other
identifiers, error frames and extended identifiers are not for it.  Every well-formed request
gets its module's answer; should carrying one out fail, the module enters ERROR and still
answers (`EmulatedModule.error_answer`, counted in `internal_errors`).  Receive and send
failures of the bus are counted in `bus_errors` and the thread goes on.

A received HaltAll, or a module's own Halt, is logged (`logging.warning`, naming the modules)
and counted (`broadcasts`, `halts`); `final_states()` says where each module ended.

Modules start homed (HOME_OK) unless `homed=False`.  Watchdog: after its first
WatchdogRefreshAll a module halts when no refresh came for `watchdog_timeout` s (default
1.0 s — the protocol page gives no figure; ten periods of the 0.1 s servo loop; None or 0:
no watchdog).

Fault injection (each applies to the next matching answers, `module=None` = any module):
`drop_answers(n)`, `delay_answers(n, seconds)` (the module's later answers wait behind the
delayed one: a module answers in order), `duplicate_answers(n)` (sent twice),
`remote_answers(n)` (a remote frame on the answer identifier instead of the answer),
`corrupt_answer()` (the answer loses its last byte, so it no longer decodes), `silence(module)`
(receives and answers nothing), `inject_error(module)` (ERROR plus a cause bit, motion stops),
`inject_power_fault(module)` (POWERFAULT plus a POW_* bit, motion stops).  Reset clears
injected error and power faults, unless `resist_resets(module, n)` makes the next n Resets fail.
"""
from __future__ import annotations

import collections
import heapq
import itertools
import logging
import threading
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING

import can
import numpy as np

from hal.base import arm_limits, default_arm
from hal.errors import ProtocolError
from hal.powercube.emulated_module import EmulatedModule
from hal.powercube.protocol import (
    ALL_ID,
    GET_BASE,
    MAX_MODULE,
    MIN_MODULE,
    PUT_BASE,
    AllCmd,
    Broadcast,
    Cmd,
    CubeState,
    Frame,
    Request,
    decode_request,
    encode_answer,
    state_names,
)
from rigmodel.kinematics import JointLimits

if TYPE_CHECKING:
    from rigmodel.arm import ArmModel

logger = logging.getLogger(__name__)

#: Default watchdog timeout of the emulated modules (s).
WATCHDOG_TIMEOUT = 1.0
_FAULT_KINDS = ("drop", "delay", "duplicate", "remote", "corrupt")


#: The emulated modules' MaxAcc (rad/s²) where the arm model states no acceleration limit.
MAX_ACCELERATION = 4.0


def default_limits(n: int) -> JointLimits:
    """The PowerCube model's limits (`hal.base.default_arm`) for n modules, its joints repeated beyond its own."""
    model = default_arm().limits
    return JointLimits(np.resize(model.lower, n), np.resize(model.upper, n), np.resize(model.max_velocity, n))


class _AnswerFault:
    __slots__ = ("kind", "module", "remaining", "delay")

    def __init__(self, kind: str, module: int | None, remaining: int, delay: float = 0.0):
        self.kind, self.module, self.remaining, self.delay = kind, module, remaining, delay


class EmulatedChain:
    """Emulated modules `module_ids` on `bus` (a `can.BusABC`, or a dict of `can.Bus` keyword arguments).

    Joint i (in `module_ids` order; default 1..n for the n joints of `arm`, the PowerCube's model when
    None) gets limits.lower[i]/upper[i]/max_velocity[i] (default: the model's, a chain of `arm.n`
    modules; without `arm`, `default_limits`), the acceleration limit `max_acceleration` (scalar or
    per joint, rad/s²; default the model's where it states one, else `MAX_ACCELERATION`) and starts
    at `initial_positions[i]` (default `arm.home`; without `arm`, 0).  A bus given as a dict is
    opened and closed by the chain.
    """

    def __init__(self, bus, module_ids=None, *, arm: ArmModel | None = None, limits: JointLimits | None = None,
                 initial_positions=None, max_acceleration=None, homed: bool = True,
                 home_duration: float = 0.05, watchdog_timeout: float | None = WATCHDOG_TIMEOUT,
                 poll_interval: float = 0.02):
        ids = [int(m) for m in (range(1, (arm or default_arm()).n + 1) if module_ids is None else module_ids)]
        if not ids or len(set(ids)) != len(ids) or not all(MIN_MODULE <= m <= MAX_MODULE for m in ids):
            raise ValueError(f"emulator: module ids must be distinct and in {MIN_MODULE}..{MAX_MODULE}, got {ids}")
        n = len(ids)
        if limits is None:
            limits = default_limits(n) if arm is None else arm_limits(arm, n, "emulator", "modules")
        if limits.lower.shape != (n,):
            raise ValueError(f"emulator: {n} modules but limits for {limits.lower.shape[0]} joints")
        if initial_positions is None:
            initial_positions = np.zeros(n) if arm is None else arm.home
        q0 = np.asarray(initial_positions, float)
        if max_acceleration is None:
            max_acceleration = MAX_ACCELERATION if limits.max_acceleration is None else limits.max_acceleration
        acc = np.broadcast_to(np.asarray(max_acceleration, float), (n,))
        if q0.shape != (n,):
            raise ValueError(f"emulator: initial_positions needs {n} values, got shape {q0.shape}")
        bad = np.flatnonzero(limits.violations(q0))
        if bad.size:
            raise ValueError(f"emulator: initial position of joint {bad[0] + 1} outside its limits")
        if watchdog_timeout is not None and not watchdog_timeout >= 0:
            raise ValueError(f"emulator: watchdog_timeout must be ≥ 0 s (0: none), got {watchdog_timeout}")
        self.watchdog_timeout = watchdog_timeout or None
        self.modules = {m: EmulatedModule(m, limits.lower[i], limits.upper[i], limits.max_velocity[i], acc[i],
                                          q0[i], homed=homed, home_duration=home_duration,
                                          watchdog_timeout=self.watchdog_timeout)
                        for i, m in enumerate(ids)}
        self._addressed = frozenset([ALL_ID, *(PUT_BASE + m for m in ids), *(GET_BASE + m for m in ids)])
        self._owns_bus = isinstance(bus, Mapping)
        self.bus = can.Bus(**bus) if self._owns_bus else bus
        self._poll = float(poll_interval)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._faults: list[_AnswerFault] = []
        self._silent: set[int] = set()
        self._delayed: list[tuple[float, int, can.Message]] = []
        self._busy_until: dict[int, float] = {}
        self._seq = itertools.count()
        self._handled = threading.Condition()
        self.received = 0  # frames read from the bus and handled (answered, counted or ignored)
        self.malformed = 0
        self.answered = 0
        self.internal_errors = 0
        self.bus_errors = 0
        self.broadcasts: collections.Counter = collections.Counter()  # AllCmd → count received
        self.halts: collections.Counter = collections.Counter()  # module → its own Halt requests received
        self.baud_rate: int | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> EmulatedChain:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="powercube-emulator", daemon=True)
            self._thread.start()
        return self

    def wait_received(self, count: int, timeout: float) -> bool:
        """Block until `count` frames in all have been read and handled, or `timeout` s pass; True if they were."""
        with self._handled:
            return self._handled.wait_for(lambda: self.received >= count, timeout)

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._owns_bus:
            self.bus.shutdown()
            self._owns_bus = False

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        return False

    @property
    def module_ids(self) -> list[int]:
        return list(self.modules)

    @property
    def pending_answers(self) -> int:
        """Answers held back (delayed) and not sent yet."""
        return len(self._delayed)

    def positions(self) -> np.ndarray:
        """Emulated joint angles now, in module order (rad)."""
        with self._lock:
            t = time.monotonic()
            return np.array([mod.at(t)[0] for mod in self.modules.values()])

    def state_words(self) -> dict[int, int]:
        """Full state word of every module now."""
        with self._lock:
            t = time.monotonic()
            return {m: mod.state_word(t) for m, mod in self.modules.items()}

    def final_states(self) -> list[dict]:
        """Each module now: {module, position_deg (rounded to 0.001°), flags (its state word's names)}."""
        with self._lock:
            t = time.monotonic()
            return [{"module": m, "position_deg": round(float(np.degrees(mod.at(t)[0])), 3),
                     "flags": list(state_names(mod.state_word(t)))} for m, mod in self.modules.items()]

    # ------------------------------------------------------------ fault injection
    def drop_answers(self, n: int = 1, module: int | None = None) -> None:
        self._add_fault(_AnswerFault("drop", module, n))

    def delay_answers(self, n: int = 1, delay: float = 0.1, module: int | None = None) -> None:
        self._add_fault(_AnswerFault("delay", module, n, float(delay)))

    def duplicate_answers(self, n: int = 1, module: int | None = None) -> None:
        self._add_fault(_AnswerFault("duplicate", module, n))

    def remote_answers(self, n: int = 1, module: int | None = None) -> None:
        self._add_fault(_AnswerFault("remote", module, n))

    def corrupt_answer(self, module: int | None = None) -> None:
        self._add_fault(_AnswerFault("corrupt", module, 1))

    def silence(self, module: int, silent: bool = True) -> None:
        """Make a module go silent (it neither acts on nor answers any frame), or speak again."""
        self._module(module)
        with self._lock:
            (self._silent.add if silent else self._silent.discard)(module)

    def inject_error(self, module: int, cause: CubeState = CubeState.TOW_ERROR) -> None:
        """The module enters ERROR (with a cause bit) and stops."""
        self._latch(module, CubeState.ERROR | cause)

    def inject_power_fault(self, module: int, kind: CubeState = CubeState.POW_VOLT_ERR) -> None:
        """The module reports POWERFAULT with a POW_* bit and stops."""
        self._latch(module, CubeState.POWERFAULT | kind)

    def resist_resets(self, module: int, resets: int = 1) -> None:
        """The module's next `resets` Resets leave its fault bits in place (a fault that needs several)."""
        mod = self._module(module)
        with self._lock:
            mod.resets_resisted = int(resets)

    def _module(self, module: int) -> EmulatedModule:
        try:
            return self.modules[module]
        except KeyError:
            raise ValueError(f"emulator: no module {module} (have {self.module_ids})") from None

    def _latch(self, module: int, flags: int) -> None:
        mod = self._module(module)
        with self._lock:
            mod.freeze(time.monotonic(), int(flags))

    def _add_fault(self, fault: _AnswerFault) -> None:
        if fault.module is not None:
            self._module(fault.module)
        if fault.remaining < 1:
            raise ValueError(f"emulator: fault count must be ≥ 1, got {fault.remaining}")
        with self._lock:
            self._faults.append(fault)

    def _take_fault(self, module: int) -> _AnswerFault | None:
        for fault in self._faults:
            if fault.module is None or fault.module == module:
                fault.remaining -= 1
                if fault.remaining == 0:
                    self._faults.remove(fault)
                return fault
        return None

    # ------------------------------------------------------------ thread
    def _run(self) -> None:
        clock = time.monotonic
        while not self._stop.is_set():
            timeout = self._poll
            if self._delayed:
                timeout = max(0.0, min(timeout, self._delayed[0][0] - clock()))
            try:
                msg = self.bus.recv(timeout)
            except (can.CanError, OSError, ValueError) as exc:  # e.g. a datagram that is no CAN message
                self.bus_errors += 1
                logger.warning("emulator: receive failed (%s: %s)", type(exc).__name__, exc)
                self._stop.wait(self._poll)
                continue
            if self._delayed:
                self._flush_delayed(clock())
            if msg is not None:
                try:
                    self._on_message(msg)
                except Exception:  # the emulator must keep answering whatever happened to one frame
                    self.internal_errors += 1
                    logger.exception("emulator: frame 0x%03X not handled", msg.arbitration_id)
                with self._handled:
                    self.received += 1
                    self._handled.notify_all()

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            self._send(heapq.heappop(self._delayed)[2])

    def _on_message(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_extended_id or msg.arbitration_id not in self._addressed:
            return
        if msg.is_remote_frame:
            self.malformed += 1
            return
        try:
            req = decode_request(msg.arbitration_id, msg.data)
        except ProtocolError:
            self.malformed += 1
            return
        with self._lock:
            t = time.monotonic()
            if isinstance(req, Broadcast):
                self.broadcasts[req.command] += 1
                if req.rate is not None:
                    self.baud_rate = req.rate
                heard = [m for m in self.modules if m not in self._silent]
                for m in heard:
                    self.modules[m].broadcast(req.command, t)
                if req.command == AllCmd.HALT_ALL:
                    logger.warning("emulator: HaltAll received: modules %s halted", ", ".join(map(str, heard)))
                return
            if req.module in self._silent:
                return
            if req.command == Cmd.HALT:
                self.halts[req.module] += 1
                logger.warning("emulator: module %d: Halt received, halted", req.module)
            frame = self._answer(self.modules[req.module], req, t)
            fault = self._take_fault(req.module) if self._faults else None
        self._emit(req.module, frame, fault)

    def _answer(self, mod: EmulatedModule, req: Request, t: float) -> Frame:
        try:
            return encode_answer(mod.handle(req, t))
        except Exception:
            self.internal_errors += 1
            logger.exception("emulator: module %d could not carry out %r; it enters ERROR", mod.id, req)
            return encode_answer(mod.error_answer(req, t))

    def _emit(self, module: int, frame: Frame, fault: _AnswerFault | None) -> None:
        msgs = [can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False)]
        now = time.monotonic()
        self._flush_delayed(now)
        due = now
        if fault is not None:
            if fault.kind == "drop":
                return
            if fault.kind == "corrupt":
                msgs = [can.Message(arbitration_id=frame.id, data=frame.data[:-1], is_extended_id=False)]
            elif fault.kind == "remote":
                msgs = [can.Message(arbitration_id=frame.id, is_remote_frame=True, dlc=len(frame.data),
                                    is_extended_id=False)]
            elif fault.kind == "duplicate":
                msgs = msgs * 2
            elif fault.kind == "delay":
                due = now + fault.delay
        due = max(due, self._busy_until.get(module, 0.0))
        if due <= now:
            for msg in msgs:
                self._send(msg)
            return
        self._busy_until[module] = due
        for msg in msgs:
            heapq.heappush(self._delayed, (due, next(self._seq), msg))

    def _send(self, msg: can.Message) -> None:
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.bus_errors += 1
            logger.warning("emulator: send of 0x%03X failed (%s: %s)", msg.arbitration_id, type(exc).__name__, exc)
            return
        self.answered += 1


def start_emulated_chain(interface: str, channel, module_ids, initial_positions=None, *,
                         bus_options: dict | None = None, **kwargs) -> EmulatedChain:
    """A started `EmulatedChain` of `module_ids` on `can.Bus(interface=…, channel=…, **bus_options)`
    at `initial_positions` (None: zeros); `stop()` ends it.  Other keywords go to `EmulatedChain`."""
    config = {"interface": interface, "channel": channel, **(bus_options or {})}
    return EmulatedChain(config, module_ids, initial_positions=initial_positions, **kwargs).start()
