"""One emulated CiA 402 servo drive: a `canopen.LocalNode` serving its object dictionary,
with the drive state machine, the position modes and fault reactions.

The node's SDO server is canopen's; read callbacks give the live objects (statusword,
positions, velocity, error code), write callbacks act on the controlword, the mode, the
PDO mapping and the heartbeat consumer.  Motion is analytic (`hal.motion`
profiles in increments, evaluated at any time), so there is no simulation tick; the
chain calls `update(t)` now and then for what happens with time alone (a fault reaction
ending, homing ending, the following-error and heartbeat-consumer time-outs).

Modes (0x6060):
- CSP (8): at each SYNC the target 0x607A becomes the end of a segment of one
  interpolation period T (0x60C2: value · 10^index s).  The demand 0x6062 runs linearly
  from the previous demand to the target; the axis runs from where it is at velocity
  v = (target − p)/T limited to ±0x607F and to v_prev ± 0x60C5·T (v_prev is the previous
  segment's velocity if that segment ended less than T/2 ago, else 0).  So a feasible
  stream is tracked exactly and an infeasible one leaves a following error.
- PP (1): a rising edge of controlword bit 4 starts a rest-to-rest trapezoid to the
  target with 0x6081 (≤ 0x607F) and 0x6083 (≤ 0x60C5); every set-point acts at once
  (as with bit 5, change set immediately), from the current position.
- PV (3): the axis runs at 0x60FF (≤ 0x607F) until a software limit; no ramp.
- HM (6): a rising edge of bit 4 moves the axis to its index mark at the true zero
  (0x6099:1, 0x609A) whatever the method 0x6098, then the position there becomes the
  home offset 0x607C and the drive is referenced.  An unreferenced drive counts from
  where it was powered up (an incremental encoder); a referenced one reads the true angle.
Targets beyond the software limits 0x607D are clamped (statusword bit 11).  Optional objects a
drive's EDS lacks (`hal.cia402.od.minimal_od`) mean: no 0x607F / 0x60C5, no velocity or
acceleration limit of the drive's own; no 0x607D, only the INTEGER32 range; no 0x605A, option 2.
A quick stop or a halt (controlword bit 8) received in OPERATION ENABLED is logged as a warning.

Faults (transition 13): the axis brakes with the quick stop deceleration 0x6085 (fault
reaction active), then FAULT; the drive sends an EMCY and sets 0x603F.  Following error:
|demand − actual| > 0x6065 for longer than 0x6066 ms → 0x8611.  Heartbeat consumer
(0x1016:1 = producer id << 16 | time in ms): once a heartbeat was seen, none for longer
than the time → 0x8130.  Quick stop brakes the same way; option code 0x605A 0–4 then
goes to SWITCH ON DISABLED, 5–8 stay in QUICK STOP ACTIVE.

NMT: reset communication (0x82) restores the communication objects 0x1000–0x1FFF to
their defaults, sends the boot-up message and enters PRE-OPERATIONAL; an enabled drive
stops and falls back to SWITCH ON DISABLED, a fault stays.  Reset node (0x81) also
restores the application objects and clears the fault.  PDOs run only in OPERATIONAL;
their configuration is read when the node is started.  Synchronous RPDOs (transmission
type 0–240) act at the next SYNC, asynchronous ones at once; at a SYNC the RPDOs act
first, then the synchronous TPDOs sample the drive.  Mapping writes are checked
(CiA 301): only while the PDO is not valid, only mappable objects of the right length,
at most 64 bits, else an SDO abort.
"""
from __future__ import annotations

import collections
import logging
import math
import struct
import threading
import time

import canopen
from canopen.objectdictionary import NUMBER_TYPES, ODVariable
from canopen.sdo import SdoAbortedError

from hal.cia402 import od as O
from hal.cia402.codes import register_for
from hal.cia402.statemachine import (
    CW_FAULT_RESET,
    CW_HALT,
    CW_NEW_SETPOINT,
    CW_RELATIVE,
    SW_INTERNAL_LIMIT,
    SW_OMS_12,
    SW_OMS_13,
    SW_QUICK_STOP,
    SW_REMOTE,
    SW_TARGET_REACHED,
    SW_VOLTAGE_ENABLED,
    Command,
    State,
    decode_command,
    transition,
)
from hal.cia402.units import INT32_MAX, INT32_MIN, counts_per_radian
from hal.motion import Hold, Linear, Trapezoid, Velocity

logger = logging.getLogger(__name__)

PP, PV, HM, CSP = O.PP, O.PV, O.HM, O.CSP
#: Relative slack of the CSP velocity and acceleration limits (rounding of targets to increments).
LIMIT_SLACK = 1e-3
_LIVE = {O.STATUSWORD, O.MODES_DISPLAY, O.POSITION_ACTUAL, O.VELOCITY_ACTUAL, O.POSITION_DEMAND,
         O.FOLLOWING_ERROR_ACTUAL, O.ERROR_CODE, O.ERROR_REGISTER}
_ENABLED_STATES = (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
_SDO_HEADER = struct.Struct("<BHB")
_NMT_START, _NMT_RESET_NODE, _NMT_RESET_COMM = 0x01, 0x81, 0x82


class Brake:
    """Stopping from (p0, v0) at t0 with deceleration `dec`:
    p = p0 + v0·u − ½·sign(v0)·dec·u² for u = t − t0 ≤ |v0|/dec, then standing."""

    def __init__(self, t0: float, p0: float, v0: float, dec: float):
        self.t0, self.p0, self.v0 = t0, p0, v0
        self.acc = -math.copysign(dec, v0)
        self.t_stop = abs(v0) / dec if v0 and dec > 0 else 0.0
        self.t_end = t0 + self.t_stop
        self.target = p0 + 0.5 * v0 * self.t_stop

    def at(self, t: float) -> tuple[float, float]:
        u = min(max(t - self.t0, 0.0), self.t_stop)
        return self.p0 + self.v0 * u + 0.5 * self.acc * u * u, (self.v0 + self.acc * u if t < self.t_end else 0.0)


def _clamp_int32(x: float) -> int:
    return int(min(max(round(x), INT32_MIN), INT32_MAX))


class EmulatedDrive:
    """Node `node_id` serving `od`, starting at `initial_position` rad (true joint angle).

    `lock` is shared by every drive of a chain (their callbacks run on the network's
    thread, `update` on the chain's); `watch_heartbeat(producer_id)` asks the chain to
    deliver that producer's heartbeats to `heartbeat_received`."""

    def __init__(self, node_id: int, od: canopen.ObjectDictionary, initial_position: float = 0.0, *,
                 referenced: bool = True, lock: threading.RLock | None = None, watch_heartbeat=None):
        self.node = canopen.LocalNode(node_id, od)
        self.id = node_id
        self._lock = lock if lock is not None else threading.RLock()
        self._watch = watch_heartbeat
        self.counts_per_radian = counts_per_radian(
            self._param(O.POSITION_ENCODER_RESOLUTION, 1), self._param(O.POSITION_ENCODER_RESOLUTION, 2),
            self._param(O.GEAR_RATIO, 1), self._param(O.GEAR_RATIO, 2))
        true_counts = float(initial_position) * self.counts_per_radian
        self.referenced = bool(referenced)
        #: reported position = true position + offset (increments).
        self.offset = 0.0 if referenced else -float(round(true_counts))
        p0 = true_counts + self.offset
        lo, hi = self._limits()
        if self.referenced and not lo <= p0 <= hi:
            raise ValueError(f"emulator: node {node_id}: initial position {initial_position:.6g} rad outside the "
                             f"software position limits [{lo / self.counts_per_radian:.6g}, "
                             f"{hi / self.counts_per_radian:.6g}] rad")
        self.motion = self.demand = Hold(p0)
        self.state = State.SWITCH_ON_DISABLED        # transitions 0 and 1 at power-up
        self.mode = self._param(O.MODES_OF_OPERATION)
        self.error_code = 0
        self.homing = False
        self.stalled = False
        self.heartbeat_silenced = False
        #: CSP segments (t0, start, target, period, velocity) in increments, newest last.
        self.segments: collections.deque = collections.deque(maxlen=10_000)
        self.syncs = 0
        self._cw = 0
        self._pending_cw: int | None = None
        self._pending_mode: int | None = None
        self._in_pdo = False
        self._setpoint_ack = False
        self._limit_active = False
        self._fe_since: float | None = None
        self._segment_v, self._segment_end = 0.0, -math.inf
        self._consumer: tuple[int, float] | None = None   # (producer id, time s)
        self._consumer_last: float | None = None
        self._sdo_aborts: list[list] = []                 # [index or None, code, remaining]
        self._rpdo_pending: dict[int, object] = {}
        self._pdo_dirty = True
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self._serve_sdo = self.node.sdo.on_request
        self.node.sdo.on_request = self._on_sdo_request   # subscribed when the node joins a network
        self._start_heartbeat = self.node.nmt.start_heartbeat
        self.node.nmt.start_heartbeat = self._heartbeat_unless_silenced   # NMT and 0x1017 writes call it
        for m in self.node.rpdo.map.values():
            m.add_callback(self._on_rpdo)

    # ------------------------------------------------------------ object dictionary
    def _entry(self, index: int, subindex: int = 0) -> ODVariable:
        obj = self.node.object_dictionary[index]
        return obj if isinstance(obj, ODVariable) else obj[subindex]

    def _param(self, index: int, subindex: int = 0):
        """A stored (or default) object value, decoded."""
        return self._entry(index, subindex).decode_raw(self.node.get_data(index, subindex))

    def _optional(self, index: int, subindex: int = 0, absent=math.inf):
        """`_param` of an optional object, or `absent` when the object dictionary lacks it (a minimal
        drive: no 0x607F / 0x60C5 means no such limit, no 0x607D no software limits, no 0x605A option 2)."""
        if index not in self.node.object_dictionary:
            return absent
        return self._param(index, subindex)

    def _on_read(self, index, subindex, od):
        if index not in _LIVE:
            return None
        with self._lock:
            return self._live(index, time.monotonic())

    def _live(self, index: int, now: float) -> int:
        self.update(now)
        p, v = self.motion.at(now)
        if index == O.STATUSWORD:
            return self.statusword(now)
        if index == O.MODES_DISPLAY:
            return self.mode
        if index == O.POSITION_ACTUAL:
            return _clamp_int32(p)
        if index == O.VELOCITY_ACTUAL:
            return _clamp_int32(v)
        if index == O.POSITION_DEMAND:
            return _clamp_int32(self.demand.at(now)[0])
        if index == O.FOLLOWING_ERROR_ACTUAL:
            return _clamp_int32(self.demand.at(now)[0] - p)
        if index == O.ERROR_CODE:
            return self.error_code
        return register_for(self.error_code) if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) else 0

    def _on_write(self, index, subindex, od, data):
        value = od.decode_raw(data) if od.data_type in NUMBER_TYPES else data
        if od.data_type in NUMBER_TYPES:
            if od.min is not None and value < od.min:
                raise SdoAbortedError(0x06090032)
            if od.max is not None and value > od.max:
                raise SdoAbortedError(0x06090031)
        with self._lock:
            now = time.monotonic()
            if O.RPDO_COMM <= index < O.RPDO_COMM + 0x200 or O.TPDO_COMM <= index < O.TPDO_COMM + 0x200:
                self._pdo_dirty = True
            elif O.RPDO_MAP <= index < O.RPDO_MAP + 0x200 or O.TPDO_MAP <= index < O.TPDO_MAP + 0x200:
                self._check_mapping(index, subindex, value)
                self._pdo_dirty = True
            elif index == O.CONTROLWORD:
                self._pending_cw = value
            elif index == O.MODES_OF_OPERATION:
                if value and not self._param(O.SUPPORTED_DRIVE_MODES) >> O.MODE_BITS.get(value, 31) & 1:
                    raise SdoAbortedError(0x06090030)
                self._pending_mode = value
            elif index == O.TARGET_VELOCITY and self.state is State.OPERATION_ENABLED and self.mode == PV:
                self._run_velocity(now, value)
            elif index == O.INTERPOLATION_PERIOD and subindex == 1 and value < 1:
                raise SdoAbortedError(0x06090032)
            elif index == O.CONSUMER_HEARTBEAT and subindex == 1:
                producer, ms = value >> 16 & 0x7F, value & 0xFFFF
                self._consumer = (producer, ms / 1000.0) if producer and ms else None
                self._consumer_last = None
                if self._consumer is not None and self._watch is not None:
                    self._watch(producer)
            if not self._in_pdo and (self._pending_cw is not None or self._pending_mode is not None):
                self._apply(now)

    def _check_mapping(self, index: int, subindex: int, value: int) -> None:
        comm = index - (O.RPDO_MAP - O.RPDO_COMM)
        if not self._param(comm, 1) & O.PDO_INVALID:
            raise SdoAbortedError(0x08000022)   # mapping changes only while the PDO is not valid
        if subindex != 0 or value == 0:
            return
        receive = index < O.TPDO_MAP
        bits = 0
        for k in range(1, value + 1):
            try:
                entry = self._param(index, k)
                obj = self._entry(entry >> 16, entry >> 8 & 0xFF)
            except (KeyError, SdoAbortedError):
                raise SdoAbortedError(0x06040041) from None
            if not obj.pdo_mappable or (entry & 0xFF) != len(obj) or not (obj.writable if receive else obj.readable):
                raise SdoAbortedError(0x06040041)
            bits += entry & 0xFF
        if bits > 64:
            raise SdoAbortedError(0x06040042)

    def _on_sdo_request(self, can_id, data, timestamp):
        command, index, subindex = _SDO_HEADER.unpack_from(data)
        code = None
        if command & 0xE0 in (0x20, 0x40):   # initiate download / upload
            with self._lock:
                for abort in self._sdo_aborts:
                    if abort[0] is None or abort[0] == index:
                        code = abort[1]
                        abort[2] -= 1
                        if abort[2] == 0:
                            self._sdo_aborts.remove(abort)
                        break
        if code is None:
            self._serve_sdo(can_id, data, timestamp)
            return
        self.node.sdo._index, self.node.sdo._subindex = index, subindex   # the abort frame names them
        self.node.sdo.abort(code)

    # ------------------------------------------------------------ PDO and SYNC
    def _load_pdos(self) -> None:
        network = self.node.network
        for pdo in (self.node.rpdo, self.node.tpdo):
            for m in pdo.map.values():   # the previous configuration's subscriptions
                if m.on_message in network.subscribers.get(m.cob_id, ()):
                    network.unsubscribe(m.cob_id, m.on_message)
            pdo.read()
        for m in self.node.tpdo.map.values():   # a node does not receive its own TPDOs
            if m.on_message in network.subscribers.get(m.cob_id, ()):
                network.unsubscribe(m.cob_id, m.on_message)
        self._rpdo_pending.clear()
        self._pdo_dirty = False

    def _on_rpdo(self, m) -> None:
        with self._lock:
            if self.node.nmt.state != "OPERATIONAL" or self._pdo_dirty:
                return
            if m.trans_type is not None and m.trans_type <= 240:
                self._rpdo_pending[id(m)] = m
            else:
                self._apply_rpdo(m, time.monotonic())

    def _apply_rpdo(self, m, now: float) -> None:
        if len(m.data) < math.ceil(m.length / 8):
            self.node.emcy.send(0x8210, register_for(0x8210))   # PDO not processed due to length error
            return
        self._in_pdo = True
        try:
            for var in m.map:
                if var.length:
                    try:
                        self.node.set_data(var.index, var.subindex, var.data)
                    except SdoAbortedError as exc:
                        logger.info("node %d: RPDO value for 0x%04X refused (%s)", self.id, var.index, exc)
        finally:
            self._in_pdo = False
        self._apply(now)

    def on_sync(self, now: float) -> None:
        """SYNC: synchronous RPDOs act, CSP takes its next segment, synchronous TPDOs go out."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        if self._pdo_dirty:
            self._load_pdos()
        self.syncs += 1
        pending, self._rpdo_pending = list(self._rpdo_pending.values()), {}
        for m in pending:
            self._apply_rpdo(m, now)
        if self.state is State.OPERATION_ENABLED and self.mode == CSP:
            self._csp_segment(now)
        self.update(now)
        for m in self.node.tpdo.map.values():
            if m.enabled and m.trans_type is not None and 1 <= m.trans_type <= 240 and self.syncs % m.trans_type == 0:
                for var in m.map:
                    if var.length:
                        var.raw = self._live(var.index, now) if var.index in _LIVE else self._param(var.index,
                                                                                                    var.subindex)
                m.transmit()

    # ------------------------------------------------------------ NMT and heartbeat
    def nmt_command(self, command: int, now: float) -> None:
        """After canopen's NMT slave took `command`: resets, and PDO reload on start."""
        if command == _NMT_START:
            self._load_pdos()
            return
        if command not in (_NMT_RESET_NODE, _NMT_RESET_COMM):
            return
        for index in list(self.node.data_store):
            if command == _NMT_RESET_NODE or index < 0x2000:
                del self.node.data_store[index]
        if command == _NMT_RESET_NODE:
            self.error_code = 0
            self.stalled = False
            if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                self.state = State.SWITCH_ON_DISABLED
        if self.state in _ENABLED_STATES:
            self._brake(now)
            self.state = State.SWITCH_ON_DISABLED
        self.mode = self._param(O.MODES_OF_OPERATION)
        self._cw, self._pending_cw, self._pending_mode = 0, None, None
        self._consumer, self._consumer_last = None, None
        self._pdo_dirty = True
        self.power_on()

    def power_on(self) -> None:
        """Boot-up message, then PRE-OPERATIONAL (which starts the heartbeat producer)."""
        self.node.nmt.send_command(_NMT_RESET_COMM)
        self.node.nmt.send_command(0x80)

    def heartbeat_received(self, producer: int, now: float) -> None:
        if self._consumer is not None and self._consumer[0] == producer:
            self._consumer_last = now

    def silence_heartbeat(self, silent: bool = True) -> None:
        """Stop (or restart) this node's heartbeat producer; everything else keeps working."""
        self.heartbeat_silenced = silent
        if silent:
            self.node.nmt.stop_heartbeat()
        else:
            self._start_heartbeat(self._param(O.PRODUCER_HEARTBEAT))

    def _heartbeat_unless_silenced(self, heartbeat_time_ms: int) -> None:
        if not self.heartbeat_silenced:
            self._start_heartbeat(heartbeat_time_ms)

    def stall(self, now: float) -> None:
        """The axis stops where it is and moves no more (a blocked joint) until a fault reset."""
        self.stalled = True
        self.motion = Hold(self.motion.at(now)[0])

    def abort_sdo(self, index: int | None = None, code: int = 0x06060000, count: int = 1) -> None:
        """The next `count` SDO requests (for `index`, or any) are aborted with `code`."""
        self._sdo_aborts.append([index, code, count])

    # ------------------------------------------------------------ state machine
    def _apply(self, now: float) -> None:
        self.update(now)
        if self._pending_mode is not None:
            mode, self._pending_mode = self._pending_mode, None
            if mode != self.mode:
                self.mode = mode
                self._setpoint_ack = False
                self.homing = False
                if self.state is State.OPERATION_ENABLED:
                    self._hold(now)
                    if mode == PV:
                        self._run_velocity(now, self._param(O.TARGET_VELOCITY))
        if self._pending_cw is not None:
            cw, self._pending_cw = self._pending_cw, None
            self._controlword(cw, now)

    def _controlword(self, cw: int, now: float) -> None:
        prev, self._cw = self._cw, cw
        edge = bool(cw & CW_FAULT_RESET and not prev & CW_FAULT_RESET)
        old = self.state
        command = decode_command(cw)
        new, number = transition(old, command, edge, self._optional(O.QUICK_STOP_OPTION, absent=2))
        if cw & CW_HALT and not prev & CW_HALT and self.state is State.OPERATION_ENABLED:
            logger.warning("node %d: halt received (controlword 0x%04X) in %s", self.id, cw, old.name)
        if number is not None:
            if command is Command.QUICK_STOP and old is State.OPERATION_ENABLED:
                logger.warning("node %d: quick stop received (controlword 0x%04X): braking", self.id, cw)
            logger.debug("node %d: transition %d %s → %s", self.id, number, old.name, new.name)
            self.state = new
            if number == 15:
                self.error_code = 0
                self.stalled = False
                self._fe_since = None
                self.node.emcy.reset()
            elif new is State.QUICK_STOP_ACTIVE or old is State.OPERATION_ENABLED:
                self._brake(now)
            elif new is State.OPERATION_ENABLED:
                self._hold(now)
                if self.mode == PV:
                    self._run_velocity(now, self._param(O.TARGET_VELOCITY))
        if self.state is State.OPERATION_ENABLED:
            rising = bool(cw & CW_NEW_SETPOINT and not prev & CW_NEW_SETPOINT)
            if self.mode == PP:
                if rising:
                    self._profile_move(now, relative=bool(cw & CW_RELATIVE))
                self._setpoint_ack = bool(cw & CW_NEW_SETPOINT) and (rising or self._setpoint_ack)
            elif self.mode == HM and rising and not self.homing:
                self._start_homing(now)

    def fault(self, code: int, now: float | None = None) -> None:
        """Transition 13: brake, then FAULT; EMCY with `code` (kept in 0x603F)."""
        with self._lock:
            now = time.monotonic() if now is None else now
            if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                return
            logger.info("node %d: fault %04X in %s", self.id, code, self.state.name)
            self.error_code = code
            self.state = State.FAULT_REACTION_ACTIVE
            self.homing = False
            self._brake(now)
            if self.node.has_network():
                self.node.emcy.send(code, register_for(code))
            self.update(now)

    def update(self, now: float) -> None:
        """What happens with time: homing and fault reaction ending, time-outs."""
        if self.homing and now >= self.motion.t_end:
            self._finish_homing()
        if self.state is State.FAULT_REACTION_ACTIVE and now >= self.motion.t_end:
            self.state = State.FAULT                                   # transition 14
        elif (self.state is State.QUICK_STOP_ACTIVE and now >= self.motion.t_end
              and self._optional(O.QUICK_STOP_OPTION, absent=2) <= 4):
            self.state = State.SWITCH_ON_DISABLED                      # transition 12
        if self.state is State.OPERATION_ENABLED:
            if abs(self.demand.at(now)[0] - self.motion.at(now)[0]) > self._param(O.FOLLOWING_ERROR_WINDOW):
                if self._fe_since is None:
                    self._fe_since = now
                elif now - self._fe_since >= self._param(O.FOLLOWING_ERROR_TIMEOUT) / 1000.0:
                    self.fault(0x8611, now)
            else:
                self._fe_since = None
        if self._consumer is not None and self._consumer_last is not None \
                and now - self._consumer_last > self._consumer[1]:
            self._consumer_last = None
            self.fault(0x8130, now)

    def statusword(self, now: float) -> int:
        sw = self.state.bits | SW_REMOTE
        if self.state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED):
            sw |= SW_QUICK_STOP
        if self.state in (State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            sw |= SW_VOLTAGE_ENABLED
        if self._limit_active:
            sw |= SW_INTERNAL_LIMIT
        standing = now >= self.motion.t_end
        if self.state is State.QUICK_STOP_ACTIVE and standing:
            sw |= SW_TARGET_REACHED
        if self.state is not State.OPERATION_ENABLED:
            return sw
        p = self.motion.at(now)[0]
        following_error = abs(self.demand.at(now)[0] - p) > self._param(O.FOLLOWING_ERROR_WINDOW)
        if self.mode == PP:
            if now >= self.demand.t_end and abs(self.demand.target - p) <= self._param(O.POSITION_WINDOW):
                sw |= SW_TARGET_REACHED
            sw |= (SW_OMS_12 if self._setpoint_ack else 0) | (SW_OMS_13 if following_error else 0)
        elif self.mode == CSP:
            sw |= SW_OMS_12 | (SW_OMS_13 if following_error else 0)
        elif self.mode == HM:
            sw |= (0 if self.homing else SW_TARGET_REACHED) | (SW_OMS_12 if self.referenced and not self.homing else 0)
        elif self.mode == PV:
            sw |= SW_TARGET_REACHED | (SW_INTERNAL_LIMIT if standing and getattr(self.motion, "velocity", 0) else 0)
        return sw

    # ------------------------------------------------------------ motion
    def true_position(self, now: float) -> float:
        """The joint angle (rad) now."""
        return (self.motion.at(now)[0] - self.offset) / self.counts_per_radian

    def _hold(self, now: float) -> None:
        p = self.motion.at(now)[0]
        self.motion = self.demand = Hold(p)
        self._segment_v, self._segment_end = 0.0, -math.inf

    def _brake(self, now: float) -> None:
        p, v = self.motion.at(now)
        self.motion = self.demand = Brake(now, p, v, float(self._param(O.QUICK_STOP_DECELERATION)))
        self._segment_v, self._segment_end = 0.0, -math.inf

    def _limits(self) -> tuple[float, float]:
        """The software position limits 0x607D (increments), or the INTEGER32 range without them."""
        return (self._optional(O.SOFTWARE_POSITION_LIMIT, 1, INT32_MIN),
                self._optional(O.SOFTWARE_POSITION_LIMIT, 2, INT32_MAX))

    def _clamped(self, target: float) -> float:
        lo, hi = self._limits()
        self._limit_active = not lo <= target <= hi
        return min(max(target, lo), hi)

    def _moving(self, now: float, motion, demand=None) -> None:
        """Start `motion` (and `demand`, default the same); a stalled axis stays where it is."""
        self.demand = motion if demand is None else demand
        self.motion = Hold(self.motion.at(now)[0]) if self.stalled else motion

    def _csp_segment(self, now: float) -> None:
        period = self._param(O.INTERPOLATION_PERIOD, 1) * 10.0 ** self._param(O.INTERPOLATION_PERIOD, 2)
        target = self._clamped(float(self._param(O.TARGET_POSITION)))
        p = self.motion.at(now)[0]
        d = self.demand.at(now)[0]
        v_prev = self._segment_v if now <= self._segment_end + 0.5 * period else 0.0
        dv = self._optional(O.MAX_ACCELERATION) * period * (1 + LIMIT_SLACK)
        vmax = self._optional(O.MAX_PROFILE_VELOCITY) * (1 + LIMIT_SLACK)
        v = min(max((target - p) / period, v_prev - dv, -vmax), v_prev + dv, vmax)
        self._moving(now, Linear(now, p, p + v * period, period), Linear(now, d, target, period))
        self._segment_v, self._segment_end = v, now + period
        self.segments.append((now, p, target, period, v))

    def _profile_move(self, now: float, relative: bool) -> None:
        p = self.motion.at(now)[0]
        target = float(self._param(O.TARGET_POSITION)) + (self.demand.target if relative else 0.0)
        velocity = min(self._param(O.PROFILE_VELOCITY), self._optional(O.MAX_PROFILE_VELOCITY))
        acceleration = min(self._param(O.PROFILE_ACCELERATION), self._optional(O.MAX_ACCELERATION))
        self._moving(now, Trapezoid(now, p, self._clamped(target), max(velocity, 1), max(acceleration, 1)))

    def _run_velocity(self, now: float, velocity: int) -> None:
        vmax = self._optional(O.MAX_PROFILE_VELOCITY)
        lo, hi = self._limits()
        p = self.motion.at(now)[0]
        self._limit_active = False
        self._moving(now, Velocity(now, p, float(min(max(velocity, -vmax), vmax)), lo, hi))

    def _start_homing(self, now: float) -> None:
        p = self.motion.at(now)[0]
        self.homing = True
        self._moving(now, Trapezoid(now, p, self.offset, max(self._param(O.HOMING_SPEEDS, 1), 1),
                                    max(self._param(O.HOMING_ACCELERATION), 1)))

    def _finish_homing(self) -> None:
        self.homing = False
        home = float(self._param(O.HOME_OFFSET))
        self.offset = home
        self.referenced = True
        self.motion = self.demand = Hold(home)
