"""Command-line options of a rig: the robot backend, its CAN bus and ids, and their checks.

The options name python-can's settings as python-can's own tools do: `--interface/--channel/--bitrate`
go to `can.Bus` only when given, so python-can's configuration (config file, `CAN_*`
environment variables) applies otherwise; `--bus-option KEY=VALUE` passes any other
`can.Bus` keyword.  Parsing and checking only: opening the rig is `vservo.commands.rig`.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from hal import backend_names
from rigmodel.kinematics import HOME

LOG_SUFFIXES = (".asc", ".blf", ".log")
ARM_JOINTS = len(HOME)  # the PowerCube model's 7

#: Backends on a CAN bus, their id option, the ids they take by default on the virtual bus,
#: and the in-process emulator started for `--interface virtual`.
BUS_BACKENDS = {
    "powercube": {"ids": "module_ids", "flag": "--modules", "virtual_ids": list(range(1, 8)),
                  "emulator": "hal.powercube.emulator:start_emulated_chain"},
    "cia402": {"ids": "node_ids", "flag": "--nodes", "virtual_ids": list(range(2, 9)),
               "emulator": "hal.cia402.emulator:start_emulated_chain"},
}


def id_list(text: str) -> list[int]:
    """"3,4,5" or "3-9" → [3, 4, 5] / [3, …, 9]: bus ids in joint order."""
    try:
        if "-" in text and "," not in text:
            lo, hi = (int(v) for v in text.split("-"))
            ids = list(range(lo, hi + 1))
        else:
            ids = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ids like 3,4,5 or 3-9, got {text!r}") from None
    if not ids or len(set(ids)) != len(ids) or not all(1 <= i <= 127 for i in ids):
        raise argparse.ArgumentTypeError(f"ids must be distinct, in 1..127, got {text!r}")
    return ids


def bus_option(text: str) -> tuple[str, object]:
    """KEY=VALUE for can.Bus; VALUE is read as an int, a float, true/false, or kept as text."""
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (a can.Bus keyword), got {text!r}")
    for convert in (int, float):
        with contextlib.suppress(ValueError):
            return key, convert(value)
    return key, {"true": True, "false": False}.get(value.lower(), value)


def speed_fraction(text: str) -> float:
    value = float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def add_robot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=backend_names(), default="sim", help="robot backend (default sim)")
    g = p.add_argument_group("CAN bus (powercube, cia402)")
    g.add_argument("--interface", help="python-can interface (virtual: an emulated chain in this process; "
                   "default: python-can's configuration)")
    g.add_argument("--channel", help="python-can channel (default: python-can's configuration)")
    g.add_argument("--bitrate", type=int, help="bit/s (default: python-can's configuration)")
    g.add_argument("--bus-option", type=bus_option, action="append", default=[], metavar="KEY=VALUE",
                   help="another can.Bus keyword (repeatable)")
    g.add_argument("--modules", type=id_list, help="powercube: module ids in joint order (default: discover)")
    g.add_argument("--nodes", type=id_list, help="cia402: node ids in joint order (default 2-8)")
    g.add_argument("--home", action="store_true", help="home modules that are not referenced")
    g.add_argument("--can-log", metavar="F.asc|F.blf|F.log", help="record the bus traffic with python-can's logger")
    g.add_argument("--yes", action="store_true", help="do not ask before moving a real arm")
    g.add_argument("--reset", action="store_true",
                   help="with --yes: clear a halted or faulted chain (without --yes the prompt asks)")
    p.add_argument("--max-speed", type=speed_fraction, default=1.0, metavar="F",
                   help="scale the joint velocity limits by F in (0, 1] (default 1)")
    s = p.add_argument_group("simulator")
    s.add_argument("--kinematic", action="store_true", help="sim: set joint angles exactly (no dynamics)")
    s.add_argument("--gui", action="store_true", help="show the pybullet GUI (needs a display; default headless)")


def check_robot_arguments(args) -> None:
    """Refuse options that would do nothing with the chosen backend."""
    bus = BUS_BACKENDS.get(args.backend)
    if bus is None:
        given = [f for f, v in (("--interface", args.interface), ("--channel", args.channel),
                                ("--bitrate", args.bitrate), ("--bus-option", args.bus_option),
                                ("--modules", args.modules), ("--nodes", args.nodes), ("--can-log", args.can_log),
                                ("--home", args.home), ("--reset", args.reset)) if v]
        if given:
            raise ValueError(f"{', '.join(given)}: only for a CAN backend ({', '.join(BUS_BACKENDS)}), "
                             f"not --backend {args.backend}")
    else:
        other = [f for b, f in (("powercube", "--modules"), ("cia402", "--nodes"))
                 if b != args.backend and getattr(args, f[2:])]
        if other:
            raise ValueError(f"{other[0]} is not an option of --backend {args.backend}; use {bus['flag']}")
        ids = _ids(args)
        if ids is not None and len(ids) != ARM_JOINTS:
            raise ValueError(f"{bus['flag']} {','.join(map(str, ids))}: {len(ids)} ids, the arm model has "
                             f"{ARM_JOINTS} joints (one id per joint, in joint order)")
        if args.can_log is not None and args.backend != "powercube":
            raise ValueError(f"--can-log: the bus log is recorded by the PowerCube driver only, not --backend {args.backend}")
        if args.can_log is not None and Path(args.can_log).suffix.lower() not in LOG_SUFFIXES:
            raise ValueError(f"--can-log {args.can_log}: use a {', '.join(LOG_SUFFIXES)} file")
        if args.can_log is not None and not Path(args.can_log).parent.is_dir():
            raise ValueError(f"--can-log {args.can_log}: folder {Path(args.can_log).parent} does not exist")
        if args.bitrate is not None and not 10_000 <= args.bitrate <= 8_000_000:
            raise ValueError(f"--bitrate {args.bitrate}: must be 10000..8000000 bit/s")
    if args.backend != "sim" and (args.kinematic or args.gui):
        raise ValueError("--kinematic and --gui are options of --backend sim")
    if args.gui and not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        raise ValueError("--gui needs a display (DISPLAY is not set); run headless without it")


def _ids(args) -> list[int] | None:
    return getattr(args, BUS_BACKENDS[args.backend]["flag"][2:])
