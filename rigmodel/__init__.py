"""The model of the rig, shared by the algorithms (`vservo`) and the hardware layer (`hal`).

Below both packages, importing neither: the arm's kinematics and joint limits
(`rigmodel.kinematics`; any serial revolute arm as `rigmodel.arm.ArmModel`, the shipped ones by name
with `rigmodel.load_arm`), camera intrinsics, frames and the `Camera` interface
(`rigmodel.camera`), rigid-body transforms and twists (`rigmodel.frames`).
"""

#: The shipped arms' names (`rigmodel.robots.SHIPPED`, stated here so that a parser can name them without loading
#: a model) and the default arm everywhere: the paper's.
SHIPPED_ARMS = ("powercube", "panda", "iiwa14", "xarm6")
DEFAULT_ARM = "powercube"


def __getattr__(name: str):
    """`rigmodel.load_arm` and `rigmodel.ArmModel`, imported on first use (not with every rigmodel module)."""
    if name == "load_arm":
        from rigmodel.robots import load_arm
        return load_arm
    if name == "ArmModel":
        from rigmodel.arm import ArmModel
        return ArmModel
    raise AttributeError(f"module 'rigmodel' has no attribute {name!r}")
