"""`Cia402Chain`: a `hal.Robot` over CiA 402 drives on a CANopen bus, built on `canopen`.

Opening (`enable=False`; `hal.base`: start-up in two steps) only reads, by SDO upload (served in
PRE-OPERATIONAL and OPERATIONAL, so no NMT command is needed): device type 0x1000 (profile
402), supported drive modes 0x6502 (CSP and profile position needed), identity 0x1018,
statusword, mode display, position 0x6064, error code 0x603F, the factor group 0x608F/0x6091,
and the optional objects the run may use (0x1016, 0x1017, 0x607D, 0x607F, 0x6084, 0x606C,
0x60C5, 0x60FF: an SDO abort 0x06020000/0x06090011 means "not there").  The NMT state comes
from the drives' heartbeats when they produce one (0x1017 > 0).  Nothing is written, no NMT
command, SYNC, PDO or heartbeat is sent.  `describe()` shows each drive (state: ready, halted
(QUICK STOP ACTIVE), fault, disabled (SWITCH ON DISABLED, NOT READY TO SWITCH ON); flags: the
statusword's names, CiA 402 state first); `needs_reset()` names the drives in FAULT (error code,
EMCY if one was heard) or QUICK STOP ACTIVE.

`enable(reset, home)` (after the operator's yes) refuses a faulted or quick-stopped chain unless
`reset=True` (`RobotHalted` naming the nodes), and `home=True` unless every drive has homing
mode; then:
1. the master heartbeat starts (its own thread, `heartbeat_period`); NMT reset communication of
   every node, each boot-up message awaited;
2. producer heartbeat 0x1017 written and a heartbeat awaited from every node; from then on a node
   silent for longer than `heartbeat_timeout` (default `DEFAULT_HEARTBEAT_TIMEOUT`, sized for a
   loaded host) is a fault, and every drive with a 0x1016 consumes the master's heartbeat with
   that time, so drives stop by themselves when the master goes away;
3. software position limits 0x607D written from `limits` (rounded inwards) and read back, where
   the drive has them (else the chain's own checks alone keep the limits);
4. PDO mapping by SDO (canopen `PdoMap.save`): RPDO1 = controlword 0x6040, target position
   0x607A, mode 0x6060; TPDO1 = statusword 0x6041, position actual 0x6064, mode display 0x6061;
   both synchronous (transmission type 1); every other PDO disabled;
5. NMT start; the state machine to OPERATION ENABLED (a fault reset — the controlword's bit 7
   edge — only with `reset=True`) in homing mode (6) where the drive has it: one that is not
   referenced (statusword bit 12 clear) is refused (`NodeError`) unless `home=True`, then homed.
   A drive without homing mode is taken as referenced (an absolute encoder).  Then cyclic
   synchronous position mode (8).  `home()` homes every drive.
Arm model (`arm=`, a `rigmodel.ArmModel`): one node per joint, so `arm.n` nodes (default ids
2..n+1, `default_node_ids`; another count is refused, `JointCountMismatch` naming both, before
anything is sent).  No arm: the PowerCube's model, whose first n joints a shorter chain (a bench
of drives) takes.  `limits` replaces the model's limits (one per node).
Limits: the velocity limit is min(`limits.max_velocity`, the drive's 0x607F) — unscaled, the
servo loop scales it once; the acceleration limit the drive's 0x60C5 (or `max_acceleration` if
smaller); a drive without 0x60C5 gets `max_acceleration`, else the model's velocity limit reached
in `FALLBACK_ACCELERATION_TIME` s (logged); the model's acceleration limit, where it states one,
bounds each.  Without 0x607F the model's velocity limit alone.

A cycle is one RPDO1 to every node, one SYNC, and the TPDO1 of every node awaited
(`pdo_timeout`): 2n + 1 frames for n nodes.  SYNC is produced by the cycle, once per step (it starts
the drives' next CSP segment; the drives do not watch a SYNC period), the heartbeat by its own
thread, so neither waits on the loop's compute.  A stall of the whole host (a C call holding the
interpreter, as a render can) is not taken for a fault: an SDO request unanswered is sent once more,
a TPDO wait that woke late gets its time once more, the heartbeats are re-checked a period after.
`move_to(q, T)` is one cycle with 0x60C2 = T
(written only when T changes, rounded up to a representable value·10^index): the drives reach q
one period later, so the servo loop streams one step per period without waiting.  Besides the
base checks, which hold the step acceleration |v − v_prev| / T within the acceleration limit
(`hal.base`; v_prev: the last step's velocity if it ended less than T/2 ago, else 0, as the drives
take it).  `point_move` runs
profile position mode (1); `set_velocities` profile velocity mode (3, where the drives have it).

Faults: a statusword fault bit, an EMCY, a node's heartbeat missing, a node leaving OPERATIONAL,
an SDO abort or time-out, a missing TPDO, a bus error (a send refused, an error frame, the
receive thread failing), another master (an NMT command for our nodes, a SYNC or an RPDO of our
nodes that this master did not send: `SecondMaster`, naming the COB-ID) → quick stop of every
node (controlword 0x0002 by RPDO and SYNC) and `_latch`, so motion raises `RobotHalted` until
`reset()`.  Faults met in a command raise typed errors (all `RobotError`s): `DriveFault` (node,
0x603F and EMCY decoded), `SdoAbort`, `HeartbeatLost`, `CommunicationTimeout`, `BusError`; those
seen in the background are found in `faults` and in the halt reason.

`close()` (every way out) leaves the drives safe and not faulted: quick stop (standstill awaited),
then disable voltage and shutdown → READY TO SWITCH ON (power stage off; a drive already in FAULT
stays so, it is not reset); each 0x1016 consumer the master set is given back the value found at
opening (0, disabled, if that value watched this master); NMT enter PRE-OPERATIONAL (PDOs no
longer act); only then the master heartbeat stops and the bus is released.  A chain never
enabled sends nothing on close.  `can_log` (`open_cia402`) records every frame sent and received
with python-can's `can.Logger`.
"""
from __future__ import annotations

import collections
import functools
import logging
import math
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hal.base import JointState, Robot, arm_limits, check_timeout, check_within, joint_vector
from hal.cia402 import od as O
from hal.cia402.bus import MASTER_ID, bus_config, check_node_ids, default_node_ids, frame_name, new_network
from hal.cia402.codes import describe_code
from hal.cia402.errors import DriveFault, HeartbeatLost, NodeError, SdoAbort, SecondMaster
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
from hal.errors import BusError, CommunicationTimeout, RobotError, RobotHalted
from rigmodel.kinematics import JointLimits

if TYPE_CHECKING:
    from rigmodel.arm import ArmModel

logger = logging.getLogger(__name__)

PP, PV, HM, CSP = O.PP, O.PV, O.HM, O.CSP
#: Modes every drive must support (0x6502 bits): streaming and point moves.
_REQUIRED_MODES = {"profile position": O.MODE_BITS[PP], "cyclic synchronous position": O.MODE_BITS[CSP]}
_ENABLE = Command.ENABLE_OPERATION.word
_QUICK_STOP = Command.QUICK_STOP.word
_DISABLE_VOLTAGE = Command.DISABLE_VOLTAGE.word
_SHUTDOWN = Command.SHUTDOWN.word
_RPDO1 = ((O.CONTROLWORD, 0, 16), (O.TARGET_POSITION, 0, 32), (O.MODES_OF_OPERATION, 0, 8))
_TPDO1 = ((O.STATUSWORD, 0, 16), (O.POSITION_ACTUAL, 0, 32), (O.MODES_DISPLAY, 0, 8))
_NMT_START, _NMT_PRE_OPERATIONAL, _NMT_RESET_COMM = 0x01, 0x80, 0x82
_NMT_OPERATIONAL = 5
_NMT_NAMES = {0: "BOOT-UP", 4: "STOPPED", 5: "OPERATIONAL", 127: "PRE-OPERATIONAL"}
_FAULT_STATES = (State.FAULT, State.FAULT_REACTION_ACTIVE)
_STATE_WORDS = {State.FAULT: "fault", State.FAULT_REACTION_ACTIVE: "fault", State.QUICK_STOP_ACTIVE: "halted",
                State.NOT_READY_TO_SWITCH_ON: "disabled", State.SWITCH_ON_DISABLED: "disabled",
                State.READY_TO_SWITCH_ON: "ready", State.SWITCHED_ON: "ready", State.OPERATION_ENABLED: "ready"}
#: COB-ID function codes (bits 10..7) of frames only a drive sends: TPDO1–4, SDO answer, heartbeat
#: (EMCY shares 0x080 with SYNC and is told apart in `_BusWatch.foreign`).
_SLAVE_FUNCTIONS = frozenset((0x180, 0x280, 0x380, 0x480, 0x580, 0x700))
#: SDO abort codes meaning "the drive has no such object / sub-index" (an optional object it lacks).
_ABSENT = (0x06020000, 0x06090011)
#: Optional objects read at opening: (index, sub-index).
_OPTIONAL = ((O.CONSUMER_HEARTBEAT, 1), (O.PRODUCER_HEARTBEAT, None), (O.SOFTWARE_POSITION_LIMIT, 1),
             (O.MAX_PROFILE_VELOCITY, None), (O.MAX_ACCELERATION, None), (O.PROFILE_DECELERATION, None),
             (O.VELOCITY_ACTUAL, None), (O.TARGET_VELOCITY, None))
_POLL = 0.005
#: python-can log formats accepted for `can_log`.
LOG_SUFFIXES = (".asc", ".blf", ".log")
#: Consumer time the master sets in the drives and applies to theirs (s): long enough for a loaded
#: host (a render or a compile holding the interpreter for a second), short enough to stop an arm
#: whose master died.
DEFAULT_HEARTBEAT_TIMEOUT = 2.0
#: Without 0x60C5 (and no `max_acceleration`): the velocity limit reached in this many seconds.
FALLBACK_ACCELERATION_TIME = 0.2
#: How long `close()` waits for the quick stop to reach standstill before it switches the drives off (s).
STOP_TIMEOUT = 5.0
#: How long a sent frame may be echoed back (a bus with `receive_own_messages`) and still be ours (s).
ECHO_WINDOW = 2.0
#: A wait for TPDOs that wakes more than this many seconds past its deadline saw the host stall (the
#: receive thread stalled with it): it is given `pdo_timeout` once more before it fails.
STALL_TOLERANCE = 0.01
#: Attempts of an SDO request that gets no answer within `sdo_timeout` (canopen's `MAX_RETRIES`; an answer
#: to another object than the one asked for is refused by canopen, so a late answer is never misread).
SDO_ATTEMPTS = 2
#: How long after the boot-up messages the echo of the first NMT commands is awaited (s).
ECHO_LEARN_TIME = 0.2


def interpolation_period(duration: float) -> tuple[int, int]:
    """(value, index) of 0x60C2 for the shortest period value·10^index ≥ `duration` with value ≤ 255."""
    for index in range(-6, 3):
        value = math.ceil(duration / 10.0 ** index - 1e-9)
        if value <= 255:
            return max(value, 1), index
    raise ValueError(f"step duration {duration} s is too long for the interpolation time period 0x60C2")


def _state_of(statusword: int) -> State | None:
    """The CiA 402 state a statusword shows, None for a pattern the standard does not define."""
    try:
        return decode_state(int(statusword))
    except ValueError:
        return None


def _per_joint(value, n: int) -> np.ndarray | None:
    """None, or one value (or n values) as a float (n,) array."""
    return None if value is None else np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


def _seconds(value, what: str) -> float:
    """`value` as a positive finite number of seconds (ValueError naming `what`)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not (math.isfinite(value) and value > 0):
        raise ValueError(f"cia402: {what} must be a positive number of seconds, got {value!r}")
    return float(value)


def _sent(fn, what: str):
    """Run a send; a refused send (python-can error, OS error, no bus) becomes `BusError`."""
    try:
        return fn()
    except (can.CanError, OSError, RuntimeError) as exc:
        raise BusError(f"cannot {what}: {exc}") from None


class _Traffic:
    """Every frame this master sends goes through `send`: logged (`log`, a python-can writer, also fed
    the frames received) and, on a bus that echoes sent frames, remembered for `ECHO_WINDOW` s so that
    its echo is not taken for another master's frame: each sent frame excuses one equal frame heard.
    Whether the bus echoes (udp_multicast does; `receive_own_messages` asks for it) is `echo`: True
    when asked for, else learnt from the first NMT commands (`learn_echo`).  Thread-safe."""

    def __init__(self, network: canopen.Network, log: can.Listener | None, echo: bool | None):
        self.network, self.log, self.echo = network, log, echo
        self._log_lock = threading.Lock()
        self._sent: collections.deque = collections.deque()
        self._echo_heard = threading.Event()

    def send(self, msg: can.Message) -> None:
        """The frame is remembered before it is sent: a stop signal raised in the main thread once the frame
        is out (inside python-can's send) must not leave its echo unexcused (a false `SecondMaster`); a
        send the bus refuses forgets it again."""
        network = self.network
        with network.send_lock:
            if network.bus is None:
                raise RuntimeError("not connected to a CAN bus")
            remember = self.echo is not False
            if remember:
                self._sent.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))
            try:
                network.bus.send(msg)
            except (can.CanError, OSError):
                if remember:
                    self._sent.pop()
                raise
        if self.log is not None:
            msg.timestamp, msg.is_rx = time.time(), False  # logged as sent (Tx), as the PowerCube link logs
            self.record(msg)

    def record(self, msg: can.Message) -> None:
        with self._log_lock:
            if self.log is not None:
                self.log.on_message_received(msg)

    def is_echo(self, msg: can.Message) -> bool:
        """True once for each frame this master sent within `ECHO_WINDOW` s that `msg` repeats."""
        if self.echo is False:
            return False
        key = (msg.arbitration_id, bytes(msg.data))
        with self.network.send_lock:
            now = time.monotonic()
            while self._sent and now - self._sent[0][0] > ECHO_WINDOW:
                self._sent.popleft()
            for k, (_, cob, data) in enumerate(self._sent):
                if (cob, data) == key:
                    del self._sent[k]
                    self._echo_heard.set()
                    return True
        return False

    def learn_echo(self, timeout: float) -> None:
        """Once, after the first NMT commands went out: the bus echoes if one came back within `timeout` s."""
        if self.echo is None:
            self.echo = self._echo_heard.wait(timeout)
            logger.info("the bus %s this master's frames", "echoes" if self.echo else "does not echo")
            if not self.echo:
                with self.network.send_lock:
                    self._sent.clear()

    def close(self) -> None:
        if self.log is not None:
            with self._log_lock:
                log, self.log = self.log, None
                log.stop()


class _BusWatch(can.Listener):
    """Every received frame: logged; error frames reported; an NMT command for our nodes, a SYNC or an
    RPDO of our nodes that this master did not send reported as `SecondMaster` (once per COB-ID until
    `reset()`).  A failing receive thread is seen by the monitor (`Notifier.exception`)."""

    def __init__(self, chain: Cia402Chain):
        self._chain = chain
        self._ids = frozenset(chain.node_ids)
        self.reported: set[int] = set()

    def on_message_received(self, msg: can.Message) -> None:
        chain = self._chain
        if chain._traffic.log is not None:
            chain._traffic.record(msg)
        if msg.is_error_frame:
            chain._background_fault(BusError(f"error frame received (id 0x{msg.arbitration_id:X}, "
                                              f"data {bytes(msg.data).hex()})"))
            return
        cob = msg.arbitration_id
        if cob & 0x780 in _SLAVE_FUNCTIONS:   # TPDO, SDO answer, heartbeat, EMCY: a drive's frame
            return
        what = self.foreign(msg)
        if what is None or chain._traffic.is_echo(msg) or cob in self.reported:
            return
        self.reported.add(cob)
        chain._background_fault(SecondMaster(cob, what))

    def foreign(self, msg: can.Message) -> str | None:
        """What `msg` is if it is a master's frame for our nodes (NMT, SYNC, RPDO), else None."""
        if msg.is_extended_id or msg.is_remote_frame:
            return None
        cob, data, ids = msg.arbitration_id, bytes(msg.data), self._ids
        if cob == 0x000 and len(data) >= 2 and (data[1] == 0 or data[1] in ids):
            return f"NMT command 0x{data[0]:02X} for {'every node' if data[1] == 0 else f'node {data[1]}'}"
        if cob == 0x080:
            return "SYNC"
        if cob & 0x780 in (0x200, 0x300, 0x400, 0x500) and cob & 0x7F in ids:
            return frame_name(cob)
        return None


class Cia402Chain(Robot):
    """CiA 402 drives `node_ids` (joint 1 first; default 2..n+1) on a canopen `network`, driving `arm`.

    `eds`: the EDS describing the drives (default the built-in one).  `limits`: joint limits
    (default the model's, module doc: arm model).  `enable` (default True):
    run `enable(reset=False, home=home)` at once; False only reads (module doc).  `log`: a
    python-can writer recording the traffic (closed with the chain).  `owns_network` makes
    `close()` disconnect it.  Times in seconds; `heartbeat_timeout` (default
    `DEFAULT_HEARTBEAT_TIMEOUT`) must exceed `heartbeat_period` and be at most 65.535 s.
    """

    name = "cia402"
    realtime = True

    def __init__(self, network: canopen.Network, node_ids=None, *, eds=None, arm: ArmModel | None = None,
                 limits: JointLimits | None = None, counts_per_radian=None, max_acceleration=None,
                 enable: bool = True, home: bool = False, master_id: int = MASTER_ID, sdo_timeout: float = 0.3,
                 pdo_timeout: float = 0.2, boot_timeout: float = 2.0, heartbeat_period: float = 0.1,
                 heartbeat_timeout: float = DEFAULT_HEARTBEAT_TIMEOUT, enable_timeout: float = 1.0,
                 homing_timeout: float = 60.0, log: can.Listener | None = None, owns_network: bool = False,
                 bus_info: dict | None = None):
        super().__init__(arm)
        self.enabled = False
        self.network = network
        self._owns_network = owns_network
        self._monitor: threading.Thread | None = None
        self._producer: threading.Thread | None = None
        self._producer_stop = threading.Event()
        self._watch: _BusWatch | None = None
        self._wake = threading.Event()
        #: _driven: a frame that changes a drive was sent (enable ran); _started: NMT start was sent.
        self._closing = self._running = self._receive_failed = self._driven = self._started = False
        self.bus_info = dict(bus_info or {})
        asked = self.bus_info.get("receive_own_messages") or getattr(network.bus, "receive_own_messages", False)
        self._traffic = _Traffic(network, log, True if asked else None)
        self.nodes: list[canopen.RemoteNode] = []
        try:
            self.node_ids = check_node_ids(default_node_ids(self.arm.n) if node_ids is None else node_ids, "cia402")
            n = len(self.node_ids)
            if isinstance(master_id, bool) or not isinstance(master_id, int) or master_id in self.node_ids \
                    or not 1 <= master_id <= 127:
                raise ValueError(f"cia402: master id {master_id} must be in 1..127 and not a drive's node id")
            sdo_timeout, pdo_timeout = _seconds(sdo_timeout, "sdo_timeout"), _seconds(pdo_timeout, "pdo_timeout")
            boot_timeout, enable_timeout = _seconds(boot_timeout, "boot_timeout"), _seconds(enable_timeout,
                                                                                          "enable_timeout")
            homing_timeout = _seconds(homing_timeout, "homing_timeout")
            heartbeat_period = _seconds(heartbeat_period, "heartbeat_period")
            heartbeat_timeout = _seconds(heartbeat_timeout, "heartbeat_timeout")
            if not 0.001 <= heartbeat_period < heartbeat_timeout <= 65.535:
                raise ValueError(f"cia402: need 0.001 s ≤ heartbeat_period ({heartbeat_period} s) < heartbeat_timeout "
                                 f"({heartbeat_timeout} s) ≤ 65.535 s")
            if limits is None:
                limits = arm_limits(arm, n, "cia402", "nodes" if n > 1 else "node")
            if limits.lower.shape != (n,):
                raise ValueError(f"cia402: {n} nodes but limits for {limits.lower.shape[0]} joints")
            self._configured_limits = self._limits = limits
            self._cpr_given, self._acc_given = _per_joint(counts_per_radian, n), _per_joint(max_acceleration, n)
            self.master_id = int(master_id)
            self.sdo_timeout, self.pdo_timeout, self.boot_timeout = sdo_timeout, pdo_timeout, boot_timeout
            self.heartbeat_period, self.heartbeat_timeout = heartbeat_period, heartbeat_timeout
            self.enable_timeout, self.homing_timeout = enable_timeout, homing_timeout
            self.units = DriveUnits(self._cpr_given if self._cpr_given is not None else np.ones(n))
            self.max_acceleration = np.full(n, np.inf)
            #: Every fault met (typed errors), oldest first; cleared by `reset()`.
            self.faults: list[RobotError] = []
            self.identities: list[dict] = []
            #: Per node: the optional objects it has ((index, sub-index) of `_OPTIONAL`) and their values.
            self.optional: list[dict] = [{} for _ in range(n)]
            self._modes_supported = np.zeros(n, dtype=np.int64)
            self._consumer_set: dict[int, int] = {}   # j → the 0x1016:1 found, for nodes whose consumer we set
            self._lock = threading.RLock()
            self._cond = threading.Condition()
            self._sw = np.zeros(n, dtype=np.int64)
            self._pos = np.zeros(n, dtype=np.int64)
            self._mode_display = np.zeros(n, dtype=np.int64)
            self._fresh: set[int] = set()
            self._booted: set[int] = set()
            self._hb_time = np.full(n, -np.inf)
            self._hb_state = np.full(n, -1, dtype=np.int64)
            self._hb_lost: set[int] = set()
            self._cw = [0] * n
            self._mode: int | np.ndarray = HM
            self._quick_stop_due = threading.Event()
            self._period: tuple[int, int] | None = None
            self._profile: tuple | None = None
            self._step_end = -math.inf
            self._tpdo_hooked: set[int] = set()
            for j, nid in enumerate(self.node_ids):
                node = self.network.add_node(canopen.RemoteNode(nid, O.load_od(eds, nid)))
                node.sdo.RESPONSE_TIMEOUT = sdo_timeout
                node.sdo.MAX_RETRIES = SDO_ATTEMPTS   # a request unanswered (e.g. across a stall) is sent again
                node.nmt.add_heartbeat_callback(functools.partial(self._on_heartbeat, j))
                node.emcy.add_callback(functools.partial(self._on_emcy, j))
                self.nodes.append(node)
            self._network_send = self.network.send_message
            self.network.send_message = self._send_message   # SDO, NMT: logged and told from a foreign master's
            self._watch = _BusWatch(self)
            if self.network.notifier is not None:
                self.network.notifier.add_listener(self._watch)
            else:
                self.network.listeners.append(self._watch)
            self._monitor = threading.Thread(target=self._watchdog, name="cia402-monitor", daemon=True)
            self._monitor.start()
            with self._lock:
                self._inspect()
            if enable:
                self.enable(reset=False, home=home)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------ Robot API
    @property
    def limits(self) -> JointLimits:
        return self._limits

    def feedback_positions(self) -> np.ndarray:
        """Positions from the last TPDO (at the last SYNC; read by SDO at opening), rad; no bus traffic."""
        self._check_open()
        with self._cond:
            return self.units.to_radians(self._pos.copy())

    def joint_positions(self) -> np.ndarray:
        """Position actual values 0x6064 read by SDO now, rad."""
        self._check_open()
        with self._lock:
            return self.units.to_radians([self._sdo(j, O.POSITION_ACTUAL) for j in range(len(self.nodes))])

    def joint_velocities(self) -> np.ndarray:
        """Velocity actual values 0x606C read by SDO now, rad/s (NodeError for a drive without 0x606C)."""
        self._check_open()
        with self._lock:
            for j in range(len(self.nodes)):
                if (O.VELOCITY_ACTUAL, None) not in self.optional[j]:
                    raise NodeError(self.node_ids[j], (), "has no velocity actual value 0x606C")
            return self.units.to_radians([self._sdo(j, O.VELOCITY_ACTUAL) for j in range(len(self.nodes))])

    def state(self) -> list[JointState]:
        """Per joint (1..n): position, velocity (NaN without 0x606C) and the statusword's flag names, by SDO."""
        self._check_open()
        out = []
        with self._lock:
            for j in range(len(self.nodes)):
                sw, mode = self._sdo(j, O.STATUSWORD), self._sdo(j, O.MODES_DISPLAY)
                pos = self._sdo(j, O.POSITION_ACTUAL)
                vel = self._sdo(j, O.VELOCITY_ACTUAL) if (O.VELOCITY_ACTUAL, None) in self.optional[j] else math.nan
                cpr = self.units.counts_per_radian[j]
                out.append(JointState(j + 1, pos / cpr, vel / cpr, statusword_flags(sw, mode)))
        return out

    def _move_to(self, q: np.ndarray, duration: float) -> float:
        with self._lock:
            self._refuse_if_halted()
            self._ensure_mode(CSP)
            value, index = self._set_period(duration)
            period = value * 10.0 ** index
            self._cycle([_ENABLE] * len(self.nodes), self.units.to_counts(q), CSP)
            self._step_end = time.monotonic() + period
            return period

    def _set_velocities(self, qd: np.ndarray) -> None:
        with self._lock:
            self._refuse_if_halted()
            for j in range(len(self.nodes)):
                if not self._modes_supported[j] >> O.MODE_BITS[PV] & 1 or \
                        (O.TARGET_VELOCITY, None) not in self.optional[j]:
                    raise NodeError(self.node_ids[j], (), "has no profile velocity mode (0x6502 bit 2, 0x60FF): "
                                    "set_velocities is not available")
            counts = self.units.rate_to_counts(qd)
            for j in range(len(self.nodes)):
                self._sdo(j, O.TARGET_VELOCITY, value=int(counts[j]))
            self._set_mode(PV)

    def point_move(self, q, speed: float = 0.5, timeout: float | None = None) -> None:
        """Profile position mode: each joint to q at `speed` × its velocity limit (acceleration
        at its limit); returns when every drive reports target reached, then back to CSP."""
        if isinstance(speed, bool) or not isinstance(speed, (int, float, np.integer, np.floating)) \
                or not 0 < speed <= 1:
            raise ValueError(f"point_move: speed must be in (0, 1], got {speed!r}")
        timeout = check_timeout(timeout, "point_move")
        q = joint_vector(q, self.n_joints, "point_move target", self.joint_names)
        self._refuse_if_halted()
        lim = self.limits
        check_within(q, lim.lower, lim.upper, "position", self.joint_names)
        with self._lock:
            self._refuse_if_halted()
            start = self.feedback_positions()
            velocity = np.maximum(self.units.rate_to_counts(speed * lim.max_velocity), 1)
            acceleration = np.maximum(self.units.rate_to_counts(self.max_acceleration), 1)
            if self._profile != (tuple(velocity), tuple(acceleration)):
                for j in range(len(self.nodes)):
                    self._sdo(j, O.PROFILE_VELOCITY, value=int(velocity[j]))
                    self._sdo(j, O.PROFILE_ACCELERATION, value=int(acceleration[j]))
                    if (O.PROFILE_DECELERATION, None) in self.optional[j]:   # else the acceleration serves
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
        """Sleep until the last CSP step has ended; False if `timeout` s passed first (`check_timeout`)."""
        timeout = check_timeout(timeout, "wait")
        self._check_open()
        left = self._step_end - time.monotonic()
        if timeout is not None and left > timeout:
            time.sleep(timeout)
            return False
        if left > 0:
            time.sleep(left)
        return True

    def keep_alive(self) -> None:
        """Nothing to refresh: the master heartbeat has its own thread (RobotClosed after close)."""
        self._check_open()

    def _halt(self) -> None:
        with self._lock:
            if self._driven:
                self._quick_stop(confirm=True)

    def _reset(self) -> None:
        with self._lock:
            self.faults.clear()
            if self._watch is not None:
                self._watch.reported.clear()
            self._halt_reason = None
            self._start_up(clear=True, home=False)
            self.enabled = True

    def _home(self) -> None:
        with self._lock:
            self._refuse_homing()
            self._set_mode(HM)
            self._run_homing(range(len(self.nodes)))
            self._set_mode(CSP)

    def enable(self, reset: bool = False, home: bool = False) -> None:
        """Make the chain ready after the operator's yes (module doc); idempotent.  A faulted or quick-stopped
        chain (`needs_reset()`) only with `reset=True` (else RobotHalted saying why); `home=True` only if every
        drive has homing mode (else NodeError, before anything is sent)."""
        self._check_open()
        with self._lock:
            why = self.needs_reset()
            if self.enabled and why is None:
                return
            if why is not None and not reset:
                raise RobotHalted(why)
            if home:
                self._refuse_homing()
            self.faults.clear()
            if self._watch is not None:
                self._watch.reported.clear()
            self._halt_reason = None
            self._commanded = None
            self._start_up(clear=reset, home=home)
            self.enabled = True

    def needs_reset(self) -> str | None:
        """Why the chain must be reset before it moves, without changing it: a latched halt, and each drive in
        FAULT (error code 0x603F, the last EMCY heard) or QUICK STOP ACTIVE, by node id; None if none."""
        self._check_open()
        with self._lock:
            reasons = [] if self._halt_reason is None else [self._halt_reason]
            states = self._states_now()
            for j, sw in enumerate(states):
                state = _state_of(sw) if sw is not None else None
                nid = self.node_ids[j]
                if sw is not None and state is None:
                    reasons.append(f"node {nid}: statusword 0x{sw:04X} shows no CiA 402 state")
                elif state in _FAULT_STATES:
                    parts = [f"node {nid}: {state.name}"]
                    code = self._read_error_code(j)
                    if code:
                        parts.append(f"error code {describe_code(code)}")
                    emcy = self.nodes[j].emcy.active[-1] if self.nodes[j].emcy.active else None
                    if emcy is not None:
                        parts.append(f"EMCY {describe_code(emcy.code)}")
                    reasons.append(", ".join(parts))
                elif state is State.QUICK_STOP_ACTIVE:
                    reasons.append(f"node {nid}: QUICK_STOP_ACTIVE (stopped by a quick stop)")
            return "; ".join(dict.fromkeys(reasons)) or None

    def describe(self) -> dict:
        """The base shape (module doc: state ready / halted / fault / disabled, flags the statusword's names
        with the CiA 402 state first), plus `nodes` (identity, NMT state where a heartbeat told it), the
        acceleration limits (°/s²) and the heartbeat times (s)."""
        self._check_open()
        with self._lock:
            d = super().describe()
            states = self._states_now()
            with self._cond:
                modes = self._mode_display.copy()
            for j, joint in enumerate(d["joints"]):
                sw = states[j]
                joint["id"] = self.node_ids[j]
                if sw is None:
                    joint["state"], joint["flags"] = "unknown", []
                    continue
                word = _STATE_WORDS.get(_state_of(sw), "unknown")
                joint["state"] = "halted" if self._halt_reason and word == "ready" else word
                joint["flags"] = list(statusword_flags(int(sw), int(modes[j])))
            nodes = [{**ident, "nmt": _NMT_NAMES.get(int(self._hb_state[j]))} for j, ident in
                     enumerate(self.identities)]
            return {**d, "bus": self.bus_info, "nodes": nodes,
                    "max_acceleration_deg_s2": [round(float(np.degrees(a)), 3) for a in self.max_acceleration],
                    "heartbeat_period_s": self.heartbeat_period, "heartbeat_timeout_s": self.heartbeat_timeout}

    def _states_now(self) -> list[int | None]:
        """Each drive's statusword: from the TPDOs while running, else read by SDO (None if unreadable)."""
        if self._running:
            with self._cond:
                return [int(s) for s in self._sw]
        out = []
        for j in range(len(self.nodes)):
            try:
                out.append(int(self._sdo_raw(j, O.STATUSWORD, None, None)))
            except RobotError as exc:
                logger.warning("node %d: statusword: %s", self.node_ids[j], exc)
                out.append(None)
        return out

    def _read_error_code(self, j: int) -> int | None:
        try:
            return int(self._sdo_raw(j, O.ERROR_CODE, None, None))
        except RobotError:
            return None

    def _refuse_homing(self) -> None:
        for j in range(len(self.nodes)):
            if not self._modes_supported[j] >> O.MODE_BITS[HM] & 1:
                raise NodeError(self.node_ids[j], (), f"supported drive modes 0x{int(self._modes_supported[j]):08X} "
                                "lack homing, which home=True (--home) needs")

    # ------------------------------------------------------------ closing
    def _close(self) -> None:
        """Module doc: quick stop, READY TO SWITCH ON, 0x1016 given back, PRE-OPERATIONAL, heartbeat off, release."""
        self._running = False
        try:
            if self._driven and self.network.bus is not None:
                with self._lock:
                    if self._started:
                        self._stop_drives()
                    self._restore_consumers()
                    if self._started:
                        self._nmt_pre_operational()
        finally:
            self._release()

    def _nmt_pre_operational(self) -> None:
        for node in self.nodes:
            try:
                _sent(lambda node=node: node.nmt.send_command(_NMT_PRE_OPERATIONAL), "NMT enter pre-operational")
            except BusError as exc:
                logger.error("close: %s", exc)

    def _stop_drives(self) -> None:
        """Quick stop until standstill, then disable voltage and shutdown to READY TO SWITCH ON (faulted drives
        are left in FAULT); best effort: a failure is logged, the rest still goes out."""
        n = len(self.nodes)

        def settle(cws, done, timeout, what):
            deadline = time.monotonic() + timeout
            while True:
                with self._cond:
                    held = self._pos.copy()
                try:
                    sw = self._exchange(cws, held, self._mode)
                except RobotError as exc:
                    logger.error("close: %s: %s", what, exc)
                    return
                states = [_state_of(s) for s in sw]
                if all(s in _FAULT_STATES or done(s, int(w)) for s, w in zip(states, sw)):
                    return
                if time.monotonic() > deadline:
                    logger.error("close: %s not reached within %.3g s (states %s)", what, timeout,
                                 ", ".join(f"node {nid} {s.name if s else '?'}" for nid, s in
                                           zip(self.node_ids, states)))
                    return
                time.sleep(_POLL)

        def standing(state, sw):
            return state is not State.OPERATION_ENABLED and (state is not State.QUICK_STOP_ACTIVE
                                                              or bool(sw & SW_TARGET_REACHED))
        settle([_QUICK_STOP] * n, standing, STOP_TIMEOUT, "quick stop standstill")
        settle([_DISABLE_VOLTAGE] * n, lambda s, w: s in (State.SWITCH_ON_DISABLED, State.NOT_READY_TO_SWITCH_ON),
               self.enable_timeout, "disable voltage")
        settle([_SHUTDOWN] * n, lambda s, w: s is State.READY_TO_SWITCH_ON, self.enable_timeout, "shutdown")
        logger.info("close: nodes %s quick-stopped and shut down (READY TO SWITCH ON)",
                    ", ".join(map(str, self.node_ids)))

    def _restore_consumers(self) -> None:
        """Give each heartbeat consumer 0x1016:1 the master set back the value found (0 if it watched us)."""
        for j, found in list(self._consumer_set.items()):
            value = 0 if (found >> 16 & 0x7F) == self.master_id else found
            try:
                self._sdo_raw(j, O.CONSUMER_HEARTBEAT, 1, value)
                del self._consumer_set[j]
            except RobotError as exc:
                logger.error("close: node %d: heartbeat consumer 0x1016:1 not restored: %s", self.node_ids[j], exc)

    def _release(self) -> None:
        """Stop the monitor and the master heartbeat; detach from (or disconnect) the network; close the log."""
        self._closing = True
        if self._monitor is not None:
            self._wake.set()
            self._monitor.join()
            self._monitor = None
        self._stop_heartbeat()
        if getattr(self, "_network_send", None) is not None:
            self.network.send_message = self._network_send
        try:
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
            if self._watch is not None:
                if self.network.notifier is not None:
                    self.network.notifier.remove_listener(self._watch)
                elif self._watch in self.network.listeners:
                    self.network.listeners.remove(self._watch)
        finally:
            self._traffic.close()

    # ------------------------------------------------------------ opening: reads only
    def _inspect(self) -> None:
        """Module doc, opening: identities, modes, units, optional objects, limits, states; SDO uploads only."""
        n = len(self.nodes)
        since = time.monotonic()
        self.identities = [self._identify(j) for j in range(n)]
        for j in range(n):
            for index, sub in _OPTIONAL:
                value = self._optional(j, index, sub)
                if value is not None:
                    self.optional[j][(index, sub)] = value
        self._read_units_and_limits()
        positions = [self._sdo(j, O.POSITION_ACTUAL) for j in range(n)]
        statuswords = [self._sdo(j, O.STATUSWORD) for j in range(n)]
        modes = [self._sdo(j, O.MODES_DISPLAY) for j in range(n)]
        with self._cond:   # never held across bus traffic: the TPDO and heartbeat callbacks take it
            self._pos[:], self._sw[:], self._mode_display[:] = positions, statuswords, modes
        producing = [self.optional[j].get((O.PRODUCER_HEARTBEAT, None), 0) for j in range(n)]
        wait = max(producing) * 1.5e-3 + 0.05 if any(producing) else 0.0
        with self._cond:   # the NMT state, from the heartbeat of each node that produces one
            self._cond.wait_for(lambda: all(not producing[j] or self._hb_time[j] > since for j in range(n)),
                                max(0.0, since + wait - time.monotonic()))

    def _optional(self, j: int, index: int, sub: int | None):
        """An optional object's value, or None when the drive lacks it (not in the EDS, or SDO abort
        0x06020000 / 0x06090011); the first absence of each object is logged."""
        od = self.nodes[j].object_dictionary
        present = index in od and (sub is None or sub in od[index])
        value = None
        if present:
            try:
                value = self._sdo_raw(j, index, sub, None)
            except SdoAbort as exc:
                if exc.abort_code not in _ABSENT:
                    raise self._fail(exc) from None
            except RobotError as exc:
                raise self._fail(exc) from None
        if value is None:
            logger.info("node %d has no 0x%04X%s (optional)", self.node_ids[j], index, "" if sub is None else
                        f":{sub:02X}")
        return value

    def _identify(self, j: int) -> dict:
        nid = self.node_ids[j]
        device_type = self._sdo(j, O.DEVICE_TYPE)
        if device_type & 0xFFFF != O.DRIVE_PROFILE:
            raise self._fail(NodeError(nid, (), f"device type 0x{device_type:08X} is not a CiA 402 drive"))
        modes = self._sdo(j, O.SUPPORTED_DRIVE_MODES)
        self._modes_supported[j] = modes
        missing = [name for name, bit in _REQUIRED_MODES.items() if not modes >> bit & 1]
        if missing:
            raise self._fail(NodeError(nid, (), f"supported drive modes 0x{modes:08X} lack {', '.join(missing)}"))
        ident = {"node": nid, "vendor_id": self._sdo(j, O.IDENTITY, 1)}
        for sub, key in ((2, "product_code"), (3, "revision"), (4, "serial")):   # optional in CiA 301
            value = self._optional(j, O.IDENTITY, sub)
            if value is not None:
                ident[key] = value
        ident["modes"] = f"0x{modes:08X}"
        logger.info("node %d: %s", nid, ", ".join(f"{k} {v}" for k, v in ident.items() if k != "node"))
        return ident

    def _read_units_and_limits(self) -> None:
        """Units from the factor group (or `counts_per_radian`); velocity limit min(model, 0x607F); acceleration
        limit 0x60C5 (min with `max_acceleration`), else `max_acceleration`, else the model's velocity limit
        reached in `FALLBACK_ACCELERATION_TIME` s."""
        n = len(self.nodes)
        if self._cpr_given is None:
            factors = []
            for j in range(n):
                od = self.nodes[j].object_dictionary
                if O.POSITION_ENCODER_RESOLUTION not in od or O.GEAR_RATIO not in od:
                    raise self._fail(NodeError(self.node_ids[j], (), "has no factor group 0x608F/0x6091: give "
                                               "counts_per_radian"))
                group = (self._sdo(j, O.POSITION_ENCODER_RESOLUTION, 1), self._sdo(j, O.POSITION_ENCODER_RESOLUTION, 2),
                         self._sdo(j, O.GEAR_RATIO, 1), self._sdo(j, O.GEAR_RATIO, 2))
                try:
                    factors.append(counts_per_radian(*group))
                except ValueError as exc:
                    raise self._fail(NodeError(self.node_ids[j], (), str(exc))) from None
            self.units = DriveUnits(factors)
        lim = self._configured_limits
        self.units.to_counts(lim.lower), self.units.to_counts(lim.upper)   # INTEGER32 range check
        velocity = lim.max_velocity.copy()
        acceleration = np.full(n, np.nan)
        for j in range(n):
            nid, have = self.node_ids[j], self.optional[j]
            if (O.MAX_PROFILE_VELOCITY, None) in have:
                v = have[(O.MAX_PROFILE_VELOCITY, None)] / self.units.counts_per_radian[j]
                if not v > 0:
                    raise self._fail(NodeError(nid, (), "max profile velocity 0x607F must be positive"))
                velocity[j] = min(velocity[j], v)
            else:
                logger.info("node %d: no 0x607F: the model's velocity limit %.4g rad/s applies", nid, velocity[j])
            if (O.MAX_ACCELERATION, None) in have:
                a = have[(O.MAX_ACCELERATION, None)] / self.units.counts_per_radian[j]
                if not a > 0:
                    raise self._fail(NodeError(nid, (), "max acceleration 0x60C5 must be positive"))
                acceleration[j] = a if self._acc_given is None else min(a, self._acc_given[j])
            else:
                acceleration[j] = (self._acc_given[j] if self._acc_given is not None
                                   else velocity[j] / FALLBACK_ACCELERATION_TIME)
                logger.warning("node %d has no max acceleration 0x60C5: %.4g rad/s² is used (%s)", nid,
                               acceleration[j], "max_acceleration" if self._acc_given is not None else
                               f"the velocity limit reached in {FALLBACK_ACCELERATION_TIME} s")
        if lim.max_acceleration is not None:
            acceleration = np.minimum(acceleration, lim.max_acceleration)
        self._limits = JointLimits(lim.lower, lim.upper, velocity, acceleration)
        self.max_acceleration = acceleration

    # ------------------------------------------------------------ enabling: the writes
    def _start_up(self, clear: bool, home: bool) -> None:
        """Module doc, `enable`: steps 1–5.  `clear`: fault reset / leave QUICK STOP ACTIVE allowed."""
        self._running = False
        self._quick_stop_due.clear()
        n = len(self.nodes)
        self._start_heartbeat()
        with self._cond:
            self._booted.clear()
        self._driven = True
        for node in self.nodes:
            self._send(lambda node=node: node.nmt.send_command(_NMT_RESET_COMM), "NMT reset communication")
        self._wait_nodes(lambda j: j in self._booted, self.boot_timeout,
                         lambda j: CommunicationTimeout(f"node {self.node_ids[j]}: no boot-up message within "
                                                        f"{self.boot_timeout} s after NMT reset communication"))
        self._traffic.learn_echo(ECHO_LEARN_TIME)
        since = time.monotonic()
        for j in range(n):
            self._sdo(j, O.PRODUCER_HEARTBEAT, value=round(self.heartbeat_period * 1000))
        wait = self.heartbeat_timeout + self.heartbeat_period
        self._wait_nodes(lambda j: self._hb_time[j] > since, wait,
                         lambda j: HeartbeatLost(self.node_ids[j], wait, f"node {self.node_ids[j]}: no heartbeat "
                                                 f"within {wait * 1e3:.0f} ms after setting 0x1017"))
        self._hb_lost.clear()
        self._write_limits()
        for j in range(n):
            self._configure_pdos(j)
            if (O.CONSUMER_HEARTBEAT, 1) in self.optional[j]:
                self._consumer_set.setdefault(j, int(self.optional[j][(O.CONSUMER_HEARTBEAT, 1)]))
                self._sdo(j, O.CONSUMER_HEARTBEAT, 1,
                          value=self.master_id << 16 | round(self.heartbeat_timeout * 1000))
            else:
                logger.warning("node %d has no heartbeat consumer 0x1016: it will not stop by itself if this "
                               "master goes away", self.node_ids[j])
        started = time.monotonic()
        self._started = True
        for node in self.nodes:
            self._send(lambda node=node: node.nmt.send_command(_NMT_START), "NMT start")
        self._wait_nodes(lambda j: self._hb_time[j] > started and self._hb_state[j] == _NMT_OPERATIONAL, wait,
                         lambda j: self._not_started(j, started, wait))
        positions = [self._sdo(j, O.POSITION_ACTUAL) for j in range(n)]
        statuswords = [self._sdo(j, O.STATUSWORD) for j in range(n)]
        with self._cond:
            self._pos[:], self._sw[:] = positions, statuswords
        self._cw = [0] * n
        homing = np.array([bool(self._modes_supported[j] >> O.MODE_BITS[HM] & 1) for j in range(n)])
        self._enable(np.where(homing, HM, CSP), clear)
        to_home = [j for j in range(n) if homing[j] and not self._sw[j] & SW_OMS_12]
        if to_home and not home:
            j = to_home[0]
            others = [str(self.node_ids[k]) for k in to_home[1:]]
            raise self._fail(NodeError(self.node_ids[j], statusword_flags(int(self._sw[j]), HM),
                                       "is not referenced (homing attained bit clear in homing mode)"
                                       + (f", nor node(s) {', '.join(others)}" if others else "")
                                       + "; enable with home=True (--home) to home them"))
        if to_home:
            logger.info("homing node(s) %s", ", ".join(str(self.node_ids[j]) for j in to_home))
            self._run_homing(to_home)
        self._set_mode(CSP)
        self._period = None
        self._step_end = -math.inf
        if self.faults:   # met in the background meanwhile (e.g. an EMCY)
            raise self.faults[0]
        self._running = True

    def _write_limits(self) -> None:
        """0x607D from `limits`, rounded inwards, read back, where the drive has it."""
        cpr = self.units.counts_per_radian
        lim = self._configured_limits
        lo, hi = np.ceil(lim.lower * cpr).astype(np.int64), np.floor(lim.upper * cpr).astype(np.int64)
        for j in range(len(self.nodes)):
            if (O.SOFTWARE_POSITION_LIMIT, 1) not in self.optional[j]:
                logger.info("node %d has no software position limits 0x607D: the chain's checks alone keep "
                            "the limits", self.node_ids[j])
                continue
            self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 1, value=int(lo[j]))
            self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 2, value=int(hi[j]))
            back = (self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 1), self._sdo(j, O.SOFTWARE_POSITION_LIMIT, 2))
            if back != (lo[j], hi[j]):
                raise self._fail(NodeError(self.node_ids[j], (), f"software position limits 0x607D read back as "
                                           f"{back}, written ({lo[j]}, {hi[j]})"))

    def _start_heartbeat(self) -> None:
        """The master heartbeat (0x700 + master id, OPERATIONAL) every `heartbeat_period` s in its own thread,
        on a fixed schedule (a late beat is sent at once, the missed ones are skipped)."""
        if self._producer is not None:
            return
        self._producer_stop.clear()
        self._producer = threading.Thread(target=self._produce_heartbeat, name="cia402-heartbeat", daemon=True)
        self._producer.start()

    def _produce_heartbeat(self) -> None:
        msg_id, period = 0x700 + self.master_id, self.heartbeat_period
        due = time.monotonic()
        failed = False
        while not self._producer_stop.wait(max(0.0, due - time.monotonic())):
            try:
                self._transmit(msg_id, bytes([_NMT_OPERATIONAL]))
                failed = False
            except (can.CanError, OSError, RuntimeError) as exc:
                if not failed:
                    self._background_fault(BusError(f"cannot send the master heartbeat: {exc}"))
                failed = True
            now = time.monotonic()
            due = max(due + period, now)

    def _stop_heartbeat(self) -> None:
        if self._producer is not None:
            self._producer_stop.set()
            self._producer.join()
            self._producer = None

    def _not_started(self, j: int, started: float, wait: float) -> RobotError:
        nid = self.node_ids[j]
        if self._hb_time[j] <= started:
            return HeartbeatLost(nid, wait, f"node {nid}: no heartbeat within {wait * 1e3:.0f} ms after NMT start")
        return CommunicationTimeout(f"node {nid}: not OPERATIONAL within {wait * 1e3:.0f} ms after NMT start "
                                    f"(NMT state {self._hb_state[j]})")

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
    def _enable(self, mode, clear: bool) -> None:
        """Drive every node to OPERATION ENABLED in `mode` (one, or one per node); targets are the actual
        positions.  A drive in FAULT is fault-reset, one in QUICK STOP ACTIVE taken out of it, only when
        `clear` (else DriveFault / NodeError)."""
        deadline = time.monotonic() + self.enable_timeout
        sw = self._sw.copy()
        while True:
            states = [_state_of(s) for s in sw]
            for j in (j for j, state in enumerate(states) if state is None):
                raise self._fail(self._drive_fault(j, f"statusword 0x{int(sw[j]):04X} shows no CiA 402 state"))
            if all(s is State.OPERATION_ENABLED for s in states) and np.all(self._mode_display == mode):
                self._mode = mode
                return
            if not clear:
                for j, state in enumerate(states):
                    if state in _FAULT_STATES:
                        raise self._fail(self._drive_fault(j, "in FAULT: not reset without reset=True"))
                    if state is State.QUICK_STOP_ACTIVE:
                        raise self._fail(NodeError(self.node_ids[j], statusword_flags(int(sw[j])),
                                                   "QUICK STOP ACTIVE: not cleared without reset=True"))
            if time.monotonic() > deadline:
                wanted = np.broadcast_to(mode, self._mode_display.shape)
                j = next(j for j, s in enumerate(states) if s is not State.OPERATION_ENABLED or
                         self._mode_display[j] != wanted[j])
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
        if np.all(self._mode == mode) and np.all(self._mode_display == mode):
            return
        if np.all(self._mode == PV):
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
        if np.any(self._mode != mode):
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
    def _exchange(self, cws, targets, mode) -> np.ndarray:
        """RPDO1 to every node, SYNC, every TPDO1 awaited; returns the statuswords.  `mode`: one, or one per
        node.  No side effects on failure (BusError, CommunicationTimeout)."""
        n = len(self.nodes)
        modes = np.broadcast_to(mode, (n,))

        def send():
            for j, node in enumerate(self.nodes):
                m = node.rpdo.map[1]
                m.map[0].raw, m.map[1].raw, m.map[2].raw = int(cws[j]), int(targets[j]), int(modes[j])
                self._transmit(m.cob_id, m.data)
            with self._cond:
                self._fresh.clear()
            self._transmit(self.network.sync.cob_id, b"")

        _sent(send, "send the cycle")
        with self._cond:
            deadline, stalled = time.monotonic() + self.pdo_timeout, False
            while not self._cond.wait_for(lambda: len(self._fresh) == n, max(0.0, deadline - time.monotonic())):
                now = time.monotonic()
                if not stalled and now - deadline > STALL_TOLERANCE:
                    stalled = True   # woke late: the host stalled, the receive thread too; give it the time again
                    deadline = now + self.pdo_timeout
                    continue
                missing = [self.node_ids[j] for j in range(n) if j not in self._fresh]
                raise CommunicationTimeout(f"no TPDO from node(s) {', '.join(map(str, missing))} within "
                                           f"{self.pdo_timeout * 1e3:.0f} ms after SYNC")
            sw = self._sw.copy()
        self._cw = [int(c) for c in cws]
        return sw

    def _cycle(self, cws, targets, mode, raise_on_fault: bool = True) -> np.ndarray:
        try:
            sw = self._exchange(cws, targets, mode)
        except RobotError as exc:
            raise self._fail(exc) from None
        if raise_on_fault:
            for j, s in enumerate(sw):
                state = _state_of(s)
                if state is None:
                    raise self._fail(self._drive_fault(j, f"statusword 0x{int(s):04X} shows no CiA 402 state"))
                if state in _FAULT_STATES:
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
        still = [self.node_ids[j] for j, s in enumerate(sw) if _state_of(s) is State.OPERATION_ENABLED]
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
        """Monitor thread: heartbeat consumer, receive thread, deferred quick stops.  After a stall of the
        host (this thread woke more than a heartbeat period late) the heartbeats are checked again only a
        heartbeat period later, so that the receive thread, stalled too, has delivered the ones it holds."""
        period = min(self.heartbeat_period / 2, 0.02)
        due = time.monotonic() + period
        check_after = -math.inf
        while not self._closing:
            self._wake.wait(max(0.0, due - time.monotonic()))
            self._wake.clear()
            if self._closing:
                return
            now = time.monotonic()
            if now - due > self.heartbeat_period:
                check_after = now + self.heartbeat_period
            due = now + period
            if self._running:
                late = [] if now < check_after else np.flatnonzero(now - self._hb_time > self.heartbeat_timeout)
                for j in late:
                    if j not in self._hb_lost:
                        self._hb_lost.add(j)
                        self._background_fault(HeartbeatLost(self.node_ids[j], self.heartbeat_timeout))
                notifier = self.network.notifier
                if notifier is not None and notifier.exception is not None and not self._receive_failed:
                    self._receive_failed = True
                    self._background_fault(BusError(f"CAN receive thread failed: {notifier.exception}"))
            if self._quick_stop_due.is_set() and self._running:
                with self._lock:  # a reset() that ran while this waited for the lock has cleared the request
                    if self._quick_stop_due.is_set() and self._halt_reason is not None:
                        self._quick_stop_due.clear()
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
        """A frame canopen encoded, sent as `Network.send_message` does (logged, remembered: `_Traffic`) but
        without re-raising a failure of the receive thread (the monitor reports that), so a quick stop still
        goes out."""
        self._traffic.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def _send_message(self, can_id: int, data, remote: bool = False) -> None:
        """`Network.send_message` for canopen's own sends (SDO, NMT) while the chain uses the network."""
        self._traffic.send(can.Message(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data,
                                       is_remote_frame=remote))
        self.network.check()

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
                bus_options: dict | None = None, can_log: str | Path | None = None, arm: ArmModel | None = None,
                **kw) -> Cia402Chain:
    """Connect a canopen `Network` (python-can gets only the interface, channel, bitrate and
    `bus_options` given; its own configuration supplies the rest) and return a `Cia402Chain`
    of `node_ids` (default 2..n+1 for the n joints of `arm=`, joint 1 first) that owns the network.  `can_log`: a .asc,
    .blf or .log file written by python-can's `can.Logger` with every frame sent and received
    (readable with `can.LogReader`).  Other keyword arguments (enable, home, heartbeat_timeout,
    limits, …) go to `Cia402Chain`."""
    if can_log is not None and Path(can_log).suffix.lower() not in LOG_SUFFIXES:
        raise ValueError(f"can_log {str(can_log)!r}: suffix must be one of {', '.join(LOG_SUFFIXES)}")
    for j in node_ids or ():
        if isinstance(j, bool) or not isinstance(j, (int, np.integer)):
            raise ValueError(f"cia402: node ids must be integers in 1..127, got {j!r}")
    O.load_od(eds, 1)   # a bad EDS is refused before the bus is opened
    config = bus_config(interface, channel, bitrate, bus_options)
    network = new_network()
    try:
        network.connect(**config)
    except (can.CanError, OSError) as exc:
        raise BusError(f"cannot open the CAN bus {config or '(python-can configuration)'}: {exc}") from None
    try:
        log = can.Logger(str(can_log)) if can_log is not None else None
    except BaseException:
        network.disconnect()
        raise
    return Cia402Chain(network, node_ids, eds=eds, arm=arm, log=log,
                       owns_network=True, bus_info=config, **kw)   # closes both on failure
