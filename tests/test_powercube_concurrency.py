"""PowerCubeChain shared by threads (its lock serialises the exchanges) and on a bus that hands the driver
its own frames back late (an echo read seconds after it was sent is still known as ours)."""
import collections
import threading
import time
import types

import can
import numpy as np
import pytest
from test_powercube_driver import Rig

from hal.powercube import link as link_module
from hal.powercube import protocol as P
from hal.powercube.link import BusConflict
from hal.powercube.protocol import Mode


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_two_threads_moving_and_reading_one_chain(rig):
    chain = rig.chain()
    errors, start = [], threading.Barrier(2)

    def work(offset):
        try:
            start.wait()
            for k in range(40):
                chain.move_to(np.full(7, 0.01 + 0.01 * ((k + offset) % 2)), 0.05)
                chain.joint_positions()
                chain.step_start()
        except Exception as exc:  # noqa: BLE001 — every failure of a thread is the test's
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and chain.halted is None
    assert chain.wait(10.0)


class EchoingBus:
    """The driver's bus handing every frame sent back to its sender, as udp_multicast does; `hold()` keeps
    the echoes back (a loop that does not read the bus for a while), `release()` delivers them."""

    def __init__(self, bus: can.BusABC):
        self.bus, self.echoes, self.held, self.holding = bus, collections.deque(), [], False

    def send(self, msg, timeout=None):
        self.bus.send(msg, timeout)
        echo = can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_extended_id=False)
        (self.held if self.holding else self.echoes).append(echo)

    def recv(self, timeout=None):
        if self.echoes:
            return self.echoes.popleft()
        return self.bus.recv(timeout)

    def hold(self):
        self.holding = True

    def release(self):
        self.holding = False
        self.echoes.extend(self.held)
        self.held.clear()

    def shutdown(self):
        self.bus.shutdown()


def test_an_echo_read_late_is_not_another_master(rig, monkeypatch):
    bus = EchoingBus(rig.bus)
    chain = rig.chain(bus=bus)
    assert chain._link.echoes is True                          # learnt from the first answers
    bus.hold()
    for k in range(60):                                        # 60 cycles of 7 steps: 420 frames unechoed
        chain.move_to(np.full(7, 0.01 + 0.001 * (k % 2)), 0.05)
    later = types.SimpleNamespace(monotonic=lambda: time.monotonic() + 3.0)
    monkeypatch.setattr(link_module, "time", later)            # … read 3 s after they were sent
    bus.release()
    chain.keep_alive()                                         # drains 420 echoes: all ours
    assert chain.halted is None
    chain.move_to(np.full(7, 0.012), 0.05)
    foreign = P.set_motion(3, Mode.FSTEP_ACK, 0.5, 100)        # a frame this driver never sent is still caught
    rig.listener.send(can.Message(arbitration_id=foreign.id, data=foreign.data, is_extended_id=False))
    with pytest.raises(BusConflict, match="another master"):   # the virtual bus delivers it at once
        chain.keep_alive()
    assert chain.halted is not None


def test_the_echo_window_is_bounded_in_frames(rig):
    bus = EchoingBus(rig.bus)
    chain = rig.chain(bus=bus)
    chain._link.echo_frames = 16
    bus.hold()
    for k in range(4):                                         # 28 frames: the first 12 leave the window
        chain.move_to(np.full(7, 0.01 + 0.001 * (k % 2)), 0.05)
    bus.release()
    with pytest.raises(BusConflict):
        chain.keep_alive()
