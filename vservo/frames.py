"""Re-export of `rigmodel.frames` (the public name this module has always had)."""
from rigmodel.frames import *  # noqa: F401,F403
