"""`Cia402Chain`: a `hal.Robot` over CiA 402 drives on a CANopen bus, built on `canopen`.

Start-up (also what `reset()` runs; only the forced homing differs):
1. NMT reset communication of every node; wait for each boot-up message.
2. Heartbeat: the producer time 0x1017 is written and a heartbeat awaited from every node;
   from then on a node silent for longer than `heartbeat_timeout` is a fault.  The master
   (node `master_id`) produces its own heartbeat, and every drive with a 0x1016 consumes
   it, so drives stop by themselves when the master goes away.
3. Identity 0x1018 is read and logged; 0x1000 must name profile 402 and 0x6502 support
   PP, homing and CSP.
4. Units from the factor group 0x608F/0x6091 (`hal.cia402.units`) unless
   `counts_per_radian` is given; the software position limits 0x607D are written from
   `limits` (rounded inwards) and read back; the velocity limit is the smaller of
   `limits.max_velocity` and the drive's 0x607F, times `max_speed`; the acceleration limit
   the drive's 0x60C5 (or `max_acceleration` if smaller).
5. PDO mapping by SDO (canopen `PdoMap.save`): RPDO1 = controlword 0x6040, target
   position 0x607A, mode 0x6060; TPDO1 = statusword 0x6041, position actual 0x6064, mode
   display 0x6061; both synchronous (transmission type 1); every other PDO disabled.
6. NMT start; the state machine to OPERATION ENABLED (fault reset by the controlword's
   bit 7 edge, shutdown → switch on → enable operation) in homing mode (6).  A drive that is
   not referenced (statusword bit 12 clear in homing mode) is refused (`NodeError` naming
   it) unless `home=True`: those drives are then homed.  Then cyclic synchronous position
   mode (8).  `home()` homes every drive.

A cycle is one RPDO1 to every node, one SYNC, and the TPDO1 of every node awaited
(`pdo_timeout`): 15 frames for 7 nodes.  `move_to(q, T)` is one cycle with 0x60C2 = T
(written only when T changes, rounded up to a representable value·10^index): the drives
reach q one period later, so the servo loop streams one step per period without waiting.
Besides the base checks, the step acceleration |v − v_prev| / T must stay within the
acceleration limit (v_prev: the last step's velocity if it ended less than T/2 ago, else 0).
`point_move` runs profile position mode (1); `set_velocities` profile velocity mode (3).

Faults: a statusword fault bit, an EMCY, a node's heartbeat missing, a node leaving
OPERATIONAL, an SDO abort or time-out, a missing TPDO, a bus error (a send refused, an
error frame, the receive thread failing) → quick stop of every node (controlword 0x0002
by RPDO and SYNC) and `_latch`, so motion raises `RobotHalted` until `reset()`.  Faults
met in a command raise typed errors: `DriveFault` (node, 0x603F and EMCY decoded),
`SdoAbort`, `HeartbeatLost`, `CommunicationTimeout`, `BusError`; those seen in the
background (EMCY, heartbeat, bus) are found in `faults` and in the halt reason.
`close()` sends nothing: the master heartbeat ends, and the drives' consumers stop them.
"""
from __future__ import annotations

import functools
import logging
import math
import threading
import time

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hal.base import VELOCITY_TOLERANCE, JointState, Robot, check_within, joint_vector
from hal.cia402 import od as O
from hal.cia402.bus import DEFAULT_NODE_IDS, MASTER_ID, bus_config, check_node_ids, new_network
from hal.cia402.errors import DriveFault, HeartbeatLost, NodeError, SdoAbort
from hal.cia402.statemachine import (
    CW_CHANGE_IMMEDIATELY,
    CW_FAULT_RESET,
    CW_NEW_SETPOINT,
    SW_OMS_12,
    SW_OMS_13,
    SW_TARGET_REACHED,
    TOWARDS_ENABLED,
    Command,
    State,
    decode_state,
    statusword_flags,
)
from hal.cia402.units import DriveUnits, counts_per_radian
from hal.errors import BusError, CommunicationTimeout, RobotError
from rigmodel.kinematics import DEFAULT_LOWER, DEFAULT_UPPER, JointLimits

logger = logging.getLogger(__name__)

PP, PV, HM, CSP = O.PP, O.PV, O.HM, O.CSP
_REQUIRED_MODES = {"profile position": O.MODE_BITS[PP], "homing": O.MODE_BITS[HM],
                   "cyclic synchronous position": O.MODE_BITS[CSP]}   # 0x6502 bits
_ENABLE = Command.ENABLE_OPERATION.word
_QUICK_STOP = Command.QUICK_STOP.word
_RPDO1 = ((O.CONTROLWORD, 0, 16), (O.TARGET_POSITION, 0, 32), (O.MODES_OF_OPERATION, 0, 8))
_TPDO1 = ((O.STATUSWORD, 0, 16), (O.POSITION_ACTUAL, 0, 32), (O.MODES_DISPLAY, 0, 8))
_NMT_START, _NMT_RESET_COMM = 0x01, 0x82
_NMT_OPERATIONAL = 5
_FAULT_STATES = (State.FAULT, State.FAULT_REACTION_ACTIVE)
_POLL = 0.005


def interpolation_period(duration: float) -> tuple[int, int]:
    """(value, index) of 0x60C2 for the shortest period value·10^index ≥ `duration` with value ≤ 255."""
    for index in range(-6, 3):
        value = math.ceil(duration / 10.0 ** index - 1e-9)
        if value <= 255:
            return max(value, 1), index
    raise ValueError(f"step duration {duration} s is too long for the interpolation time period 0x60C2")


def _per_joint(value, n: int) -> np.ndarray | None:
    """None, or one value (or n values) as a float (n,) array."""
    return None if value is None else np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


def _sent(fn, what: str):
    """Run a send; a refused send (python-can error, OS error, no bus) becomes `BusError`."""
    try:
        return fn()
    except (can.CanError, OSError, RuntimeError) as exc:
        raise BusError(f"cannot {what}: {exc}") from None


class _BusWatch(can.Listener):
    """Reports error frames (a failing receive thread is seen by the monitor: `Notifier.exception`)."""

    def __init__(self, report):
        self._report = report

    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._report(BusError(f"error frame received (id 0x{msg.arbitration_id:X}, data {bytes(msg.data).hex()})"))


class Cia402Chain(Robot):
    """CiA 402 drives `node_ids` (joint 1 first; default 2..8) on a canopen `network`.

    `eds`: the EDS describing the drives (default the built-in one).  `limits`: joint limits
    (default `rigmodel.kinematics.JointLimits` for up to 7 joints).  `owns_network` makes
    `close()` disconnect it.  Times in seconds.
    """

    name = "cia402"
    realtime = True

    def __init__(self, network: canopen.Network, node_ids=DEFAULT_NODE_IDS, *, eds=None,
                 limits: JointLimits | None = None, counts_per_radian=None, max_speed: float = 1.0,
                 max_acceleration=None, home: bool = False, master_id: int = MASTER_ID, sdo_timeout: float = 0.3,
                 pdo_timeout: float = 0.2, boot_timeout: float = 2.0, heartbeat_period: float = 0.1,
                 heartbeat_timeout: float = 0.5, enable_timeout: float = 1.0, homing_timeout: float = 60.0,
                 owns_network: bool = False, bus_info: dict | None = None):
        super().__init__()
        self.network = network
        self._owns_network = owns_network
        self._heartbeat_task = None
        self._monitor: threading.Thread | None = None
        self._watch: _BusWatch | None = None
        self._wake = threading.Event()
        self._closing = self._running = self._receive_failed = False
        self.nodes: list[canopen.RemoteNode] = []
        try:
            self.node_ids = check_node_ids(node_ids, "cia402")
            n = len(self.node_ids)
            if master_id in self.node_ids or not 1 <= master_id <= 127:
                raise ValueError(f"cia402: master id {master_id} must be in 1..127 and not a drive's node id")
            if not 0 < max_speed <= 1:
                raise ValueError(f"cia402: max_speed must be in (0, 1], got {max_speed}")
            for key, value in (("sdo_timeout", sdo_timeout), ("pdo_timeout", pdo_timeout),
                               ("boot_timeout", boot_timeout), ("heartbeat_period", heartbeat_period),
                               ("enable_timeout", enable_timeout), ("homing_timeout", homing_timeout)):
                if not value > 0:
                    raise ValueError(f"cia402: {key} must be > 0 s, got {value}")
            if not 0.001 <= heartbeat_period <= 65.535 or not heartbeat_period < heartbeat_timeout <= 65.535:
                raise ValueError(f"cia402: need 0.001 s ≤ heartbeat_period ({heartbeat_period} s) < heartbeat_timeout "
                                 f"({heartbeat_timeout} s) ≤ 65.535 s")
            if limits is None:
                if n > len(DEFAULT_LOWER):
                    raise ValueError(f"cia402: no default limits for {n} joints; pass limits")
                limits = JointLimits(DEFAULT_LOWER[:n], DEFAULT_UPPER[:n], JointLimits().max_velocity[:n])
            if limits.lower.shape != (n,):
                raise ValueError(f"cia402: {n} nodes but limits for {limits.lower.shape[0]} joints")
            self._configured_limits = self._limits = limits
            self._cpr_given, self._acc_given = _per_joint(counts_per_radian, n), _per_joint(max_acceleration, n)
            self.max_speed, self.master_id, self.home_unreferenced = float(max_speed), int(master_id), bool(home)
            self.sdo_timeout, self.pdo_timeout, self.boot_timeout = sdo_timeout, pdo_timeout, boot_timeout
            self.heartbeat_period, self.heartbeat_timeout = heartbeat_period, heartbeat_timeout
            self.enable_timeout, self.homing_timeout = enable_timeout, homing_timeout
            self.bus_info = dict(bus_info or {})
            self.units = DriveUnits(self._cpr_given if self._cpr_given is not None else np.ones(n))
            self.max_acceleration = np.full(n, np.inf)
            #: Every fault met (typed errors), oldest first; cleared by `reset()`.
            self.faults: list[RobotError] = []
            self.identities: list[dict] = []
            self._lock = threading.RLock()
            self._cond = threading.Condition()
            self._sw = np.zeros(n, dtype=np.int64)
            self._pos = np.zeros(n, dtype=np.int64)
            self._mode_display = np.zeros(n, dtype=np.int64)
            self._fresh: set[int] = set()
            self._booted: set[int] = set()
            self._hb_time = np.full(n, -np.inf)
            self._hb_state = np.zeros(n, dtype=np.int64)
            self._hb_lost: set[int] = set()
            self._cw = [0] * n
            self._mode = HM
            self._quick_stop_due = threading.Event()
            self._period: tuple[int, int] | None = None
            self._profile: tuple | None = None
            self._step_velocity, self._step_end, self._step_period = np.zeros(n), -math.inf, 0.0
            self._tpdo_hooked: set[int] = set()
            for j, nid in enumerate(self.node_ids):
                node = self.network.add_node(canopen.RemoteNode(nid, O.load_od(eds, nid)))
                node.sdo.RESPONSE_TIMEOUT = sdo_timeout
                node.nmt.add_heartbeat_callback(functools.partial(self._on_heartbeat, j))
                node.emcy.add_callback(functools.partial(self._on_emcy, j))
                self.nodes.append(node)
            self._watch = _BusWatch(self._background_fault)
            if self.network.notifier is not None:
                self.network.notifier.add_listener(self._watch)
            else:
                self.network.listeners.append(self._watch)
            self._heartbeat_task = self._send(lambda: self.network.send_periodic(
                0x700 + self.master_id, [_NMT_OPERATIONAL], heartbeat_period), "start the master heartbeat")
            self._monitor = threading.Thread(target=self._watchdog, name="cia402-monitor", daemon=True)
            self._monitor.start()
            self._start_up()
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ Robot API
    @property
    def limits(self) -> JointLimits:
        return self._limits

    def feedback_positions(self) -> np.ndarray:
        """Positions from the last TPDO (at the last SYNC), rad; no bus traffic."""
        with self._cond:
            return self.units.to_radians(self._pos.copy())

    def joint_positions(self) -> np.ndarray:
        """Position actual values 0x6064 read by SDO now, rad."""
        with self._lock:
            return self.units.to_radians([self._sdo(j, O.POSITION_ACTUAL) for j in range(len(self.nodes))])

    def joint_velocities(self) -> np.ndarray:
        """Velocity actual values 0x606C read by SDO now, rad/s."""
        with self._lock:
            return self.units.to_radians([self._sdo(j, O.VELOCITY_ACTUAL) for j in range(len(self.nodes))])

    def state(self) -> list[JointState]:
        """Per joint (1..n): position, velocity and the statusword's flag names, read by SDO."""
        out = []
        with self._lock:
            for j in range(len(self.nodes)):
                sw, mode = self._sdo(j, O.STATUSWORD), self._sdo(j, O.MODES_DISPLAY)
                pos, vel = self._sdo(j, O.POSITION_ACTUAL), self._sdo(j, O.VELOCITY_ACTUAL)
                cpr = self.units.counts_per_radian[j]
                out.append(JointState(j + 1, pos / cpr, vel / cpr, statusword_flags(sw, mode)))
        return out

    def _move_to(self, q: np.ndarray, duration: float) -> None:
        with self._lock:
            self._refuse_if_halted()
            self._ensure_mode(CSP)
            now = time.monotonic()
            start = self.step_start()
            v = (q - start) / duration
            v_prev = self._step_velocity if now <= self._step_end + 0.5 * self._step_period else 0.0
            amax = self.max_acceleration * (1.0 + VELOCITY_TOLERANCE)
            check_within((v - v_prev) / duration, -amax, amax, "step acceleration")
            value, index = self._set_period(duration)
            period = value * 10.0 ** index
            self._cycle([_ENABLE] * len(self.nodes), self.units.to_counts(q), CSP)
            self._step_velocity = (q - start) / period
            self._step_end, self._step_period = time.monotonic() + period, period

    def _set_velocities(self, qd: np.ndarray) -> None:
        with self._lock:
            self._refuse_if_halted()
            counts = self.units.rate_to_counts(qd)
            for j in range(len(self.nodes)):
                self._sdo(j, O.TARGET_VELOCITY, value=int(counts[j]))
            self._set_mode(PV)

    def point_move(self, q, speed: float = 0.5, timeout: float | None = None) -> None:
        """Profile position mode: each joint to q at `speed` × its velocity limit (acceleration
        at its limit); returns when every drive reports target reached, then back to CSP."""
        if not 0 < speed <= 1:
            raise ValueError(f"point_move: speed must be in (0, 1], got {speed}")
        q = joint_vector(q, self.n_joints, "point_move target")
        self._refuse_if_halted()
        lim = self.limits
        check_within(q, lim.lower, lim.upper, "position")
        with self._lock:
            self._refuse_if_halted()
            start = self.feedback_positions()
            velocity = np.maximum(self.units.rate_to_counts(speed * lim.max_velocity), 1)
            acceleration = np.maximum(self.units.rate_to_counts(self.max_acceleration), 1)
            if self._profile != (tuple(velocity), tuple(acceleration)):
                for j in range(len(self.nodes)):
                    self._sdo(j, O.PROFILE_VELOCITY, value=int(velocity[j]))
                    self._sdo(j, O.PROFILE_ACCELERATION, value=int(acceleration[j]))
                    self._sdo(j, O.PROFILE_DECELERATION, value=int(acceleration[j]))
                self._profile = (tuple(velocity), tuple(acceleration))
            targets = self.units.to_counts(q)
            n = len(self.nodes)
            self._set_mode(PP, targets)
            sw = self._cycle([_ENABLE | CW_NEW_SETPOINT | CW_CHANGE_IMMEDIATELY] * n, targets, PP)
            for j in np.flatnonzero((sw & SW_OMS_12) == 0):
                raise self._fail(NodeError(self.node_ids[j], statusword_flags(int(sw[j]), PP),
                                           "did not acknowledge the new set-point"))
            self._cycle([_ENABLE] * n, targets, PP)
            v, a = speed * lim.max_velocity, self.max_acceleration
            expected = float(np.max(np.abs(q - start) / v + v / a))
            self._await(lambda sw: np.all(sw & SW_TARGET_REACHED), [_ENABLE] * n, targets, PP,
                        2 * expected + 1.0 if timeout is None else timeout, "point move")
            self._set_mode(CSP)
        self._commanded = None

    def wait(self, timeout: float | None = None) -> bool:
        """Sleep until the last CSP step has ended; False if `timeout` s passed first."""
        left = self._step_end - time.monotonic()
        if timeout is not None and left > timeout:
            time.sleep(max(timeout, 0.0))
            return False
        if left > 0:
            time.sleep(left)
        return True

    def _halt(self) -> None:
        with self._lock:
            self._quick_stop(confirm=True)

    def _reset(self) -> None:
        with self._lock:
            self.faults.clear()
            self._start_up()

    def _home(self) -> None:
        with self._lock:
            self._set_mode(HM)
            self._run_homing(range(len(self.nodes)))
            self._set_mode(CSP)

    def describe(self) -> dict:
        return {**super().describe(), "bus": self.bus_info, "nodes": self.identities, "max_speed": self.max_speed,
                "counts_per_radian": self.units.counts_per_radian.tolist(),
                "max_acceleration": self.max_acceleration.tolist(),
                "heartbeat_ms": round(self.heartbeat_period * 1000)}

    def close(self) -> None:
        """Stop the monitor and the master heartbeat; disconnect the network if owned.  Sends nothing."""
        self._running = False
        self._closing = True
        if self._monitor is not None:
            self._wake.set()
            self._monitor.join()
            self._monitor = None
        if self._heartbeat_task is not None:
            self._heartbeat_task.stop()
            self._heartbeat_task = None
        if self._owns_network:
            self._owns_network = False
            try:
                self.network.disconnect()
            except can.CanError as exc:   # canopen re-raises a failure of its receive thread
                logger.warning("disconnect: %s", exc)
            return
        for node in self.nodes:
            if self.network.nodes.get(node.id) is node:
                del self.network[node.id]
        self.nodes = []
        if self._watch is not None and self.network.notifier is not None:
            self.network.notifier.remove_listener(self._watch)

    # ------------------------------------------------------------ start-up
    def _start_up(self) -> None:
        self._running = False
        self._quick_stop_due.clear()
        n = len(self.nodes)
        with self._cond:
            self._booted.clear()
        for node in self.nodes:
            self._send(lambda node=node: node.nmt.send_command(_NMT_RESET_COMM), "NMT reset communication")
        self._wait_nodes(lambda j: j in self._booted, self.boot_timeout,
                         lambda j: CommunicationTimeout(f"node {self.node_ids[j]}: no boot-up message within "
                                                        f"{self.boot_timeout} s after NMT reset communication"))
        since = time.monotonic()
        for j in range(n):
            self._sdo(j, O.PRODUCER_HEARTBEAT, value=round(self.heartbeat_period * 1000))
        wait = self.heartbeat_timeout + self.heartbeat_period
        self._wait_nodes(lambda j: self._hb_time[j] > since, wait,
                         lambda j: HeartbeatLost(self.node_ids[j], wait, f"node {self.node_ids[j]}: no heartbeat "
                                                 f"within {wait * 1e3:.0f} ms after setting 0x1017"))
        self._hb_lost.clear()
        self.identities = [self._identify(j) for j in range(n)]
        self._read_units_and_limits()
        for j in range(n):
            self._configure_pdos(j)
            if O.CONSUMER_HEARTBEAT in self.nodes[j].object_dictionary:
                self._sdo(j, O.CONSUMER_HEARTBEAT, 1,
                          value=self.master_id << 16 | round(self.heartbeat_timeout * 1000))
        started = time.monotonic()
        for node in self.nodes:
            self._send(lambda node=node: node.nmt.send_command(_NMT_START), "NMT start")
        self._wait_nodes(lambda j: self._hb_time[j] > started and self._hb_state[j] == _NMT_OPERATIONAL, wait,
                         lambda j: self._not_started(j, started, wait))
        positions = [self._sdo(j, O.POSITION_ACTUAL) for j in range(n)]
        statuswords = [self._sdo(j, O.STATUSWORD) for j in range(n)]
        with self._cond:   # never held across bus traffic: the TPDO and heartbeat callbacks take it
            self._pos[:], self._sw[:] = positions, statuswords
        self._cw = [0] * n
        self._enable(HM)
        to_home = [j for j in range(n) if not self._sw[j] & SW_OMS_12]
        if to_home and not self.home_unreferenced:
            j = to_home[0]
            raise self._fail(NodeError(self.node_ids[j], statusword_flags(int(self._sw[j]), HM),
                                       "is not referenced (homing attained bit clear in homing mode); "
                                       "open with home=True to home it"))
        if to_home:
            logger.info("homing node(s) %s", ", ".join(str(self.node_ids[j]) for j in to_home))
            self._run_homing(to_home)
        self._set_mode(CSP)
        self._period = None
        self._step_end = -math.inf
        if self.faults:   # met in the background meanwhile (e.g. an EMCY)
            raise self.faults[0]
        self._running = True

    def _not_started(self, j: int, started: float, wait: float) -> RobotError:
        nid = self.node_ids[j]
        if self._hb_time[j] <= started:
            return HeartbeatLost(nid, wait, f"node {nid}: no heartbeat within {wait * 1e3:.0f} ms after NMT start")
        return CommunicationTimeout(f"node {nid}: not OPERATIONAL within {wait * 1e3:.0f} ms after NMT start "
                                    f"(NMT state {self._hb_state[j]})")

    def _identify(self, j: int) -> dict:
        nid = self.node_ids[j]
        device_type = self._sdo(j, O.DEVICE_TYPE)
        if device_type & 0xFFFF != O.DRIVE_PROFILE:
            raise self._fail(NodeError(nid, (), f"device type 0x{device_type:08X} is not a CiA 402 drive"))
        modes = self._sdo(j, O.SUPPORTED_DRIVE_MODES)
        missing = [name for name, bit in _REQUIRED_MODES.items() if not modes >> bit & 1]
        if missing:
            raise self._fail(NodeError(nid, (), f"supported drive modes 0x{modes:08X} lack {', '.join(missing)}"))
        ident = {"node": nid, **{key: self._sdo(j, O.IDENTITY, sub) for sub, key in
                                 ((1, "vendor_id"), (2, "product_code"), (3, "revision"), (4, "serial"))}}
        logger.info("node %d: vendor 0x%08X, product 0x%08X, revision 0x%08X, serial %d", nid, ident["vendor_id"],
                    ident["product_code"], ident["revision"], ident["serial"])
        return ident

    def _read_units_and_limits(self) -> None:
        n = len(self.nodes)
        if self._cpr_given is None:
            self.units = DriveUnits([counts_per_radian(
                self._sdo(j, O.POSITION_ENCODER_RESOLUTION, 1), self._sdo(j, O.POSITION_ENCODER_RESOLUTION, 2),
                self._sdo(j, O.GEAR_RATIO, 1), self._sdo(j, O.GEAR_RATIO, 2)) for j in range(n)])
        cpr = self.units.counts_per_radian
        lim = self._configured_limits
        lo, hi = np.ceil(lim.lower * cpr).astype(np.int64), np.floor(lim.upper * cpr).astype(np.int64)
        self.units.to_counts(lim.lower), self.units.to_counts(lim.upper)   # INTEGER32 range check
        for j in range(n):
            self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 1, value=int(lo[j]))
            self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 2, value=int(hi[j]))
            back = (self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 1), self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 2))
            if back != (lo[j], hi[j]):
                raise self._fail(NodeError(self.node_ids[j], (), f"software position limits 0x607D read back as "
                                           f"{back}, written ({lo[j]}, {hi[j]})"))
        drive_velocity = self.units.to_radians([self._sdo(j, O.MAX_PROFILE_VELOCITY) for j in range(n)])
        drive_acceleration = self.units.to_radians([self._sdo(j, O.MAX_ACCELERATION) for j in range(n)])
        for j in np.flatnonzero((drive_velocity <= 0) | (drive_acceleration <= 0)):
            raise self._fail(NodeError(self.node_ids[j], (), "max profile velocity 0x607F and max acceleration "
                                       "0x60C5 must be positive"))
        self._limits = JointLimits(lim.lower, lim.upper,
                                   np.minimum(lim.max_velocity, drive_velocity) * self.max_speed)
        self.max_acceleration = (drive_acceleration if self._acc_given is None
                                 else np.minimum(drive_acceleration, self._acc_given))

    def _configure_pdos(self, j: int) -> None:
        """RPDO1/TPDO1 as in the module doc, synchronous; every other PDO of the node disabled."""
        node = self.nodes[j]
        for pdo, entries, cob in ((node.rpdo, _RPDO1, 0x200 + node.id), (node.tpdo, _TPDO1, 0x180 + node.id)):
            if 1 not in pdo.map:
                raise self._fail(NodeError(node.id, (), "object dictionary lacks PDO 1"))
            for k, m in pdo.map.items():
                if k == 1:
                    continue
                record = m.com_record[1]
                cob_id = self._guard(j, record.od.index, 1, lambda record=record: record.raw)
                if not cob_id & O.PDO_INVALID:
                    self._guard(j, record.od.index, 1, lambda r=record, c=cob_id: setattr(r, "raw", c | O.PDO_INVALID),
                                "download")
            m = pdo.map[1]
            m.clear()
            for index, sub, bits in entries:
                if m.add_variable(index, sub, bits) is None:
                    raise self._fail(NodeError(node.id, (), f"object dictionary lacks 0x{index:04X}"))
            m.cob_id, m.trans_type, m.enabled = cob, 1, True
            m.inhibit_time = m.event_timer = m.sync_start_value = None
            self._guard(j, m.com_record.od.index, 1, m.save, "download")
        rpdo = node.rpdo.map[1]
        if rpdo.on_message in self.network.subscribers.get(rpdo.cob_id, ()):
            self.network.unsubscribe(rpdo.cob_id, rpdo.on_message)   # a bus that echoes must not overwrite it
        if j not in self._tpdo_hooked:
            node.tpdo.map[1].add_callback(functools.partial(self._on_tpdo, j))
            self._tpdo_hooked.add(j)

    # ------------------------------------------------------------ state machine and modes
    def _enable(self, mode: int) -> None:
        """Drive every node to OPERATION ENABLED in `mode`; targets are the actual positions."""
        deadline = time.monotonic() + self.enable_timeout
        sw = self._sw.copy()
        while True:
            states = [decode_state(int(s)) for s in sw]
            if all(s is State.OPERATION_ENABLED for s in states) and np.all(self._mode_display == mode):
                self._mode = mode
                return
            if time.monotonic() > deadline:
                j = next(j for j, s in enumerate(states) if s is not State.OPERATION_ENABLED or
                         self._mode_display[j] != mode)
                raise self._fail(self._drive_fault(j, f"not OPERATION ENABLED in mode {mode} within "
                                                      f"{self.enable_timeout} s"))
            cws = []
            for j, state in enumerate(states):
                command = TOWARDS_ENABLED[state]
                if command is Command.FAULT_RESET:   # bit 7 acts on its rising edge
                    cws.append(0 if self._cw[j] & CW_FAULT_RESET else CW_FAULT_RESET)
                elif command is None:
                    cws.append(_ENABLE if state is State.OPERATION_ENABLED else self._cw[j] & ~CW_FAULT_RESET)
                else:
                    cws.append(command.word)
            if any(TOWARDS_ENABLED[s] is None and s is not State.OPERATION_ENABLED for s in states):
                time.sleep(_POLL)
            with self._cond:
                targets = self._pos.copy()
            sw = self._cycle(cws, targets, mode, raise_on_fault=False)

    def _set_mode(self, mode: int, targets=None) -> None:
        """Switch every (enabled) node to `mode`, holding where it is (or taking `targets`)."""
        if mode == self._mode and np.all(self._mode_display == mode):
            return
        if self._mode == PV:
            for j in range(len(self.nodes)):
                self._sdo(j, O.TARGET_VELOCITY, value=0)
            self._cycle([_ENABLE] * len(self.nodes), self._pos.copy(), self._mode)
        with self._cond:
            held = self._pos.copy() if targets is None else targets
        self._mode = mode
        self._step_end = -math.inf   # the CSP step history ends with the mode
        self._await(lambda sw: np.all(self._mode_display == mode), [_ENABLE] * len(self.nodes), held, mode,
                    self.enable_timeout, f"switch to mode {mode}")

    def _ensure_mode(self, mode: int) -> None:
        if self._mode != mode:
            self._set_mode(mode)

    def _run_homing(self, joints) -> None:
        joints = list(joints)
        n = len(self.nodes)
        cws = [_ENABLE | (CW_NEW_SETPOINT if j in joints else 0) for j in range(n)]
        self._cycle([_ENABLE] * n, self._pos.copy(), HM)   # bit 4 low first: homing starts on its edge

        def done(sw):
            for j in joints:
                if sw[j] & SW_OMS_13:
                    raise self._fail(self._drive_fault(j, "homing error"))
            return all(sw[j] & SW_OMS_12 and sw[j] & SW_TARGET_REACHED for j in joints)

        self._cycle(cws, self._pos.copy(), HM)
        self._await(done, cws, None, HM, self.homing_timeout, "homing")
        self._cycle([_ENABLE] * n, self._pos.copy(), HM)

    def _await(self, condition, cws, targets, mode: int, timeout: float, what: str) -> np.ndarray:
        """Cycle every `_POLL` s until `condition(statuswords)`; CommunicationTimeout after `timeout`."""
        deadline = time.monotonic() + timeout
        while True:
            with self._cond:
                held = self._pos.copy() if targets is None else targets
            sw = self._cycle(cws, held, mode)
            if condition(sw):
                return sw
            if time.monotonic() > deadline:
                raise self._fail(CommunicationTimeout(f"{what} not finished within {timeout:.3g} s"))
            time.sleep(_POLL)

    def _set_period(self, duration: float) -> tuple[int, int]:
        period = interpolation_period(duration)
        if period != self._period:
            for j in range(len(self.nodes)):
                self._sdo(j, O.INTERPOLATION_PERIOD, 1, value=period[0])
                self._sdo(j, O.INTERPOLATION_PERIOD, 2, value=period[1])
            self._period = period
        return period

    # ------------------------------------------------------------ cycles
    def _exchange(self, cws, targets, mode: int) -> np.ndarray:
        """RPDO1 to every node, SYNC, every TPDO1 awaited; returns the statuswords.  No side effects
        on failure (BusError, CommunicationTimeout)."""
        n = len(self.nodes)

        def send():
            for j, node in enumerate(self.nodes):
                m = node.rpdo.map[1]
                m.map[0].raw, m.map[1].raw, m.map[2].raw = int(cws[j]), int(targets[j]), int(mode)
                self._transmit(m.cob_id, m.data)
            with self._cond:
                self._fresh.clear()
            self._transmit(self.network.sync.cob_id, b"")

        _sent(send, "send the cycle")
        with self._cond:
            if not self._cond.wait_for(lambda: len(self._fresh) == n, self.pdo_timeout):
                missing = [self.node_ids[j] for j in range(n) if j not in self._fresh]
                raise CommunicationTimeout(f"no TPDO from node(s) {', '.join(map(str, missing))} within "
                                           f"{self.pdo_timeout * 1e3:.0f} ms after SYNC")
            sw = self._sw.copy()
        self._cw = [int(c) for c in cws]
        return sw

    def _cycle(self, cws, targets, mode: int, raise_on_fault: bool = True) -> np.ndarray:
        try:
            sw = self._exchange(cws, targets, mode)
        except RobotError as exc:
            raise self._fail(exc) from None
        if raise_on_fault:
            for j, s in enumerate(sw):
                if decode_state(int(s)) in _FAULT_STATES:
                    raise self._fail(self._drive_fault(j, "fault reported in the statusword"))
        return sw

    def _quick_stop(self, confirm: bool) -> None:
        """Controlword quick stop to every node (RPDO + SYNC); with `confirm`, raise unless every
        node answered and none is still OPERATION ENABLED."""
        with self._cond:
            held = self._pos.copy()
        try:
            sw = self._exchange([_QUICK_STOP] * len(self.nodes), held, self._mode)
        except RobotError as exc:
            logger.warning("quick stop: %s", exc)
            if confirm:
                raise
            return
        still = [self.node_ids[j] for j, s in enumerate(sw) if decode_state(int(s)) is State.OPERATION_ENABLED]
        if still and confirm:
            raise CommunicationTimeout(f"quick stop: node(s) {', '.join(map(str, still))} still OPERATION ENABLED")
        logger.info("quick stop sent to nodes %s", ", ".join(map(str, self.node_ids)))

    # ------------------------------------------------------------ faults
    def _fail(self, exc: RobotError) -> RobotError:
        """Record `exc`, latch, quick-stop every node; returns `exc` for the caller to raise."""
        self.faults.append(exc)
        self._latch(f"{type(exc).__name__}: {exc}")
        if self._running:
            self._quick_stop(confirm=False)
        return exc

    def _background_fault(self, exc: RobotError) -> None:
        """A fault seen off the command path: record, latch, and let the monitor quick-stop."""
        if self._closing:
            return
        logger.warning("%s: %s", type(exc).__name__, exc)
        self.faults.append(exc)
        self._latch(f"{type(exc).__name__}: {exc}")
        if self._running:
            self._quick_stop_due.set()
            self._wake.set()

    def _drive_fault(self, j: int, message: str) -> DriveFault:
        nid = self.node_ids[j]
        try:
            code = self._sdo_raw(j, O.ERROR_CODE, None, None)
        except RobotError:
            code = None
        emcy = self.nodes[j].emcy.active[-1] if self.nodes[j].emcy.active else None
        with self._cond:
            flags = statusword_flags(int(self._sw[j]), int(self._mode_display[j]))
        return DriveFault(nid, flags, error_code=code, emcy_code=None if emcy is None else emcy.code,
                          emcy_register=None if emcy is None else emcy.register, message=message)

    def _watchdog(self) -> None:
        """Monitor thread: heartbeat consumer, receive thread, deferred quick stops."""
        period = min(self.heartbeat_period / 2, 0.02)
        while not self._closing:
            self._wake.wait(period)
            self._wake.clear()
            if self._closing:
                return
            if self._running:
                now = time.monotonic()
                for j in np.flatnonzero(now - self._hb_time > self.heartbeat_timeout):
                    if j not in self._hb_lost:
                        self._hb_lost.add(j)
                        self._background_fault(HeartbeatLost(self.node_ids[j], self.heartbeat_timeout))
                notifier = self.network.notifier
                if notifier is not None and notifier.exception is not None and not self._receive_failed:
                    self._receive_failed = True
                    self._background_fault(BusError(f"CAN receive thread failed: {notifier.exception}"))
            if self._quick_stop_due.is_set() and self._running:
                self._quick_stop_due.clear()
                with self._lock:
                    self._quick_stop(confirm=False)

    # ------------------------------------------------------------ bus callbacks (notifier thread)
    def _on_tpdo(self, j: int, m) -> None:
        sw, pos, mode = (var.raw for var in m.map)
        with self._cond:
            self._sw[j], self._pos[j], self._mode_display[j] = sw, pos, mode
            self._fresh.add(j)
            self._cond.notify_all()

    def _on_heartbeat(self, j: int, state: int) -> None:
        with self._cond:
            self._hb_time[j] = time.monotonic()
            self._hb_state[j] = state
            if state == 0:
                self._booted.add(j)
            self._cond.notify_all()
        if self._running and state != _NMT_OPERATIONAL:
            self._running_lost(j, state)

    def _running_lost(self, j: int, state: int) -> None:
        what = "sent a boot-up message" if state == 0 else f"left OPERATIONAL (NMT state {state})"
        self._background_fault(CommunicationTimeout(f"node {self.node_ids[j]} {what}"))

    def _on_emcy(self, j: int, emcy) -> None:
        if emcy.code & 0xFF00 == 0:   # error reset / no error
            return
        self._background_fault(DriveFault(self.node_ids[j], (), emcy_code=emcy.code, emcy_register=emcy.register,
                                          message="drive fault announced by EMCY"))

    # ------------------------------------------------------------ SDO and sends
    def _wait_nodes(self, ready, timeout: float, error) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: all(ready(j) for j in range(len(self.nodes))), timeout):
                raise self._fail(error(next(j for j in range(len(self.nodes)) if not ready(j))))

    def _send(self, fn, what: str):
        try:
            return _sent(fn, what)
        except BusError as exc:
            raise self._fail(exc) from None

    def _transmit(self, cob_id: int, data) -> None:
        """A frame canopen encoded, sent as `Network.send_message` does but without re-raising a failure
        of the receive thread (the monitor reports that), so a quick stop still goes out."""
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        with self.network.send_lock:
            self.network.bus.send(msg)

    def _sdo_raw(self, j: int, index: int, sub: int | None, value):
        """Read (value None) or write an object by SDO; typed errors, no side effects."""
        node = self.nodes[j]
        if index not in node.object_dictionary:
            raise NodeError(node.id, (), f"object dictionary lacks 0x{index:04X}")
        var = node.sdo[index] if sub is None else node.sdo[index][sub]
        try:
            if value is None:
                return var.raw
            var.raw = value
            return value
        except SdoAbortedError as exc:
            raise SdoAbort(node.id, index, sub or 0, exc.code, "upload" if value is None else "download") from None
        except SdoCommunicationError as exc:
            raise CommunicationTimeout(f"node {node.id}: SDO {'upload' if value is None else 'download'} of "
                                       f"0x{index:04X}:{sub or 0:02X}: {exc}") from None
        except (can.CanError, OSError, RuntimeError) as exc:
            raise BusError(f"node {node.id}: SDO of 0x{index:04X}: {exc}") from None

    def _sdo(self, j: int, index: int, sub: int | None = None, value=None):
        try:
            return self._sdo_raw(j, index, sub, value)
        except RobotError as exc:
            raise self._fail(exc) from None

    def _guard(self, j: int, index: int, sub: int, fn, action: str = "upload"):
        """Run a canopen call doing SDO transfers of node j (e.g. `PdoMap.save`) with typed errors."""
        try:
            return fn()
        except SdoAbortedError as exc:
            raise self._fail(SdoAbort(self.node_ids[j], index, sub, exc.code, action)) from None
        except SdoCommunicationError as exc:
            raise self._fail(CommunicationTimeout(f"node {self.node_ids[j]}: SDO {action} of 0x{index:04X}: "
                                                  f"{exc}")) from None
        except (can.CanError, OSError, RuntimeError) as exc:
            raise self._fail(BusError(f"node {self.node_ids[j]}: {exc}")) from None


def open_cia402(interface: str | None = None, channel=None, bitrate: int | None = None, node_ids=None, eds=None,
                bus_options: dict | None = None, home: bool = False, max_speed: float = 1.0, **kw) -> Cia402Chain:
    """Connect a canopen `Network` (python-can gets only the interface, channel, bitrate and
    `bus_options` given; its own configuration supplies the rest) and return a `Cia402Chain`
    of `node_ids` (default 2..8, joint 1 first) that owns the network.  Other keyword
    arguments go to `Cia402Chain`."""
    config = bus_config(interface, channel, bitrate, bus_options)
    network = new_network()
    try:
        network.connect(**config)
    except (can.CanError, OSError) as exc:
        raise BusError(f"cannot open the CAN bus {config or '(python-can configuration)'}: {exc}") from None
    return Cia402Chain(network, DEFAULT_NODE_IDS if node_ids is None else node_ids, eds=eds, home=home,
                       max_speed=max_speed, owns_network=True, bus_info=config, **kw)
