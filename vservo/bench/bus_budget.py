"""Bench section "bus_budget": CAN frames and wire time per control period, CiA 402 vs PowerCube.

Both drivers stream `move_to(q, T)` once per control period T to their emulated 7-joint
chain on a python-can virtual channel, while a third bus on the channel hears every frame
(after one warm-up step, which for CiA 402 writes 0x60C2 by SDO once).  Counted per period:

- CiA 402 (`hal.cia402`): SYNC, RPDO1 (controlword, target, mode) and TPDO1 (statusword,
  position, mode display) per node, plus the heartbeats of the drives and the master
  (counted over the run, so per period = heard per second · T);
- PowerCube (`hal.powercube`): one FSTEP_ACK request and one extended acknowledgement per
  module.

Wire time at 1 Mbit/s from the data lengths heard, with `vservo.bench.can_cycle.frame_bits`
(a standard data frame of n bytes has 47 + 8n bits, worst-case stuffing adds
⌊(34 + 8n − 1)/4⌋); the bus load is that time over T.
"""
from __future__ import annotations

import os
import time

import can
import numpy as np

from hal.base import default_arm
from hal.cia402 import EmulatedCia402Chain, default_node_ids, open_cia402
from hal.powercube import EmulatedChain, PowerCubeChain
from hal.powercube.protocol import ACK_BASE, PUT_BASE
from vservo.bench.can_cycle import frame_bits

N_JOINTS, BITRATE, PERIOD = default_arm().n, 1_000_000, 0.1  # the paper's arm: 7 joints
STEP = 1e-3   # rad per period, far inside every limit


def _cia402_kind(can_id: int) -> str:
    if can_id == 0x80:
        return "SYNC"
    return {0x180: "TPDO", 0x200: "RPDO", 0x700: "heartbeat", 0x580: "SDO", 0x600: "SDO",
            0x080: "EMCY"}.get(can_id & 0x780, "other")


def _powercube_kind(can_id: int) -> str:
    if PUT_BASE < can_id <= PUT_BASE + 31:
        return "request"
    return "answer" if ACK_BASE < can_id <= ACK_BASE + 31 else "other"


def _stream(robot, listener: can.BusABC, periods: int, period: float) -> tuple[list[can.Message], float]:
    """Warm-up step, then `periods` steps paced at `period`; the frames heard and the time taken."""
    q = robot.feedback_positions() + STEP
    robot.move_to(q, period)
    time.sleep(period)
    while listener.recv(0) is not None:
        pass
    t0 = time.monotonic()
    for k in range(periods):
        time.sleep(max(0.0, t0 + k * period - time.monotonic()))
        q = q + STEP
        robot.move_to(q, period)
    time.sleep(max(0.0, t0 + periods * period - time.monotonic()))
    elapsed = time.monotonic() - t0
    heard = []
    while (msg := listener.recv(0)) is not None:
        heard.append(msg)
    return heard, elapsed


def _per_period(frames: list[can.Message], classify, periods: dict[str, float], period: float) -> dict:
    """{kind: frames per period} and the wire time of one period's frames (bits, ms, load).

    `periods[kind]` is how many control periods the frames of that kind were counted over."""
    lengths: dict[str, list[int]] = {}
    for msg in frames:
        lengths.setdefault(classify(msg.arbitration_id), []).append(len(msg.data))
    per, nominal, worst = {}, 0.0, 0.0
    for kind, lens in sorted(lengths.items()):
        share = periods.get(kind, periods["*"])
        per[kind] = len(lens) / share
        bits = np.array([frame_bits(n) for n in lens], float).sum(axis=0) / share
        nominal, worst = nominal + bits[0], worst + bits[1]
    return {"frames_per_period": per, "frames": sum(per.values()), "bits": nominal, "bits_worst_stuffing": worst,
            "ms": nominal / BITRATE * 1e3, "ms_worst_stuffing": worst / BITRATE * 1e3,
            "load_pct": 100 * nominal / BITRATE / period, "load_pct_worst_stuffing": 100 * worst / BITRATE / period}


def measure_cia402(periods: int, period: float = PERIOD) -> dict:
    channel = f"bench-bus-budget-cia402-{os.getpid()}"
    with EmulatedCia402Chain({"interface": "virtual", "channel": channel}, tuple(default_node_ids(N_JOINTS))):
        robot = open_cia402("virtual", channel, node_ids=tuple(default_node_ids(N_JOINTS)))
        listener = can.Bus(interface="virtual", channel=channel)
        try:
            frames, elapsed = _stream(robot, listener, periods, period)
        finally:
            listener.shutdown()
            robot.close()
    # cycle frames: counted over `periods` cycles; heartbeats: over `elapsed` s, i.e. elapsed/period periods
    shares = {"*": periods, "heartbeat": elapsed / period}
    cycle = [m for m in frames if _cia402_kind(m.arbitration_id) != "heartbeat"]
    return {"cycle": _per_period(cycle, _cia402_kind, shares, period),
            "with_heartbeats": _per_period(frames, _cia402_kind, shares, period)}


def measure_powercube(periods: int, period: float = PERIOD) -> dict:
    channel = f"bench-bus-budget-powercube-{os.getpid()}"
    with EmulatedChain({"interface": "virtual", "channel": channel}, range(1, N_JOINTS + 1)):
        bus = can.Bus(interface="virtual", channel=channel)
        listener = can.Bus(interface="virtual", channel=channel)
        try:
            robot = PowerCubeChain(bus, range(1, N_JOINTS + 1), timeout=0.2, retries=2)
            try:
                frames, _ = _stream(robot, listener, periods, period)
            finally:
                robot.close()
        finally:
            listener.shutdown()
            bus.shutdown()
    return {"cycle": _per_period(frames, _powercube_kind, {"*": periods}, period)}


def budget(periods: int = 20, period: float = PERIOD) -> dict:
    """Both protocols' frames and wire time per control period `period` (s), measured over `periods` periods."""
    return {"joints": N_JOINTS, "bitrate": BITRATE, "period_s": period, "periods": periods,
            "cia402": measure_cia402(periods, period), "powercube": measure_powercube(periods, period)}


def run(quick: bool):
    result = budget(periods=5 if quick else 20)
    lines = [f"bus budget per control period of {result['period_s'] * 1e3:.0f} ms, {N_JOINTS} joints, "
             f"{BITRATE / 1e6:.0f} Mbit/s (frames heard on the bus)"]
    for name, part in (("cia402", "cycle"), ("powercube", "cycle"), ("cia402", "with_heartbeats")):
        r = result[name][part]
        kinds = ", ".join(f"{n:.1f} {k}" for k, n in r["frames_per_period"].items())
        label = f"{name} {part.replace('_', ' ')}"
        lines.append(f"  {label:<27} {r['frames']:5.1f} frames ({kinds}): {r['ms']:.3f} ms "
                     f"({r['bits']:.0f} bits) to {r['ms_worst_stuffing']:.3f} ms worst-case stuffing, "
                     f"bus load {r['load_pct']:.2f}–{r['load_pct_worst_stuffing']:.2f} %")
    return result, "\n".join(lines)
