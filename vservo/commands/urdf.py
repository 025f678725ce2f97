"""`vservo urdf`: write the PowerCube URDF generated from the DH table (`hal.sim.urdf`)."""
from __future__ import annotations

import xml.etree.ElementTree as ET

from vservo.cli import add_json_flag
from vservo.cli_types import HelpFormatter, add_force_flag, output_path
from vservo.paths import URDF_FILE as DEFAULT_URDF_PATH


def register(sub):
    p = sub.add_parser("urdf", help="write the PowerCube URDF (DH links, joint limits, flange and camera links)",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--out", type=output_path((".urdf",)), default=DEFAULT_URDF_PATH, metavar="F.urdf",
                   help="output file; its folder must exist, an existing file needs --force")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    from hal.sim.urdf import write_urdf  # hal.sim loads pybullet: only when this command runs
    path = write_urdf(args.out)
    links = len(ET.parse(path).getroot().findall("link"))
    args.text = f"wrote {path} ({links} links)"
    return {"path": str(path), "links": links}
