"""`vservo emulate-powercube`: run emulated PowerCube modules 1..N on a CAN bus until stopped.

On `socketcan` (e.g. a `vcan0` created with `ip link add dev vcan0 type vcan`) any
tool on the host can talk to the modules; python-can's `virtual` interface only
connects buses of the same process.
"""
from __future__ import annotations

import math
import sys
import time

import can
import numpy as np

from hal.powercube.emulator import EmulatedChain
from vservo.cli import add_json_flag
from rigmodel.kinematics import DEFAULT_LOWER, DEFAULT_UPPER, JointLimits


def register(sub):
    p = sub.add_parser("emulate-powercube", help="emulate a chain of PowerCube modules on a CAN bus")
    p.add_argument("--interface", choices=("virtual", "socketcan"), default="virtual", help="python-can interface")
    p.add_argument("--channel", required=True, help="bus channel, e.g. vcan0")
    p.add_argument("--modules", type=int, default=7, help="emulate module ids 1..N (default 7)")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="bit/s (default 1000000)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: Ctrl-C)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    n = args.modules
    if not 1 <= n <= 31:
        raise ValueError(f"--modules {n}: must be 1..31")
    if args.duration is not None and not args.duration >= 0:
        raise ValueError(f"--duration {args.duration}: must be ≥ 0")
    default_velocity = JointLimits().max_velocity[0]
    limits = JointLimits(np.resize(DEFAULT_LOWER, n), np.resize(DEFAULT_UPPER, n), np.full(n, default_velocity))
    config = {"interface": args.interface, "channel": args.channel, "bitrate": args.bitrate}
    try:
        emu = EmulatedChain(config, range(1, n + 1), limits=limits)
    except can.CanError as exc:
        raise OSError(f"cannot open {args.interface}:{args.channel}: {exc}") from None
    t0 = time.monotonic()
    deadline = math.inf if args.duration is None else t0 + args.duration
    with emu:
        print(f"emulate-powercube: modules 1..{n} on {args.interface}:{args.channel}"
              f" ({'Ctrl-C to stop' if args.duration is None else f'{args.duration} s'})", file=sys.stderr)
        try:
            while (left := deadline - time.monotonic()) > 0:
                time.sleep(min(0.05, left))
        except KeyboardInterrupt:
            pass
    result = {"interface": args.interface, "channel": args.channel, "modules": list(range(1, n + 1)),
              "answers": emu.answered, "malformed": emu.malformed, "seconds": round(time.monotonic() - t0, 3)}
    args.text = (f"emulated modules 1..{n} on {args.interface}:{args.channel} for {result['seconds']} s: "
                 f"{emu.answered} answers, {emu.malformed} malformed frames ignored")
    return result
