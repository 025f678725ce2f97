"""Where the project's shipped data lives: the package `vservo.data` (critics, URDF, sequences).

Found with `importlib.resources`, so an editable and a regular install both have it; run
from a source checkout over a regular install (the checkout's `vservo` first on the path,
whose `vservo.data` is the top-level data/ folder), it is that folder.
"""
from importlib.resources import files
from pathlib import Path

try:
    DATA_DIR = Path(str(files("vservo.data")))
except ModuleNotFoundError:
    DATA_DIR = Path(__file__).resolve().parent.parent / "data"
CRITIC_DIR = DATA_DIR / "critic"
URDF_DIR = DATA_DIR / "urdf"
IMAGES_DIR = DATA_DIR / "images"
URDF_FILE = URDF_DIR / "powercube.urdf"
