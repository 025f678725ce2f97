"""`vservo emulate-cia402`: serve emulated CiA 402 drives on a CAN bus until stopped.

The drives (`hal.cia402.emulator`) speak CANopen with the CiA 402 profile: a
`vservo servo --backend cia402` or any CANopen master in another process talks to them
over `udp_multicast` (or `socketcan`).  python-can gets only the options given; with
--interface/--channel omitted its own configuration (~/.canrc, CAN_INTERFACE, …) applies.
The drives are one per joint of the arm `--robot` names (a shipped name or a URDF file; default the
PowerCube), each with that joint's limits in its object dictionary (0x607D, 0x607F and, where the
model states one, 0x60C5) and starting at the model's home; `--nodes` defaults to 2..n+1 for its n
joints.  The PowerCube's drives keep the EDS's own limits and start at 0, as before.
SIGINT and SIGTERM stop it cleanly.  A quick stop or halt a drive receives is logged (a warning
naming the node); on exit each drive's final CiA 402 state and position (degrees) are printed.
"""
from __future__ import annotations

import math
import signal
import sys
import threading
import time

from vservo.cli import add_json_flag
from vservo.cli_types import add_robot_arguments
from vservo.commands.arm_option import load_robot, names_an_arm
from vservo.commands.rig_options import add_bus_arguments, id_list, virtual_ids

DESCRIPTION = ("Serve emulated CiA 402 servo drives (CANopen, one node per joint) on a CAN bus until SIGINT or "
               "SIGTERM (or --duration), so that `vservo servo --backend cia402` or any CANopen master can be "
               "tried without hardware, e.g. from another process over udp_multicast.  On exit each drive's "
               "final state and position are printed.")


def register(sub):
    p = sub.add_parser("emulate-cia402", help="emulate a chain of CiA 402 drives (CANopen) on a CAN bus",
                       description=DESCRIPTION)
    add_bus_arguments(p, "python-can interface, e.g. udp_multicast, socketcan, virtual "
                         "(default: python-can's configuration)")
    p.add_argument("--nodes", type=id_list, metavar="IDS",
                   help="node ids in joint order, e.g. 2-8 or 2,3,4,5,6,7,8 (default 2..n+1 for the arm's n joints: "
                        "2-8 for the PowerCube)")
    add_robot_arguments(p.add_argument_group("arm model (the drives' joint limits)"))
    p.add_argument("--eds", default=None, help="EDS file of the drives (default: the built-in one)")
    p.add_argument("--unreferenced", action="store_true", help="drives start unreferenced (need homing)")
    p.add_argument("--minimal", action="store_true",
                   help="drives with only the mandatory objects plus profile position and CSP (no homing, no "
                        "0x60C5, no heartbeat consumer …), as a standard drive without options")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: a signal)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    if args.duration is not None and not args.duration >= 0:
        raise ValueError(f"--duration {args.duration}: must be ≥ 0")
    from hal.cia402.emulator import start_emulated_chain
    arm = load_robot(args) if names_an_arm(args) else None
    args.nodes = args.nodes or virtual_ids("cia402", load_robot(args).n)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        emu = start_emulated_chain(args.interface, args.channel, args.nodes, bitrate=args.bitrate,
                                   bus_options=dict(args.bus_option), arm=arm, eds=args.eds,
                                   referenced=not args.unreferenced, minimal=args.minimal)
        t0 = time.monotonic()
        deadline = math.inf if args.duration is None else t0 + args.duration
        where = f"{args.interface or '(configured interface)'}:{args.channel or '(configured channel)'}"
        print(f"emulate-cia402: nodes {','.join(map(str, args.nodes))} on {where} (arm {load_robot(args).name}, "
              f"{'SIGINT/SIGTERM to stop' if args.duration is None else f'{args.duration} s'})",
              file=sys.stderr, flush=True)
        try:
            while not stop.is_set() and (left := deadline - time.monotonic()) > 0:
                stop.wait(min(0.1, left))
        finally:
            emu.stop()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    final = emu.summary()
    result = {"interface": args.interface, "channel": args.channel, "nodes": args.nodes, "syncs": emu.syncs,
              "states": {str(k): v["state"] for k, v in final.items()},
              "positions_deg": {str(k): v["position_deg"] for k, v in final.items()},
              "seconds": round(time.monotonic() - t0, 3)}
    lines = [f"  node {nid}: {v['state']}, position {v['position_deg']:.3f}°" for nid, v in final.items()]
    print("emulate-cia402: final state of each drive:\n" + "\n".join(lines), file=sys.stderr, flush=True)
    args.text = (f"emulated CiA 402 nodes {','.join(map(str, args.nodes))} on {where} for {result['seconds']} s: "
                 f"{emu.syncs} SYNCs served")
    return result
