"""A chain of emulated PowerCube modules answering the protocol on a python-can bus, in a thread.

    with EmulatedChain({"interface": "virtual", "channel": "test"}, range(1, 8)) as emu:
        ...                      # a driver on its own bus of the same channel talks to it
        emu.positions()          # emulated joint angles now (e.g. for a simulated camera)

Motion is analytic (position as a function of time since the command, see
`hal.powercube.motion`), so there is no simulation tick.  Frames that do not decode
are counted in `malformed` and ignored, as a module ignores what it cannot parse.

Fault injection (each applies to the next matching answers, `module=None` = any module):
`drop_answers(n)`, `delay_answers(n, seconds)`, `corrupt_answer()` (the answer loses its
last byte, so it no longer decodes), `silence(module)` (receives and answers nothing),
`inject_error(module)` (ERROR plus a cause bit, motion stops), `inject_power_fault(module)`
(POWERFAULT plus a POW_* bit, motion stops).  Reset clears injected error and power faults.
"""
from __future__ import annotations

import collections
import heapq
import itertools
import threading
import time
from collections.abc import Mapping

import can
import numpy as np

from hal.errors import ProtocolError
from hal.powercube.emulated_module import EmulatedModule
from hal.powercube.protocol import (MAX_MODULE, MIN_MODULE, Answer, Broadcast, CubeState, Frame, decode_request,
                                    encode_answer)
from rigmodel.kinematics import JointLimits


class _AnswerFault:
    __slots__ = ("kind", "module", "remaining", "delay")

    def __init__(self, kind: str, module: int | None, remaining: int, delay: float = 0.0):
        self.kind, self.module, self.remaining, self.delay = kind, module, remaining, delay


class EmulatedChain:
    """Emulated modules `module_ids` on `bus` (a `can.BusABC`, or a dict of `can.Bus` keyword arguments).

    Joint i (in `module_ids` order) gets limits.lower[i]/upper[i]/max_velocity[i], the
    acceleration limit `max_acceleration` (scalar or per joint, rad/s²) and starts at
    `initial_positions[i]` (default 0).  A bus given as a config is opened and closed by the chain.
    """

    def __init__(self, bus, module_ids=range(1, 8), *, limits: JointLimits | None = None,
                 initial_positions=None, max_acceleration=4.0, homed: bool = True,
                 home_duration: float = 0.05, poll_interval: float = 0.02):
        ids = [int(m) for m in module_ids]
        if not ids or len(set(ids)) != len(ids) or not all(MIN_MODULE <= m <= MAX_MODULE for m in ids):
            raise ValueError(f"emulator: module ids must be distinct and in {MIN_MODULE}..{MAX_MODULE}, got {ids}")
        limits = limits if limits is not None else JointLimits()
        n = len(ids)
        if limits.lower.shape != (n,):
            raise ValueError(f"emulator: {n} modules but limits for {limits.lower.shape[0]} joints")
        q0 = np.zeros(n) if initial_positions is None else np.asarray(initial_positions, float)
        acc = np.broadcast_to(np.asarray(max_acceleration, float), (n,))
        if q0.shape != (n,):
            raise ValueError(f"emulator: initial_positions needs {n} values, got shape {q0.shape}")
        bad = np.flatnonzero(limits.violations(q0))
        if bad.size:
            raise ValueError(f"emulator: initial position of joint {bad[0] + 1} outside its limits")
        self.modules = {m: EmulatedModule(m, limits.lower[i], limits.upper[i], limits.max_velocity[i], acc[i],
                                          q0[i], homed=homed, home_duration=home_duration)
                        for i, m in enumerate(ids)}
        self._owns_bus = isinstance(bus, Mapping)
        self.bus = can.Bus(**bus) if self._owns_bus else bus
        self._poll = float(poll_interval)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._faults: list[_AnswerFault] = []
        self._silent: set[int] = set()
        self._delayed: list[tuple[float, int, Frame]] = []
        self._seq = itertools.count()
        self.malformed = 0
        self.answered = 0
        self.broadcasts: collections.Counter = collections.Counter()  # AllCmd → count received
        self.baud_rate: int | None = None

    # ------------------------------------------------------------ lifecycle
    def start(self) -> "EmulatedChain":
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="powercube-emulator", daemon=True)
            self._thread.start()
        return self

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

    # ------------------------------------------------------------ fault injection
    def drop_answers(self, n: int = 1, module: int | None = None) -> None:
        self._add_fault(_AnswerFault("drop", module, n))

    def delay_answers(self, n: int = 1, delay: float = 0.1, module: int | None = None) -> None:
        self._add_fault(_AnswerFault("delay", module, n, float(delay)))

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
        recv, clock = self.bus.recv, time.monotonic
        while not self._stop.is_set():
            timeout = self._poll
            if self._delayed:
                timeout = max(0.0, min(timeout, self._delayed[0][0] - clock()))
            msg = recv(timeout)
            if self._delayed:
                self._flush_delayed(clock())
            if msg is not None:
                self._on_message(msg)

    def _flush_delayed(self, now: float) -> None:
        while self._delayed and self._delayed[0][0] <= now:
            self._send(heapq.heappop(self._delayed)[2])

    def _on_message(self, msg: can.Message) -> None:
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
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
                for m, mod in self.modules.items():
                    if m not in self._silent:
                        mod.broadcast(req.command, t)
                return
            mod = self.modules.get(req.module)
            if mod is None or req.module in self._silent:
                return
            answer = mod.handle(req, t)
            fault = self._take_fault(answer.module) if self._faults else None
        self._emit(answer, fault)

    def _emit(self, answer: Answer, fault: _AnswerFault | None) -> None:
        frame = encode_answer(answer)
        if fault is not None:
            if fault.kind == "drop":
                return
            if fault.kind == "corrupt":
                frame = Frame(frame.id, frame.data[:-1])
            elif fault.kind == "delay":
                heapq.heappush(self._delayed, (time.monotonic() + fault.delay, next(self._seq), frame))
                return
        self._send(frame)

    def _send(self, frame: Frame) -> None:
        self.answered += 1
        self.bus.send(can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False))
