"""Opening a rig from command-line options: a robot backend and a camera, by name, safely.

Shared by every command that moves or watches an arm (`servo`, `capture`); the options
themselves are `vservo.commands.rig_options`.  The chain drives the arm model the options name
(--robot, --base-link, --tip-link where the command has them; else the PowerCube's): one module or
node per joint, a chain of another length refused before anything moves.  On the `virtual`
interface an emulated chain of that arm is started in this process first, so the command runs with
no hardware.

Safety, in two steps (`hal.base`: start-up): `bus_robot` opens the chain with `enable=False`,
which only reads it; `confirm()` shows it as it is (`describe()`: each joint's angle, limits and
state; `needs_reset()`: why it is halted or faulted) and asks — "Move it?", or "The chain is
halted (…). Reset it and move?" — and only after a yes calls `robot.enable(reset=…, home=--home)`.
A no sends nothing: the chain is left exactly as it was found.  `--yes` (and the in-process
`virtual` bus, whose emulated chain nobody can watch) skips the question, but a chain that
needs a reset is reset only with `--reset`: a script that skips the question does not clear an
emergency stop.  `halting(robot)` halts the arm on every way out of its block (an exception, a
signal turned into `vservo.loop.servo.Interrupted`).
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
from hal.errors import JointCountMismatch
from vservo.commands.arm_option import load_robot
from vservo.commands.rig_options import (  # noqa: F401 — the options, re-exported for the commands
    BUS_BACKENDS,
    _ids,
    add_robot_arguments,
    bus_option,
    check_robot_arguments,
    id_list,
    speed_fraction,
    virtual_ids,
)

logger = logging.getLogger(__name__)


@contextlib.contextmanager
def bus_robot(args, initial_positions=None) -> Iterator:
    """The CAN robot of `args` driving the arm they name (`arm_option.load_robot`), opened without changing it
    (`enable=False`: `confirm()` enables it); on `--interface virtual` first an emulated chain of that
    arm at `initial_positions` (None: the arm's home)."""
    spec = BUS_BACKENDS[args.backend]
    arm = load_robot(args)
    ids = _ids(args)
    kwargs = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate))
              if v is not None}
    if args.bus_option:
        kwargs["bus_options"] = dict(args.bus_option)
    options = {k: v for k, v in (("can_log", args.can_log), ("eds", getattr(args, "eds", None)),
                                 ("heartbeat_timeout", getattr(args, "heartbeat_timeout", None))) if v is not None}
    emulator = None
    with contextlib.ExitStack() as stack:
        if args.interface == "virtual":
            ids = ids or virtual_ids(args.backend, arm.n)
            kwargs.setdefault("channel", f"vservo-{args.backend}-{uuid.uuid4().hex[:8]}")
            module, factory = spec["emulator"].split(":")
            start = getattr(importlib.import_module(module), factory)
            emulator = start("virtual", kwargs["channel"], ids, initial_positions, arm=arm)
            stack.callback(emulator.stop)
        try:
            robot = open_robot(args.backend, **{spec["ids"]: ids}, arm=arm, enable=False, **options, **kwargs)
        except JointCountMismatch as exc:  # e.g. a discovery that missed modules
            raise ValueError(f"{args.backend}: {exc.found} joints answered, the arm model has {exc.expected}: "
                             f"check the chain, or give its ids in joint order with {spec['flag']}") from None
        stack.callback(robot.close)
        robot.emulated = emulator is not None
        yield robot


def confirm(robot, args, stream_in=None, stream_out=None) -> None:
    """Show the arm as it is and ask; after a yes, `robot.enable(reset=<it needs one>, home=--home)`.

    Rules (module doc): a no (or no answer) is a ValueError ("not confirmed") and nothing is sent;
    with `--yes` or on the in-process virtual bus nothing is asked, and a chain that needs a reset is
    refused (ValueError naming why) unless `--reset`.  The simulator is not asked about."""
    if args.backend == "sim":
        return
    why = robot.needs_reset()
    if args.yes or getattr(robot, "emulated", False):
        if why is not None and not args.reset:
            raise ValueError(f"{args.backend}: the chain is {_condition(robot.describe())} ({why}): not reset "
                             "without --reset (pass --yes --reset to clear it, or answer the prompt without --yes)")
    else:
        stream_in = stream_in or sys.stdin
        stream_out = stream_out or sys.stderr
        description = robot.describe()
        print(render_description(description), file=stream_out)
        question = "Move it?" if why is None else f"The chain is {_condition(description)} ({why}). Reset it and move?"
        print(f"{question} [y/N] ", end="", file=stream_out, flush=True)
        answer = stream_in.readline() if stream_in is not None and not stream_in.closed else ""
        if answer.strip().lower() not in ("y", "yes"):
            raise ValueError("not confirmed: nothing was sent, the chain is as it was found "
                             "(answer y, or pass --yes)")
    robot.enable(reset=why is not None, home=args.home)


#: Column heads of the joint table and the describe() keys they show.
_COLUMNS = (("joint", "joint", "{}"), ("id", "id", "{}"), ("position °", "position_deg", "{:.2f}"),
            ("lower °", "lower_deg", "{:.2f}"), ("upper °", "upper_deg", "{:.2f}"),
            ("max °/s", "max_velocity_deg_s", "{:.2f}"), ("state", "state", "{}"))


def render_description(d: dict) -> str:
    """`Robot.describe()` for a person: the backend and its bus on one line (only what is known), a
    table of the joints (id, angle, limits and velocity limit in degrees, state with the hardware's
    flags where it is not ready), and why it must be reset, if it must."""
    bus = d.get("bus") or {}
    where = ", ".join(text.format(bus[key]) for key, text in (("interface", "interface {}"), ("channel", "channel {}"),
                                                               ("bitrate", "{} bit/s")) if bus.get(key) is not None)
    lines = [f"vservo: about to move this arm: {d.get('backend', 'robot')}" + (f" on {where}" if where else "")]
    columns = [c for c in _COLUMNS if any(c[1] in j for j in d["joints"])]
    rows = [[c[0] for c in columns]] + [[_cell(j, key, fmt) for _, key, fmt in columns] for j in d["joints"]]
    widths = [max(len(r[i]) for r in rows) for i in range(len(columns))]
    for r in rows:
        lines.append("  " + "  ".join(cell.ljust(w) if i == len(r) - 1 else cell.rjust(w)
                                      for i, (cell, w) in enumerate(zip(r, widths))).rstrip())
    if d.get("halted"):
        lines.append(f"  needs a reset: {d['halted']}")
    return "\n".join(lines)


def _cell(joint: dict, key: str, fmt: str) -> str:
    value = joint.get(key)
    if value is None:
        return "?"
    text = fmt.format(value)
    if key == "state" and value != "ready" and joint.get("flags"):
        text += f" ({', '.join(map(str, joint['flags']))})"
    return text


def _condition(d: dict) -> str:
    """"faulted" if a joint is in fault, else "halted"."""
    return "faulted" if any(j.get("state") == "fault" for j in d["joints"]) else "halted"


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
