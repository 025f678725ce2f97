"""A chain of emulated CiA 402 drives on one canopen `Network`, served in threads.

    with EmulatedCia402Chain({"interface": "virtual", "channel": "test"}, [2, 3, 4]) as emu:
        ...                      # a driver on its own bus of the same channel talks to them
        emu.positions()          # true joint angles now (e.g. for a simulated camera)

Each node is an `EmulatedDrive` (a `canopen.LocalNode` with the object dictionary of an
EDS file, the built-in one by default).  canopen's notifier thread serves SDO, NMT, RPDOs
and the SYNC handler; a tick thread (`tick` s) runs what happens with time alone.  On
start every node sends its boot-up message and enters PRE-OPERATIONAL.

Fault injection, per node: `stop_heartbeat` / `restore_heartbeat` (its heartbeat
producer stops, everything else goes on), `inject_following_error` (the axis stalls, so
commanded motion leaves a following error → fault 0x8611), `inject_emcy(code)` (a drive
fault with that error code, announced by EMCY), `inject_sdo_abort` (the next SDO
request(s) are aborted).

`arm=` (a `rigmodel.ArmModel`): one drive per joint of the model (default ids 2..n+1; another count
is refused), each drive's software position limits 0x607D, max profile velocity 0x607F and (where the
model states one) max acceleration 0x60C5 set to that joint's limits (`hal.cia402.od.with_limits`),
starting at the model's home.  Without it the drives have the EDS's own limits.

`minimal=True` builds every drive with only the mandatory objects plus profile position and
CSP (`hal.cia402.od.minimal_od`: no homing, no profile velocity, no heartbeat consumer, no
0x607D / 0x607F / 0x60C5 …), as a standard drive without options is.
"""
from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING

import can
import numpy as np

from hal.base import arm_limits, default_arm
from hal.cia402.bus import bus_config, check_node_ids, default_node_ids, new_network
from hal.cia402.emulated_drive import EmulatedDrive
from hal.cia402.od import load_od, minimal_od, with_limits

if TYPE_CHECKING:
    from rigmodel.arm import ArmModel
from hal.cia402.statemachine import State

logger = logging.getLogger(__name__)

_SYNC, _NMT, _HEARTBEAT = 0x80, 0x000, 0x700


class EmulatedCia402Chain:
    """Drives `node_ids` (joint order) on `bus`: a dict of `can.Bus` keyword arguments
    (opened on `start()`, closed on `stop()`) or an open `can.BusABC` (left open).

    `arm` (module doc; default ids 2..n+1 of the PowerCube's model without it), `initial_positions`
    (rad, per joint, default `arm.home`, or 0 without `arm`), `referenced` (False: the drives count
    from their power-up position until homed), `eds` (default the built-in EDS; one path
    for every node), `minimal` (drives with the mandatory objects only, module doc)."""

    def __init__(self, bus, node_ids=None, *, arm: ArmModel | None = None, eds=None, initial_positions=None,
                 referenced: bool = True, tick: float = 0.01, minimal: bool = False):
        ids = check_node_ids(default_node_ids((arm or default_arm()).n) if node_ids is None else node_ids, "emulator")
        limits = None if arm is None else arm_limits(arm, len(ids), "emulator", "nodes")
        if initial_positions is None:
            initial_positions = np.zeros(len(ids)) if arm is None else arm.home
        q0 = np.asarray(initial_positions, float)
        if q0.shape != (len(ids),):
            raise ValueError(f"emulator: initial_positions needs {len(ids)} values, got shape {q0.shape}")
        if not tick > 0:
            raise ValueError(f"emulator: tick must be > 0 s, got {tick}")
        self._config = dict(bus) if isinstance(bus, Mapping) else None
        self.network = new_network(None if self._config is not None else bus)
        self._lock = threading.RLock()
        self._tick = float(tick)
        def od(j, nid):
            od = minimal_od(load_od(eds, nid)) if minimal else load_od(eds, nid)
            if limits is None:
                return od
            acc = None if limits.max_acceleration is None else limits.max_acceleration[j]
            return with_limits(od, limits.lower[j], limits.upper[j], limits.max_velocity[j], acc)
        self.drives = {nid: EmulatedDrive(nid, od(j, nid), q, referenced=referenced, lock=self._lock,
                                          watch_heartbeat=self._watch_heartbeat)
                       for j, (nid, q) in enumerate(zip(ids, q0))}
        for drive in self.drives.values():
            self.network.add_node(drive.node)
        self.network.subscribe(_SYNC, self._on_sync)
        self.network.subscribe(_NMT, self._on_nmt)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.syncs = 0

    # ------------------------------------------------------------ lifecycle
    def start(self) -> EmulatedCia402Chain:
        if self._thread is not None:
            return self
        if self._config is not None:
            self.network.connect(**self._config)
        else:
            self.network.connect()
        with self._lock:
            for drive in self.drives.values():
                drive.power_on()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="cia402-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the tick thread, heartbeats and PDOs; close the bus if it was opened here."""
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join()
        self._thread = None
        for drive in self.drives.values():
            drive.node.nmt.stop_heartbeat()
        if self._config is not None:
            self.network.disconnect()
        else:
            self.network.notifier.stop()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
        return False

    @property
    def node_ids(self) -> list[int]:
        return list(self.drives)

    def positions(self) -> np.ndarray:
        """True joint angles now (rad), in joint order."""
        with self._lock:
            now = time.monotonic()
            return np.array([d.true_position(now) for d in self.drives.values()])

    def states(self) -> dict[int, State]:
        """CiA 402 state of every node now."""
        with self._lock:
            now = time.monotonic()
            for d in self.drives.values():
                d.update(now)
            return {nid: d.state for nid, d in self.drives.items()}

    def summary(self) -> dict[int, dict]:
        """Each node's CiA 402 state name and reported position (degrees) now, e.g. for a final report."""
        with self._lock:
            now = time.monotonic()
            out = {}
            for nid, d in self.drives.items():
                d.update(now)
                counts = d.motion.at(now)[0]
                out[nid] = {"state": d.state.name, "position_deg": round(float(np.degrees(counts / d.counts_per_radian)), 3)}
            return out

    def drive(self, node: int) -> EmulatedDrive:
        try:
            return self.drives[node]
        except KeyError:
            raise ValueError(f"emulator: no node {node} (have {self.node_ids})") from None

    # ------------------------------------------------------------ fault injection
    def stop_heartbeat(self, node: int) -> None:
        with self._lock:
            self.drive(node).silence_heartbeat(True)

    def restore_heartbeat(self, node: int) -> None:
        with self._lock:
            self.drive(node).silence_heartbeat(False)

    def inject_following_error(self, node: int) -> None:
        """The axis of `node` stalls; commanded motion then builds a following error (fault 0x8611)."""
        with self._lock:
            self.drive(node).stall(time.monotonic())

    def inject_emcy(self, node: int, code: int = 0x2310) -> None:
        """`node` faults with error `code` (default 0x2310 continuous over-current) and sends the EMCY."""
        self.drive(node).fault(int(code))

    def inject_sdo_abort(self, node: int, index: int | None = None, code: int = 0x06060000, count: int = 1) -> None:
        """The next `count` SDO requests to `node` (for `index`, or any) are aborted with `code`
        (default 0x06060000, access failed due to a hardware error)."""
        if count < 1:
            raise ValueError(f"emulator: count must be ≥ 1, got {count}")
        with self._lock:
            self.drive(node).abort_sdo(index, code, count)

    # ------------------------------------------------------------ bus handlers
    def _on_sync(self, can_id, data, timestamp) -> None:
        with self._lock:
            now = time.monotonic()
            self.syncs += 1
            for drive in self.drives.values():
                drive.on_sync(now)

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) < 2:
            return
        command, node = data[0], data[1]
        with self._lock:
            now = time.monotonic()
            for nid, drive in self.drives.items():
                if node in (0, nid):
                    drive.nmt_command(command, now)

    def _watch_heartbeat(self, producer: int) -> None:
        self.network.subscribe(_HEARTBEAT + producer, self._on_heartbeat)

    def _on_heartbeat(self, can_id, data, timestamp) -> None:
        with self._lock:
            now = time.monotonic()
            for drive in self.drives.values():
                drive.heartbeat_received(can_id - _HEARTBEAT, now)

    def _run(self) -> None:
        while not self._stop.wait(self._tick):
            with self._lock:
                now = time.monotonic()
                for drive in self.drives.values():
                    drive.update(now)


def start_emulated_chain(interface: str | None, channel, node_ids=None, initial_positions=None, *,
                         bitrate: int | None = None, bus_options: dict | None = None,
                         **kwargs) -> EmulatedCia402Chain:
    """Started `EmulatedCia402Chain` on `can.Bus(interface=…, channel=…, bitrate=…, **bus_options)`
    (only what is given is passed; python-can's configuration supplies the rest).  Default node
    ids 2..n+1.  `kwargs` go to `EmulatedCia402Chain` (arm, eds, referenced, tick, minimal)."""
    config = bus_config(interface, channel, bitrate, bus_options)
    chain = EmulatedCia402Chain(config, node_ids, initial_positions=initial_positions, **kwargs)
    try:
        return chain.start()
    except can.CanError as exc:
        raise OSError(f"emulator: cannot open the CAN bus {config}: {exc}") from None
