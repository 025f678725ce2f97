"""pybullet eye-in-hand simulator backend: any arm model (its URDF, or the PowerCube's generated from its DH
table), scene, `SimRobot` ("sim").

The names below are loaded on first use (PEP 562): `hal.sim.urdf` (the URDF writer) loads no
pybullet, so `vservo urdf` neither pays for it nor prints its banner.
"""
from __future__ import annotations

from hal._lazy import lazy_names

#: Public name → the module that defines it.
_LAZY = {"SimCamera": "hal.sim.camera", "open_sim_camera": "hal.sim.camera", "SimRobot": "hal.sim.robot",
         "open_sim": "hal.sim.robot", "DEFAULT_INTRINSICS": "hal.sim.scene", "DEFAULT_TARGET_POSE": "hal.sim.scene",
         "ImageEffects": "hal.sim.scene", "SimScene": "hal.sim.scene", "generate_urdf": "hal.sim.urdf",
         "write_urdf": "hal.sim.urdf"}

__all__ = sorted(_LAZY)
__getattr__, __dir__ = lazy_names(__name__, _LAZY)
