"""pybullet eye-in-hand simulator backend: URDF from the DH table, scene, `SimRobot` ("sim").

The names below are loaded on first use (PEP 562): `hal.sim.urdf` (the URDF writer) loads no
pybullet, so `vservo urdf` neither pays for it nor prints its banner.
"""
from __future__ import annotations

import importlib

#: Public name → the module that defines it.
_LAZY = {"SimCamera": "hal.sim.camera", "open_sim_camera": "hal.sim.camera", "SimRobot": "hal.sim.robot",
         "open_sim": "hal.sim.robot", "DEFAULT_INTRINSICS": "hal.sim.scene", "DEFAULT_TARGET_POSE": "hal.sim.scene",
         "ImageEffects": "hal.sim.scene", "SimScene": "hal.sim.scene", "generate_urdf": "hal.sim.urdf",
         "write_urdf": "hal.sim.urdf"}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'hal.sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
