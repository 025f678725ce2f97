"""PowerCube discovery on a loaded host: a chain that comes up after the first rounds of asking is still
found (discovery asks again while no module has answered), without a fixed wait anywhere."""
import threading
import uuid

import can
import numpy as np
from test_powercube_driver import TIMEOUT

from hal.powercube import EmulatedChain, PowerCubeChain
from hal.powercube import protocol as P
from rigmodel.kinematics import JointLimits


def test_a_chain_that_comes_up_late_is_discovered():
    channel = f"disc-late-{uuid.uuid4().hex}"
    bus, listener = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    found = []
    search = threading.Thread(target=lambda: found.append(PowerCubeChain.discover(bus, timeout=TIMEOUT)))
    try:
        search.start()
        asked = 0
        while asked < 2 * 31:                    # both first rounds (every id, then the silent ones) went out
            msg = listener.recv(60.0)
            assert msg is not None, "discovery asked nothing"
            asked += P.GET_BASE < msg.arbitration_id < P.PUT_BASE
        limits = JointLimits(np.full(3, -1.0), np.full(3, 1.0), np.full(3, 1.0))
        with EmulatedChain({"interface": "virtual", "channel": channel}, [4, 5, 6], limits=limits):
            search.join()
    finally:
        search.join()
        bus.shutdown()
        listener.shutdown()
    assert found == [[4, 5, 6]]


def test_discovery_of_nothing_ends_after_its_patience():
    channel = f"disc-none-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as bus:
        assert PowerCubeChain.discover(bus, timeout=TIMEOUT, patience=0.0) == []
