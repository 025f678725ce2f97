"""The emulated CiA 402 drive through a plain canopen master (SDO, NMT, PDO, EMCY) on a virtual bus."""
import itertools
import struct
import threading
import time

import canopen
import pytest
from canopen.sdo import SdoAbortedError
from fakes import until

from hal.cia402 import od as O
from hal.cia402.bus import new_network
from hal.cia402.emulator import EmulatedCia402Chain
from hal.cia402.statemachine import State, decode_state

_channels = itertools.count()


class Master:
    """An emulated chain and a canopen network with RemoteNodes for it, on a fresh virtual channel."""

    def __init__(self, node_ids=(2, 3), **emu_kw):
        self.channel = f"cia402-emu-test-{next(_channels)}"
        self.emu = EmulatedCia402Chain({"interface": "virtual", "channel": self.channel}, node_ids, **emu_kw).start()
        self.network = new_network()
        self.network.connect(interface="virtual", channel=self.channel)
        self.nodes = {}
        for nid in node_ids:
            node = self.network.add_node(canopen.RemoteNode(nid, O.load_od(None, nid)))
            node.sdo.RESPONSE_TIMEOUT = 0.5
            self.nodes[nid] = node

    def sw(self, nid: int) -> int:
        return self.nodes[nid].sdo[O.STATUSWORD].raw

    def cw(self, nid: int, word: int) -> int:
        """Write the controlword by SDO and return the statusword."""
        self.nodes[nid].sdo[O.CONTROLWORD].raw = word
        return self.sw(nid)

    def close(self):
        self.network.disconnect()
        self.emu.stop()


@pytest.fixture
def master():
    m = Master()
    yield m
    m.close()


def _enable(m: Master, nid: int) -> None:
    """Shutdown, switch on, enable operation (transitions 2, 3, 4) by SDO."""
    for word in (0x06, 0x07, 0x0F):
        m.cw(nid, word)
    assert decode_state(m.sw(nid)) is State.OPERATION_ENABLED


def test_identity_device_type_and_boot_state(master):
    node = master.nodes[3]
    assert node.sdo[O.DEVICE_TYPE].raw == 0x00020192
    assert [node.sdo[O.IDENTITY][i].raw for i in (2, 3, 4)] == [0x402, 0x00010000, 0x1003]
    assert decode_state(master.sw(3)) is State.SWITCH_ON_DISABLED
    assert node.sdo[O.SUPPORTED_DRIVE_MODES].raw & 0xA5 == 0xA5


def test_statusword_bits_of_operation_enabled_in_csp(master):
    node = master.nodes[2]
    node.sdo[O.MODES_OF_OPERATION].raw = 8
    _enable(master, 2)
    sw = master.sw(2)
    assert sw & 0x6F == 0x27 and sw & (1 << 4) and sw & (1 << 9) and sw & (1 << 12)   # voltage, remote, follows
    assert node.sdo[O.MODES_DISPLAY].raw == 8


def test_quick_stop_option_2_ends_in_switch_on_disabled(master):
    master.nodes[2].sdo[O.QUICK_STOP_OPTION].raw = 2
    _enable(master, 2)
    master.cw(2, 0x02)
    until(lambda: decode_state(master.sw(2)) is State.SWITCH_ON_DISABLED, "transition 12 after the stop")


def test_unsupported_mode_is_refused(master):
    with pytest.raises(SdoAbortedError) as info:
        master.nodes[2].sdo[O.MODES_OF_OPERATION].raw = 7      # interpolated position: not in 0x6502
    assert info.value.code == 0x06090030


def test_mapping_rules(master):
    node = master.nodes[2]
    with pytest.raises(SdoAbortedError) as info:                # RPDO1 valid: its mapping is locked
        node.sdo[O.RPDO_MAP][1].raw = O.mapping_entry(O.CONTROLWORD, 0, 16)
    assert info.value.code == 0x08000022
    node.sdo[O.RPDO_COMM][1].raw = 0x202 | O.PDO_INVALID
    node.sdo[O.RPDO_MAP][0].raw = 0
    node.sdo[O.RPDO_MAP][1].raw = O.mapping_entry(O.STATUSWORD, 0, 16)    # read-only object
    with pytest.raises(SdoAbortedError) as info:
        node.sdo[O.RPDO_MAP][0].raw = 1
    assert info.value.code == 0x06040041
    node.sdo[O.RPDO_MAP][1].raw = O.mapping_entry(O.CONTROLWORD, 0, 8)    # wrong length
    with pytest.raises(SdoAbortedError) as info:
        node.sdo[O.RPDO_MAP][0].raw = 1
    assert info.value.code == 0x06040041
    for k, index in enumerate((O.TARGET_POSITION, O.TARGET_VELOCITY, O.CONTROLWORD), start=1):
        node.sdo[O.RPDO_MAP][k].raw = O.mapping_entry(index, 0, 32 if index != O.CONTROLWORD else 16)
    with pytest.raises(SdoAbortedError) as info:                # 32 + 32 + 16 > 64 bits
        node.sdo[O.RPDO_MAP][0].raw = 3
    assert info.value.code == 0x06040042
    node.sdo[O.RPDO_MAP][0].raw = 2


def test_nmt_reset_communication_boots_and_restores_communication_objects(master):
    node = master.nodes[3]
    node.sdo[O.PRODUCER_HEARTBEAT].raw = 20
    node.sdo[O.PROFILE_VELOCITY].raw = 1234
    booted = threading.Event()
    node.nmt.add_heartbeat_callback(lambda state: state == 0 and booted.set())
    node.nmt.send_command(0x82)
    assert booted.wait(2.0)
    assert node.sdo[O.PRODUCER_HEARTBEAT].raw == 0          # communication object: default again
    assert node.sdo[O.PROFILE_VELOCITY].raw == 1234         # application object: kept


def test_heartbeat_producer_and_its_loss(master):
    node = master.nodes[2]
    node.sdo[O.PRODUCER_HEARTBEAT].raw = 10
    assert node.nmt.wait_for_heartbeat(1.0) == "PRE-OPERATIONAL"
    master.emu.stop_heartbeat(2)
    time.sleep(0.05)                                         # a beat in flight may still arrive
    with pytest.raises(canopen.nmt.NmtError):
        node.nmt.wait_for_heartbeat(0.1)
    master.emu.restore_heartbeat(2)
    assert node.nmt.wait_for_heartbeat(1.0) == "PRE-OPERATIONAL"


def test_emcy_on_injected_fault_and_error_reset(master):
    node = master.nodes[2]
    _enable(master, 2)
    master.emu.inject_emcy(2, 0x4310)
    emcy = node.emcy.wait(0x4310, timeout=2.0)
    assert emcy is not None and emcy.register == 0b1001     # generic + temperature
    until(lambda: decode_state(master.sw(2)) is State.FAULT, "fault")
    assert node.sdo[O.ERROR_CODE].raw == 0x4310 and node.sdo[O.ERROR_REGISTER].raw == 0b1001
    master.cw(2, 0x80)
    until(lambda: node.emcy.log[-1].code == 0x0000, "EMCY error reset")
    assert decode_state(master.sw(2)) is State.SWITCH_ON_DISABLED and node.sdo[O.ERROR_CODE].raw == 0


def test_injected_sdo_abort(master):
    master.emu.inject_sdo_abort(3, index=O.POSITION_ACTUAL, code=0x08000020, count=1)
    assert master.nodes[3].sdo[O.STATUSWORD].raw               # other objects unaffected
    with pytest.raises(SdoAbortedError) as info:
        _ = master.nodes[3].sdo[O.POSITION_ACTUAL].raw
    assert info.value.code == 0x08000020
    assert master.nodes[3].sdo[O.POSITION_ACTUAL].raw == 0     # only once


def test_synchronous_rpdo_acts_at_sync_then_tpdo_reports():
    m = Master(node_ids=(5,))
    try:
        node = m.nodes[5]
        for pdo, entries, cob in ((node.rpdo, [(O.CONTROLWORD, 16), (O.TARGET_POSITION, 32)], 0x205),
                                  (node.tpdo, [(O.STATUSWORD, 16), (O.POSITION_ACTUAL, 32)], 0x185)):
            pdo.read()
            pdo.map[1].clear()
            for index, bits in entries:
                pdo.map[1].add_variable(index, 0, bits)
            pdo.map[1].cob_id, pdo.map[1].trans_type, pdo.map[1].enabled = cob, 1, True
            pdo.map[1].save()
        node.sdo[O.MODES_OF_OPERATION].raw = 8
        for word in (0x06, 0x07, 0x0F):
            node.sdo[O.CONTROLWORD].raw = word
        node.nmt.state = "OPERATIONAL"
        until(lambda: node.nmt.state == "OPERATIONAL", "OPERATIONAL", 1.0)
        time.sleep(0.02)
        rpdo, tpdo = node.rpdo.map[1], node.tpdo.map[1]
        heard = threading.Event()
        tpdo.add_callback(lambda _: heard.set())
        rpdo.map[0].raw, rpdo.map[1].raw = 0x0F, 1000
        rpdo.transmit()
        time.sleep(0.02)
        assert not m.emu.drive(5).segments                      # nothing acts before the SYNC
        m.network.sync.transmit()
        assert heard.wait(1.0)
        sw, pos = struct.unpack("<Hi", bytes(tpdo.data))
        assert decode_state(sw) is State.OPERATION_ENABLED and pos == 0
        (t0, start, target, period, v), = m.emu.drive(5).segments
        assert (start, target, period) == (0.0, 1000.0, pytest.approx(0.1)) and v == pytest.approx(10_000.0)
        time.sleep(0.15)
        heard.clear()
        m.network.sync.transmit()
        assert heard.wait(1.0)
        assert struct.unpack("<Hi", bytes(tpdo.data))[1] == 1000
    finally:
        m.close()
