"""Opening a rig from command-line options: a robot backend and a camera, by name, safely.

Shared by every command that moves or watches an arm (`servo`, `capture`); the options
themselves are `vservo.commands.rig_options`.  On the `virtual` interface an emulated chain is
started in this process first, so the command runs with no hardware.

Safety: `confirm()` shows what will move and asks, unless `--yes` (or the bus is the
in-process `virtual` one); `halting(robot)` halts the arm on every way out of its block
(an exception, a signal turned into `vservo.servo.Interrupted`).
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import sys
import uuid
from collections.abc import Iterator

import numpy as np

from hal import open_robot
from vservo.commands.rig_options import (  # noqa: F401 — the options, re-exported for the commands
    ARM_JOINTS,
    BUS_BACKENDS,
    _ids,
    add_robot_arguments,
    bus_option,
    check_robot_arguments,
    id_list,
    speed_fraction,
)

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def bus_robot(args, initial_positions) -> Iterator:
    """The CAN robot of `args`; on `--interface virtual` first an emulated chain at `initial_positions`."""
    spec = BUS_BACKENDS[args.backend]
    ids = _ids(args)
    kwargs = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate))
              if v is not None}
    if args.bus_option:
        kwargs["bus_options"] = dict(args.bus_option)
    emulator = None
    with contextlib.ExitStack() as stack:
        if args.interface == "virtual":
            ids = ids or spec["virtual_ids"]
            kwargs.setdefault("channel", f"vservo-{args.backend}-{uuid.uuid4().hex[:8]}")
            module, factory = spec["emulator"].split(":")
            start = getattr(importlib.import_module(module), factory)
            emulator = start("virtual", kwargs["channel"], ids, initial_positions)
            stack.callback(emulator.stop)
        robot = open_robot(args.backend, **{spec["ids"]: ids}, home=args.home, max_speed=args.max_speed,
                           **({"can_log": args.can_log} if args.can_log else {}), **kwargs)
        stack.callback(robot.close)
        if robot.n_joints != ARM_JOINTS:  # e.g. a discovery that missed modules
            raise ValueError(f"{args.backend}: {robot.n_joints} joints answered, the arm model has {ARM_JOINTS}: "
                             f"check the chain, or give its ids in joint order with {spec['flag']}")
        robot.emulated = emulator is not None
        yield robot


def confirm(robot, args, stream_in=None, stream_out=None) -> None:
    """Show what will move and ask; ValueError unless answered yes (skipped with --yes or on the
    in-process virtual bus)."""
    if args.yes or getattr(robot, "emulated", False) or args.backend == "sim":
        return
    stream_in = stream_in or sys.stdin
    stream_out = stream_out or sys.stderr
    print("vservo: about to move this arm:", file=stream_out)
    for key, value in robot.describe().items():
        print(f"  {key}: {value}", file=stream_out)
    print("Move it? [y/N] ", end="", file=stream_out, flush=True)
    answer = stream_in.readline() if stream_in is not None and not stream_in.closed else ""
    if answer.strip().lower() not in ("y", "yes"):
        raise ValueError("not confirmed: nothing was moved (answer y, or pass --yes)")


@contextlib.contextmanager
def halting(robot) -> Iterator[None]:
    """Halt `robot` on every way out of the block but a normal one, then let the cause propagate."""
    try:
        yield
    except BaseException as exc:
        if robot.halted is None:
            try:
                robot.halt()
                logger.warning("arm halted after %s: %s", type(exc).__name__, exc)
            except BaseException as halt_exc:
                logger.error("halting the arm failed: %s: %s", type(halt_exc).__name__, halt_exc)
        raise


def load_hand_eye_arg(path: str | None) -> np.ndarray | None:
    if path is None:
        return None
    from rigmodel.calibration_files import load_hand_eye
    return load_hand_eye(path)
