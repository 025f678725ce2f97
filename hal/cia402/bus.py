"""CANopen network settings shared by the CiA 402 driver and emulator."""
from __future__ import annotations

import canopen

#: Node ids of a 7-joint arm, joint 1 first; node 1 is the master's.
DEFAULT_NODE_IDS = (2, 3, 4, 5, 6, 7, 8)
MASTER_ID = 1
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


def new_network(bus=None) -> canopen.Network:
    """A canopen `Network` (on `bus` if given) whose receive thread stops within `NOTIFIER_CYCLE`."""
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = NOTIFIER_CYCLE
    return network
