"""`vservo urdf`: write the arm's URDF, or describe the chain of a URDF (`--describe`).

Without --describe it writes the arm of --robot to --out (default NAME.urdf in the current folder): the
PowerCube's generated from its DH table (`hal.sim.urdf`: DH links, joint limits, flange and camera links),
a shipped URDF arm's as pybullet_data installs it (its mesh paths as they are, relative to that file's
folder, which the result names).  The simulator does not read the written file (it generates or loads its
own), so this is a copy for other tools (RViz, MoveIt, …).  A URDF file given as --robot is already one:
--describe it.

With --describe it writes nothing and describes the model `rigmodel.load_arm` makes of the chain
(--base-link → --tip-link): per joint its name, unit axis, limits (rad, rad/s, rad/s²; null where none
is published) and home angle; the links, the joints of the positioning task, the file read.
"""
from __future__ import annotations

from vservo.cli import add_json_flag
from vservo.cli_types import HelpFormatter, add_force_flag, add_robot_arguments, output_path


def register(sub):
    p = sub.add_parser("urdf", help="write the arm's URDF (the PowerCube's from its DH table) or describe a URDF's chain",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    add_robot_arguments(p)
    p.add_argument("--describe", action="store_true",
                   help="describe the chain (joints, axes, limits, home, links) instead of writing a file")
    p.add_argument("--out", type=output_path((".urdf",)), metavar="F.urdf",
                   help="output file (default: powercube.urdf in the current folder, NAME.urdf for --robot NAME); its "
                        "folder must exist, an existing file needs --force")
    add_force_flag(p)
    add_json_flag(p)
    p.set_defaults(func=run)


def describe(arm) -> dict:
    """The chain of `arm` (a `rigmodel.arm.ArmModel`) as plain values: links, file, joints (name, axis, limits,
    home), the joints of the positioning task (0-based) and the camera mount T_tip_camera."""
    lim = arm.limits
    acceleration = lim.max_acceleration

    def joint(i: int) -> dict:
        return {"name": arm.joint_names[i], "axis": arm.axes[i], "lower": lim.lower[i], "upper": lim.upper[i],
                "max_velocity": lim.max_velocity[i],
                "max_acceleration": None if acceleration is None else acceleration[i], "home": arm.home[i]}
    return {"robot": arm.name, "joints": arm.n, "base_link": arm.base_link, "tip_link": arm.tip_link,
            "urdf": None if arm.urdf_path is None else str(arm.urdf_path),
            "chain": [joint(i) for i in range(arm.n)], "position_joints": list(arm.position_joints),
            "hand_eye": arm.hand_eye}


def _describe_text(d: dict) -> str:
    lines = [f"{d['robot']}: {d['joints']} revolute joints, {d['base_link']} → {d['tip_link']}"
             + (f" ({d['urdf']})" if d["urdf"] else " (DH table)")]
    for j in d["chain"]:
        axis = ", ".join(f"{v:+.3f}" for v in j["axis"])
        acc = "—" if j["max_acceleration"] is None else f"{j['max_acceleration']:.4g}"
        lines.append(f"  {j['name']:<18} axis ({axis})  [{j['lower']:+.4f}, {j['upper']:+.4f}] rad  "
                     f"{j['max_velocity']:.4g} rad/s  {acc} rad/s²  home {j['home']:+.4f}")
    lines.append(f"  positioning task on joints {', '.join(str(i + 1) for i in d['position_joints'])}")
    return "\n".join(lines)


def _write(arm, path):
    """Write `arm`'s URDF to `path`: a DH model's generated (the PowerCube's), a URDF arm's copied; (source, links)."""
    import shutil
    import xml.etree.ElementTree as ET

    if arm.urdf_path is None:
        from hal.sim.urdf import write_urdf  # hal.sim loads pybullet: only when this command runs
        source = None
        write_urdf(path, arm)
    else:
        source = arm.urdf_path
        shutil.copyfile(source, path)
    return source, len(ET.parse(path).getroot().findall("link"))


def _default_out(arm, force: bool):
    """NAME.urdf in the current folder, checked as --out is (`output_path`; an existing file only with --force)."""
    path = output_path((".urdf",))(f"{arm.name}.urdf")
    if path.exists() and not force:
        raise ValueError(f"--out {path}: the file exists (--force overwrites it)")
    return path


def run(args):
    from rigmodel import SHIPPED_ARMS
    from vservo.commands.arm_option import load_robot

    arm = load_robot(args)
    if args.describe:
        if args.out is not None:
            raise ValueError("--out is for writing the URDF; --describe writes nothing")
        result = describe(arm)
        args.text = _describe_text(result)
        return result
    if args.robot not in SHIPPED_ARMS:
        raise ValueError(f"--robot {args.robot}: a URDF file already; --describe describes its chain")
    if (args.base_link, args.tip_link) != (None, None):
        raise ValueError("--base-link and --tip-link choose the chain --describe describes; the written URDF is the "
                         "whole arm")
    path = args.out or _default_out(arm, args.force)
    source, links = _write(arm, path)
    args.text = f"wrote {path} ({links} links" + (f", a copy of {source}: its meshes are relative to that folder)"
                                                  if source else ")")
    return {"robot": arm.name, "path": str(path), "links": links, "source": None if source is None else str(source)}
