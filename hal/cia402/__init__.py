"""CiA 402 backend: drives with the CANopen device profile for drives, on the `canopen` library.

`Cia402Chain(network, node_ids, …)` is the `hal.Robot`; `open_cia402(…)` (the registry
factory of backend "cia402") connects the network and builds it; `EmulatedCia402Chain`
serves emulated drives for runs without hardware.
"""
from hal.cia402.bus import DEFAULT_NODE_IDS
from hal.cia402.driver import Cia402Chain, open_cia402
from hal.cia402.emulator import EmulatedCia402Chain, start_emulated_chain
from hal.cia402.errors import DriveFault, HeartbeatLost, NodeError, SdoAbort, SecondMaster

__all__ = ["DEFAULT_NODE_IDS", "Cia402Chain", "DriveFault", "EmulatedCia402Chain", "HeartbeatLost", "NodeError",
           "SdoAbort", "SecondMaster", "open_cia402", "start_emulated_chain"]
