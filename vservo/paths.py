"""Where the project's shipped data lives: the package `vservo.data` (critics, URDF, sequences).

Found with `importlib.resources`, so an editable and a regular install both have it.
"""
from importlib.resources import files
from pathlib import Path

DATA_DIR = Path(str(files("vservo.data")))
CRITIC_DIR = DATA_DIR / "critic"
URDF_DIR = DATA_DIR / "urdf"
IMAGES_DIR = DATA_DIR / "images"
CIA402_DIR = DATA_DIR / "cia402"
URDF_FILE = URDF_DIR / "powercube.urdf"
