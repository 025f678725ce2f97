"""pybullet eye-in-hand simulator backend: URDF from the DH table, scene, `SimRobot` ("sim")."""
from hal.sim.camera import SimCamera, open_sim_camera
from hal.sim.robot import SimRobot, open_sim
from hal.sim.scene import DEFAULT_INTRINSICS, DEFAULT_TARGET_POSE, ImageEffects, SimScene
from hal.sim.urdf import generate_urdf, write_urdf

__all__ = ["DEFAULT_INTRINSICS", "DEFAULT_TARGET_POSE", "ImageEffects", "SimCamera", "SimRobot", "SimScene", "open_sim_camera",
           "generate_urdf", "open_sim", "write_urdf"]
