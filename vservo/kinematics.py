"""Re-export of `rigmodel.kinematics` (the public name this module has always had)."""
from rigmodel.kinematics import *  # noqa: F401,F403
