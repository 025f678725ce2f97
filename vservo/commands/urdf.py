"""`vservo urdf`: write the PowerCube URDF generated from the DH table (`hal.sim.urdf`).

The file goes to the current folder (powercube.urdf) unless --out names another; the simulator
does not read it (it generates its own), so this is a copy for other tools (RViz, MoveIt, …)."""
from __future__ import annotations

import xml.etree.ElementTree as ET

from vservo.cli import add_json_flag
from vservo.cli_types import HelpFormatter, add_force_flag, output_path

DEFAULT_OUT = "powercube.urdf"


def register(sub):
    p = sub.add_parser("urdf", help="write the PowerCube URDF (DH links, joint limits, flange and camera links)",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--out", type=output_path((".urdf",)), default=DEFAULT_OUT, metavar="F.urdf",
                   help=f"output file (default: {DEFAULT_OUT} in the current folder); its folder must exist, an "
                        "existing file needs --force")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    from hal.sim.urdf import write_urdf  # hal.sim loads pybullet: only when this command runs
    path = write_urdf(args.out)
    links = len(ET.parse(path).getroot().findall("link"))
    args.text = f"wrote {path} ({links} links)"
    return {"path": str(path), "links": links}
