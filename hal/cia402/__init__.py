"""CiA 402 backend: drives with the CANopen device profile for drives, on the `canopen` library.

`Cia402Chain(network, node_ids, …)` is the `hal.Robot`; `open_cia402(…)` (the registry
factory of backend "cia402") connects the network and builds it; `EmulatedCia402Chain`
serves emulated drives for runs without hardware.  Node ids default to 2..n+1 for an arm of n
joints (`default_node_ids`).
"""
from hal.cia402.bus import default_node_ids
from hal.cia402.driver import Cia402Chain, open_cia402
from hal.cia402.emulator import EmulatedCia402Chain, start_emulated_chain
from hal.cia402.errors import DriveFault, HeartbeatLost, NodeError, SdoAbort, SecondMaster

__all__ = ["Cia402Chain", "DriveFault", "EmulatedCia402Chain", "HeartbeatLost", "NodeError",
           "SdoAbort", "SecondMaster", "default_node_ids", "open_cia402", "start_emulated_chain"]

