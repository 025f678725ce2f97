"""A frame canopen cannot read is named (what it is by COB-ID, its bytes) once, not logged as bare
struct text ("unpack_from requires a buffer…"), and the network keeps receiving."""
import logging
import struct
import threading
import uuid

import can

from hal.cia402.bus import frame_name, new_network


def test_cob_ids_are_named_by_the_predefined_connection_set():
    assert [frame_name(c) for c in (0x000, 0x080, 0x082, 0x182, 0x4FF, 0x202, 0x582, 0x602, 0x702, 0x7E5)] == [
        "NMT command", "SYNC", "EMCY of node 2", "TPDO1 of node 2", "TPDO4 of node 127", "RPDO1 of node 2",
        "SDO response of node 2", "SDO request of node 2", "heartbeat of node 2", "frame 0x7E5"]


class _Seen(logging.Handler):
    def __init__(self):
        super().__init__()
        self.records, self.event = [], threading.Event()

    def emit(self, record):
        self.records.append(record.getMessage())
        self.event.set()


def test_a_frame_canopen_cannot_read_is_named_once_and_the_network_goes_on():
    channel = f"frames-{uuid.uuid4().hex[:8]}"
    network = new_network()
    network.connect(interface="virtual", channel=channel)
    seen, good = _Seen(), threading.Event()
    logging.getLogger("hal.cia402.bus").addHandler(seen)
    try:
        network.subscribe(0x082, lambda cob, data, ts: struct.unpack_from("<HBI", data))  # as canopen's EMCY does
        network.subscribe(0x702, lambda cob, data, ts: good.set())
        with can.Bus(interface="virtual", channel=channel) as other:
            for _ in range(3):
                other.send(can.Message(arbitration_id=0x082, data=b"\x01", is_extended_id=False))
            other.send(can.Message(arbitration_id=0x702, data=b"\x05", is_extended_id=False))
            assert good.wait(10) and seen.event.wait(10)
    finally:
        logging.getLogger("hal.cia402.bus").removeHandler(seen)
        network.disconnect()
    assert len(seen.records) == 1, seen.records
    assert seen.records[0].startswith("ignored a frame that is no valid EMCY of node 2 (COB-ID 0x082, 1 byte 01): ")
