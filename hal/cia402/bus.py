"""CANopen network settings shared by the CiA 402 driver and emulator.

A frame canopen cannot read (a short SDO answer, a PDO of the wrong length, any garbage) is
logged once per COB-ID as a warning naming it — "ignored a frame that is no valid SDO response
of node 2 (COB-ID 0x582, 1 byte 01): …" — and otherwise ignored, as canopen's own listener does.
"""
from __future__ import annotations

import logging

import canopen
import canopen.network

logger = logging.getLogger(__name__)

#: The master's node id; the drives' default ids follow it (`default_node_ids`).
MASTER_ID = 1


def default_node_ids(n: int) -> list[int]:
    """The node ids of an n-joint arm, joint 1 first: MASTER_ID + 1 .. MASTER_ID + n (2..n+1)."""
    return list(range(MASTER_ID + 1, MASTER_ID + 1 + n))

#: Longest wait of canopen's receive thread (s), so that disconnecting takes no longer.
NOTIFIER_CYCLE = 0.05


def check_node_ids(node_ids, what: str) -> list[int]:
    """`node_ids` as a list of distinct ints in 1..127 (ValueError naming `what` otherwise)."""
    ids = [int(n) for n in node_ids]
    if not ids or len(set(ids)) != len(ids) or not all(1 <= n <= 127 for n in ids):
        raise ValueError(f"{what}: node ids must be distinct and in 1..127, got {ids}")
    return ids


def bus_config(interface: str | None, channel, bitrate: int | None, bus_options: dict | None) -> dict:
    """The `can.Bus` keyword arguments given (python-can's configuration supplies the rest)."""
    config = {k: v for k, v in (("interface", interface), ("channel", channel), ("bitrate", bitrate))
              if v is not None}
    config.update(bus_options or {})
    return config


def frame_name(cob_id: int) -> str:
    """What the CANopen predefined connection set makes of an 11-bit COB-ID (CiA 301: function code
    cob_id >> 7, node id cob_id & 0x7F), e.g. 0x582 → "SDO response of node 2"."""
    function, node = cob_id & 0x780, cob_id & 0x7F
    if cob_id == 0x000:
        return "NMT command"
    if cob_id == 0x080:
        return "SYNC"
    names = {0x080: "EMCY", 0x100: "TIME", 0x580: "SDO response", 0x600: "SDO request", 0x700: "heartbeat"}
    names.update({0x180 + 0x100 * k: f"TPDO{k + 1}" for k in range(4)})
    names.update({0x200 + 0x100 * k: f"RPDO{k + 1}" for k in range(4)})
    return f"{names[function]} of node {node}" if function in names and node else f"frame 0x{cob_id:03X}"


class _Listener(canopen.network.MessageListener):
    """canopen's listener, which logs what a callback raised as bare text ("unpack_from requires a
    buffer…"); this one names the frame (`frame_name`, its bytes) once per COB-ID, then stays quiet."""

    def __init__(self, network: canopen.Network):
        super().__init__(network)
        self._reported: set[int] = set()

    def on_message_received(self, msg) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        try:
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)
        except Exception as exc:  # noqa: BLE001 — a frame must not stop the network's receive thread
            if msg.arbitration_id not in self._reported:
                self._reported.add(msg.arbitration_id)
                data = bytes(msg.data)
                logger.warning("ignored a frame that is no valid %s (COB-ID 0x%03X, %d byte%s %s): %s",
                               frame_name(msg.arbitration_id), msg.arbitration_id, len(data),
                               "" if len(data) == 1 else "s", data.hex(" ") or "-", exc)


def new_network(bus=None) -> canopen.Network:
    """A canopen `Network` (on `bus` if given) whose receive thread stops within `NOTIFIER_CYCLE`
    and whose listener names a frame it cannot read (module doc)."""
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = NOTIFIER_CYCLE
    network.listeners = [_Listener(network) if isinstance(listener, canopen.network.MessageListener) else listener
                         for listener in network.listeners]
    return network
