"""PowerCube backend: protocol codec, driver over python-can, and a module emulator.

`PowerCubeChain(bus, module_ids, …)` is the `hal.Robot`; `open_powercube(…)` (the
registry factory of backend "powercube") opens the bus through python-can's configuration
and builds it; `EmulatedChain` / `start_emulated_chain` answer the protocol for runs
without hardware.  `BusConflict` is the error of another master on the bus.
"""
from hal.powercube.driver import PowerCubeChain, open_powercube
from hal.powercube.emulator import EmulatedChain, start_emulated_chain
from hal.powercube.link import BusConflict

__all__ = ["BusConflict", "EmulatedChain", "PowerCubeChain", "open_powercube", "start_emulated_chain"]
