"""Bench section "can_cycle": one 7-module FSTEP_ACK cycle through the driver vs a bare python-can loop.

Both contenders talk to the same emulator on the same virtual channel in the same run:
- driver: `PowerCubeChain.move_to(q, 20 ms)` (limit checks, drain of the receive queue,
  encode, send all, collect answers paired with their requests, decode, state check, under
  the chain's lock); target: at most `TARGET_RATIO` × the bare loop;
- bare: struct-packed FSTEP_ACK frames sent with `bus.send`, the 7 answers read with
  `bus.recv` and unpacked with struct.

Wire time of the cycle at 1 Mbit/s, from the frames one driver cycle actually put on the
bus: a standard (11-bit) data frame of n bytes has 47 + 8n bits (SOF, identifier, RTR,
IDE, r0, DLC, data, CRC, delimiters, ACK, EOF, intermission); bit stuffing applies to the
34 + 8n bits from SOF to the CRC end and adds at most ⌊(34 + 8n − 1)/4⌋ bits.
"""
from __future__ import annotations

import itertools
import struct
import uuid

import can
import numpy as np

from hal.powercube import EmulatedChain, PowerCubeChain
from hal.powercube.protocol import ACK_BASE, PUT_BASE, Mode
from vservo.bench.timing import compare, format_table

N_MODULES, STEP_MS, BITRATE = 7, 20, 1_000_000
#: The driver's cycle may cost at most this many times the bare loop's (its checks are its overhead).
TARGET_RATIO = 1.3
_FSTEP = struct.Struct("<BBfH")
_EXT_ACK = struct.Struct("<BBfBB")


def frame_bits(n_bytes: int) -> tuple[int, int]:
    """(bits without stuffing, bits with worst-case stuffing) of a standard data frame with n data bytes."""
    nominal = 47 + 8 * n_bytes
    return nominal, nominal + (34 + 8 * n_bytes - 1) // 4


def _wire_time(data_lengths: list[int]) -> dict:
    bits = np.array([frame_bits(n) for n in data_lengths])
    nominal, worst = bits.sum(axis=0)
    return {"frames": len(data_lengths), "bits": int(nominal), "bits_worst_stuffing": int(worst),
            "ms": nominal / BITRATE * 1e3, "ms_worst_stuffing": worst / BITRATE * 1e3}


def _bare_cycle(bus: can.BusABC, targets) -> callable:
    ids = range(1, N_MODULES + 1)

    def cycle():
        q = next(targets)
        for m, v in zip(ids, q):
            bus.send(can.Message(arbitration_id=PUT_BASE + m, data=_FSTEP.pack(0x0B, Mode.FSTEP_ACK, v, STEP_MS),
                                 is_extended_id=False))
        got = 0
        while got < N_MODULES:
            msg = bus.recv(1.0)
            if msg is None:
                raise RuntimeError("bare loop: emulator did not answer")
            if ACK_BASE < msg.arbitration_id <= ACK_BASE + N_MODULES:
                _EXT_ACK.unpack(msg.data)
                got += 1
    return cycle


def run(quick: bool):
    channel = f"bench-can-cycle-{uuid.uuid4().hex[:8]}"
    rounds, number = (5, 20) if quick else (25, 60)
    with EmulatedChain({"interface": "virtual", "channel": channel}, range(1, N_MODULES + 1)):
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            chain = PowerCubeChain(bus, range(1, N_MODULES + 1), timeout=0.2, retries=2)
            q = [np.full(N_MODULES, 0.010), np.full(N_MODULES, 0.011)]
            driver_targets, bare_targets = itertools.cycle(q), itertools.cycle([list(v) for v in q])
            chain.move_to(next(driver_targets), STEP_MS / 1000)  # the first step reads where the arm stands
            listener = can.Bus(interface="virtual", channel=channel)
            chain.move_to(next(driver_targets), STEP_MS / 1000)
            lengths = []
            while (msg := listener.recv(0.5)) is not None and len(lengths) < 2 * N_MODULES:
                lengths.append(len(msg.data))
            listener.shutdown()
            rows = compare({"driver": lambda: chain.move_to(next(driver_targets), STEP_MS / 1000),
                            "bare python-can": _bare_cycle(bus, bare_targets)},
                           reference="bare python-can", rounds=rounds, number=number)
            chain.close()
        finally:
            bus.shutdown()
    wire = _wire_time(lengths)
    result = {"cycle_us": {k: v["median_us"] for k, v in rows.items()}, "ratio": rows["driver"]["ratio"],
              "target_ratio": TARGET_RATIO, "wire_1mbit": wire}
    text = "\n".join([
        format_table(f"CAN cycle: FSTEP_ACK to {N_MODULES} modules + answers, virtual bus, emulator", rows,
                     "bare python-can"),
        f"  driver / bare = {result['ratio']:.2f} (target ≤ {TARGET_RATIO})",
        f"  wire time at 1 Mbit/s of that cycle ({wire['frames']} frames, {sum(lengths)} data bytes): "
        f"{wire['ms']:.2f} ms ({wire['bits']} bits) to {wire['ms_worst_stuffing']:.2f} ms "
        f"({wire['bits_worst_stuffing']} bits, worst-case stuffing)",
    ])
    return result, text
