"""Command-line options of a rig: the robot backend, its CAN bus and ids, and their checks.

The options name python-can's settings as python-can's own tools (`can.logger`, `can.viewer`) do:
`-i/--interface`, `-c/--channel`, `-b/--bitrate` go to `can.Bus` only when given, so python-can's
configuration (config file, `CAN_*` environment variables) applies otherwise; any other `can.Bus`
keyword is `--bus-option KEY=VALUE` (repeatable) or, as python-can spells it, `--bus-kwargs
KEY=VALUE [KEY=VALUE …]`.  A keyword python-can's interfaces take with a known type is checked by
meaning (`BUS_OPTION_TYPES`: booleans are true/false/1/0/yes/no, counts and rates integers ≥ 0,
a port at most 65535, times numbers ≥ 0); any other is converted as python-can's tools convert it (`can.util.cast_from_string`:
an integer, a decimal, True/False, else the text).  Parsing and checking only: opening the rig
is `vservo.commands.rig`.
"""
from __future__ import annotations

import argparse
import math
import os
import re
import sys
from pathlib import Path

from hal.registry import backend_names
from vservo.commands.arm_option import load_robot

LOG_SUFFIXES = (".asc", ".blf", ".log")
#: The CiA 402 driver's default heartbeat consumer time, s, stated here so that `--help` does not load the
#: driver (tests/test_rig_options.py checks it against its source).
CIA402_HEARTBEAT_TIMEOUT = 2.0

#: Backends on a CAN bus, their id option, the first of the ids they take by default on the virtual bus
#: (one per joint of the arm from there: `virtual_ids`), and the in-process emulator started for
#: `--interface virtual`.
BUS_BACKENDS = {
    "powercube": {"ids": "module_ids", "flag": "--modules", "first_id": 1,
                  "emulator": "hal.powercube.emulator:start_emulated_chain"},
    "cia402": {"ids": "node_ids", "flag": "--nodes", "first_id": 2,
               "emulator": "hal.cia402.emulator:start_emulated_chain"},
}


def virtual_ids(backend: str, n: int) -> list[int]:
    """The ids of an n-joint chain of `backend` by default: first_id .. first_id + n − 1."""
    first = BUS_BACKENDS[backend]["first_id"]
    return list(range(first, first + n))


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


#: can.Bus keywords of python-can's interfaces whose type is known: name → "bool" | "int" | "float".
BUS_OPTION_TYPES: dict[str, str] = {
    **dict.fromkeys(("receive_own_messages", "fd", "local_loopback", "ignore_rx_error_frames", "preserve_timestamps",
                     "listen_only", "rtscts", "can_termination", "single_handle", "accept_virtual", "auto_reset"),
                    "bool"),
    **dict.fromkeys(("port", "bitrate", "data_bitrate", "hop_limit", "serial", "rx_queue_size", "tx_fifo_size",
                     "rx_fifo_size", "tty_baudrate", "baudrate", "unique_hardware_id", "device_id", "app_channel",
                     "hw_channel", "hw_index", "f_clock", "brp", "tseg1", "tseg2", "sjw", "nof_samples"), "int"),
    **dict.fromkeys(("poll_interval", "sleep_after_open", "timeout", "sample_point", "data_sample_point"), "float"),
}
#: The largest value of the integer keywords that have one (a UDP port, an IP hop limit).
BUS_OPTION_MAXIMA = {"port": 65535, "hop_limit": 255}
_BOOLEANS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}
#: python-can's `can.util.cast_from_string`, for keywords of unknown type.
_INTEGER, _DECIMAL = re.compile(r"^[-+]?\d+$"), re.compile(r"^[-+]?\d*\.\d+(?:e[-+]?\d+)?$")


def bus_option(text: str) -> tuple[str, object]:
    """KEY=VALUE for can.Bus → (key, value): typed by `BUS_OPTION_TYPES` where the key is known
    (refused by meaning otherwise, naming the key), else as python-can's tools read it (module doc)."""
    key, sep, value = text.partition("=")
    if not sep or not key.isidentifier():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (a can.Bus keyword), got {text!r}")
    kind = BUS_OPTION_TYPES.get(key)
    if kind == "bool":
        if value.lower() not in _BOOLEANS:
            raise argparse.ArgumentTypeError(f"{key}={value}: {key} is true or false (also 1/0, yes/no)")
        return key, _BOOLEANS[value.lower()]
    if kind is not None:
        try:
            number = int(value) if kind == "int" else float(value)
        except ValueError:
            number = None
        if number is None or not (math.isfinite(number) and number >= 0):
            what = "an integer" if kind == "int" else "a number"
            raise argparse.ArgumentTypeError(f"{key}={value}: {key} must be {what} ≥ 0")
        if number > BUS_OPTION_MAXIMA.get(key, math.inf):
            raise argparse.ArgumentTypeError(f"{key}={value}: {key} must be at most {BUS_OPTION_MAXIMA[key]}")
        return key, number
    if _INTEGER.match(value):
        return key, int(value)
    if _DECIMAL.match(value):
        return key, float(value)
    return key, {"true": True, "false": False}.get(value.lower(), value)


def speed_fraction(text: str) -> float:
    value = float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def add_bus_arguments(g, interface_help: str = "python-can interface (default: python-can's configuration)") -> None:
    """python-can's bus options, spelled as its own tools spell them: -i/--interface, -c/--channel,
    -b/--bitrate, and any other can.Bus keyword as --bus-option KEY=VALUE or --bus-kwargs K=V [K=V …]."""
    g.add_argument("-i", "--interface", help=interface_help)
    g.add_argument("-c", "--channel", help="python-can channel, e.g. 239.74.163.2, vcan0, PCAN_USBBUS1 "
                   "(default: python-can's configuration)")
    g.add_argument("-b", "--bitrate", type=int, help="bit/s (default: python-can's configuration)")
    g.add_argument("--bus-option", type=bus_option, action="append", default=[], metavar="KEY=VALUE",
                   help="another can.Bus keyword, e.g. port=43200 (repeatable)")
    g.add_argument("--bus-kwargs", type=bus_option, action="extend", nargs="+", dest="bus_option",
                   metavar="KEY=VALUE", help="the same, as python-can's tools spell it: --bus-kwargs K=V [K=V …]")


def add_robot_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", choices=backend_names(), default="sim", help="robot backend (default sim)")
    g = p.add_argument_group("CAN bus (powercube, cia402)")
    add_bus_arguments(g, "python-can interface (virtual: an emulated chain in this process; "
                         "default: python-can's configuration)")
    g.add_argument("--modules", type=id_list, metavar="IDS",
                   help="powercube: module ids in joint order, one per joint of the arm, e.g. 1-7 or 1,2,3,4,5,6,7 "
                        "(default: discover)")
    g.add_argument("--nodes", type=id_list, metavar="IDS",
                   help="cia402: node ids in joint order, one per joint of the arm, e.g. 2-8 or 2,3,4,5,6,7,8 "
                        "(default 2-8), 2..n+1 for an arm of n joints")
    g.add_argument("--eds", metavar="FILE", help="cia402: EDS file of the drives (default: the built-in one)")
    g.add_argument("--heartbeat-timeout", type=_seconds, metavar="S",
                   help="cia402: a drive faults when the master's heartbeat is silent S s, and the master when a "
                        f"drive's is (default: the driver's, {CIA402_HEARTBEAT_TIMEOUT:g} s)")
    g.add_argument("--home", action="store_true", help="reference (home) the joints that are not referenced")
    g.add_argument("--can-log", metavar="F.asc|F.blf|F.log", help="record the bus traffic with python-can's logger")
    g.add_argument("--yes", action="store_true", help="do not ask before moving a real arm")
    g.add_argument("--reset", action="store_true",
                   help="with --yes: clear a halted or faulted chain (without --yes the prompt asks)")
    p.add_argument("--max-speed", type=speed_fraction, default=1.0, metavar="F",
                   help="scale the joint velocity limits by F in (0, 1] (default 1)")
    s = p.add_argument_group("simulator")
    s.add_argument("--kinematic", action="store_true", help="sim: set joint angles exactly (no dynamics)")
    s.add_argument("--gui", action="store_true", help="show the pybullet GUI (needs a display; default headless)")


def _seconds(text: str) -> float:
    """A positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


def check_robot_arguments(args) -> None:
    """Refuse options that would do nothing with the chosen backend, and values that make no sense."""
    bus = BUS_BACKENDS.get(args.backend)
    eds, heartbeat = getattr(args, "eds", None), getattr(args, "heartbeat_timeout", None)
    if bus is None:
        given = [f for f, v in (("--interface", args.interface), ("--channel", args.channel),
                                ("--bitrate", args.bitrate), ("--bus-option", args.bus_option),
                                ("--modules", args.modules), ("--nodes", args.nodes), ("--can-log", args.can_log),
                                ("--eds", eds), ("--heartbeat-timeout", heartbeat),
                                ("--home", args.home), ("--reset", args.reset)) if v]
        if given:
            raise ValueError(f"{', '.join(given)}: only for a CAN backend ({', '.join(BUS_BACKENDS)}), "
                             f"not --backend {args.backend}")
    else:
        other = [f for b, f in (("powercube", "--modules"), ("cia402", "--nodes"))
                 if b != args.backend and getattr(args, f[2:])]
        other += [f for f, v in (("--eds", eds), ("--heartbeat-timeout", heartbeat))
                  if v is not None and args.backend != "cia402"]
        if other:
            instead = f"; use {bus['flag']}" if other[0] in ("--modules", "--nodes") else " (only of cia402)"
            raise ValueError(f"{other[0]} is not an option of --backend {args.backend}{instead}")
        ids = _ids(args)
        if ids is not None and len(ids) != load_robot(args).n:
            arm = load_robot(args)
            raise ValueError(f"{bus['flag']} {','.join(map(str, ids))}: {len(ids)} ids, the arm model has "
                             f"{arm.n} joints ({arm.name}: one id per joint, in joint order)")
        _check_bus_options(args.bus_option)
        if args.can_log is not None and Path(args.can_log).suffix.lower() not in LOG_SUFFIXES:
            raise ValueError(f"--can-log {args.can_log}: use a {', '.join(LOG_SUFFIXES)} file")
        if args.can_log is not None and not Path(args.can_log).parent.is_dir():
            raise ValueError(f"--can-log {args.can_log}: folder {Path(args.can_log).parent} does not exist")
        if args.bitrate is not None and not 10_000 <= args.bitrate <= 8_000_000:
            raise ValueError(f"--bitrate {args.bitrate}: must be 10000..8000000 bit/s")
        if eds is not None and not Path(eds).is_file():
            raise ValueError(f"--eds {eds}: " + ("is a folder, not an EDS file" if Path(eds).is_dir() else
                             "not a regular file" if Path(eds).exists() else "no such file"))
    if args.backend != "sim" and (args.kinematic or args.gui):
        raise ValueError("--kinematic and --gui are options of --backend sim")
    if args.gui and not os.environ.get("DISPLAY") and sys.platform.startswith("linux"):
        raise ValueError("--gui needs a display (DISPLAY is not set); run headless without it")


def _check_bus_options(options: list[tuple[str, object]]) -> None:
    """A can.Bus keyword once, and none that has its own option."""
    keys = [k for k, _ in options]
    for key in keys:
        if key in ("interface", "channel", "bitrate"):
            raise ValueError(f"--bus-option {key}: use --{key}")
        if keys.count(key) > 1:
            raise ValueError(f"--bus-option {key}: given {keys.count(key)} times")


def _ids(args) -> list[int] | None:
    return getattr(args, BUS_BACKENDS[args.backend]["flag"][2:])
