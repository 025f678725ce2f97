"""PowerCube backend: protocol codec, driver over python-can, and a module emulator.

`PowerCubeChain(bus, module_ids, …)` is the `hal.Robot`; `open_powercube(…)` (the
registry factory of backend "powercube") opens the bus and builds it;
`EmulatedChain` answers the protocol for runs without hardware.
"""
from hal.powercube.driver import PowerCubeChain, open_powercube
from hal.powercube.emulator import EmulatedChain

__all__ = ["PowerCubeChain", "open_powercube", "EmulatedChain"]
