"""Where the project's shipped data lives (critic, URDF, recorded sequences)."""
from pathlib import Path

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
CRITIC_DIR = DATA_DIR / "critic"
URDF_DIR = DATA_DIR / "urdf"
IMAGES_DIR = DATA_DIR / "images"
URDF_FILE = URDF_DIR / "powercube.urdf"
