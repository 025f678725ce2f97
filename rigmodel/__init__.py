"""The model of the rig, shared by the algorithms (`vservo`) and the hardware layer (`hal`).

Below both packages, importing neither: the arm's kinematics and joint limits
(`rigmodel.kinematics`), camera intrinsics, frames and the `Camera` interface
(`rigmodel.camera`), rigid-body transforms and twists (`rigmodel.frames`).
"""
