"""`vservo urdf`: write the PowerCube URDF generated from the DH table (`hal.sim.urdf`)."""
from __future__ import annotations

import xml.etree.ElementTree as ET

from hal.sim.urdf import DEFAULT_URDF_PATH, write_urdf
from vservo.cli import add_json_flag


def register(sub):
    p = sub.add_parser("urdf", help="write the PowerCube URDF (DH links, joint limits, flange and camera links)")
    p.add_argument("--out", default=str(DEFAULT_URDF_PATH), help=f"output file (default {DEFAULT_URDF_PATH})")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    path = write_urdf(args.out)
    links = len(ET.parse(path).getroot().findall("link"))
    args.text = f"wrote {path} ({links} links)"
    return {"path": str(path), "links": links}
