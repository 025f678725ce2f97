"""Re-export of `rigmodel.camera` (the public name this module has always had)."""
from rigmodel.camera import *  # noqa: F401,F403
