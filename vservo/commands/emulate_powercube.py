"""`vservo emulate-powercube`: serve emulated PowerCube modules on a CAN bus until SIGINT/SIGTERM.

The bus options are python-can's: `--interface/--channel/--bitrate` go to `can.Bus` only when
given, so python-can's configuration (config file, CAN_* environment variables) supplies the
rest; `--bus-option KEY=VALUE` passes any other `can.Bus` keyword (e.g. `port=` of
udp_multicast).  Across processes use `udp_multicast` (channel: the multicast group, e.g.
239.74.163.2) or `socketcan` (e.g. a `vcan0` made with `ip link add dev vcan0 type vcan`);
python-can's `virtual` interface only connects buses of one process.

The modules are one per joint of the arm `--robot` names (a shipped name or a URDF file; default the
PowerCube), with that model's joint limits (position, velocity; acceleration where it states one) and
starting at its home; `--modules` defaults to 1..n for its n joints.  The PowerCube's modules start
at 0 and any number of them may be served, with its limits (repeated past its seventh joint).

One line on stderr says what is served; at SIGINT/SIGTERM (or after `--duration` s) the
emulator stops cleanly, exit status 0, and the result is printed: answers sent, malformed frames
ignored, and each module's final state (position in degrees, state flags).  A received HaltAll or
Halt is logged as a warning naming the modules.  A stop signal is never lost to a thread that
cannot act on it — after a SIGSTOP/SIGCONT stall too (`_stop_signals_taken`).
"""
from __future__ import annotations

import argparse
import contextlib
import select
import signal
import socket
import sys
import threading
import time

from vservo.cli import add_json_flag
from vservo.cli_types import add_robot_arguments
from vservo.commands.arm_option import load_robot, names_an_arm
from vservo.commands.rig_options import add_bus_arguments, id_list, virtual_ids

#: The emulated modules' watchdog time, s (hal.powercube.emulator.WATCHDOG_TIMEOUT, stated here so that
#: --help loads neither python-can nor the emulator; tests/test_emulator_options.py checks).
WATCHDOG_TIMEOUT = 1.0

DESCRIPTION = ("Serve a chain of emulated PowerCube modules (the Amtec/Schunk CAN protocol) on a CAN bus until "
               "SIGINT/SIGTERM, so that `vservo servo --backend powercube` can be tried without hardware, e.g. "
               "from another process over udp_multicast.  On exit each module's final state and position are "
               "printed.")

def register(sub):
    p = sub.add_parser("emulate-powercube", help="serve emulated PowerCube modules on a CAN bus until stopped",
                       description=DESCRIPTION)
    add_bus_arguments(p, "python-can interface, e.g. udp_multicast, socketcan (default: python-can's configuration)")
    p.add_argument("--modules", type=id_list, metavar="IDS",
                   help="module ids, e.g. 2,3,4 or 1-7 (default 1..n for the arm's n joints: 1-7 for the PowerCube)")
    add_robot_arguments(p.add_argument_group("arm model (the modules' joint limits)"))
    p.add_argument("--unreferenced", action="store_true",
                   help="modules start without HOME_OK, not referenced (a driver must home them)")
    p.add_argument("--unhomed", action="store_true", dest="unreferenced", help=argparse.SUPPRESS)  # the old name
    p.add_argument("--watchdog-timeout", type=float, default=WATCHDOG_TIMEOUT, metavar="S",
                   help=f"a module halts S s after the last WatchdogRefreshAll, once it has seen one "
                        f"(default {WATCHDOG_TIMEOUT}; 0: no watchdog)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: at SIGINT/SIGTERM)")
    add_json_flag(p)
    p.set_defaults(func=run)


def _bus_config(args) -> dict:
    config = {k: v for k, v in (("interface", args.interface), ("channel", args.channel), ("bitrate", args.bitrate))
              if v is not None}
    twice = config.keys() & dict(args.bus_option).keys()
    if twice:
        raise ValueError(f"--bus-option {', '.join(sorted(twice))}: use --{sorted(twice)[0]}")
    return {**config, **dict(args.bus_option)}


def run(args):
    arm = load_robot(args) if names_an_arm(args) else None
    ids = args.modules or virtual_ids("powercube", load_robot(args).n)
    bad = [m for m in ids if not 1 <= m <= 31]
    if bad:
        raise ValueError(f"--modules: PowerCube module ids are 1..31, got {bad[0]}")
    if args.duration is not None and not args.duration >= 0:
        raise ValueError(f"--duration {args.duration}: must be ≥ 0")
    if not args.watchdog_timeout >= 0:
        raise ValueError(f"--watchdog-timeout {args.watchdog_timeout}: must be ≥ 0 (0: no watchdog)")
    import can

    from hal.powercube.emulator import EmulatedChain
    config = _bus_config(args)
    try:
        resolved = can.util.load_config(config=dict(config))
    except can.CanInterfaceNotImplementedError as exc:
        raise ValueError(f"no usable CAN interface ({exc}): give --interface, or configure python-can "
                         "(a config file such as ~/.canrc, or CAN_INTERFACE / CAN_CHANNEL)") from None
    where = f"{resolved['interface']} channel {resolved.get('channel')}"
    with _stop_signals_taken() as wait_for_stop:
        try:
            emu = EmulatedChain(config, ids, arm=arm, homed=not args.unreferenced,
                                watchdog_timeout=args.watchdog_timeout)
        except can.CanError as exc:
            raise OSError(f"cannot open the CAN bus ({where}): {exc}") from None
        t0 = time.monotonic()
        with emu:
            watchdog = f"watchdog {args.watchdog_timeout:g} s" if args.watchdog_timeout else "no watchdog"
            print(f"emulate-powercube: serving modules {','.join(map(str, ids))} on {where} "
                  f"({'unreferenced' if args.unreferenced else 'homed'}, {watchdog}, arm {load_robot(args).name}); "
                  "SIGINT/SIGTERM stops",
                  file=sys.stderr, flush=True)
            stopped_by = wait_for_stop(args.duration)
    final = emu.final_states()
    result = {"interface": resolved["interface"], "channel": resolved.get("channel"), "modules": ids,
              "answers": emu.answered, "malformed": emu.malformed, "internal_errors": emu.internal_errors,
              "bus_errors": emu.bus_errors, "seconds": round(time.monotonic() - t0, 3),
              "stopped_by": stopped_by, "final": final}
    args.text = "\n".join([f"emulated modules {','.join(map(str, ids))} on {where} for {result['seconds']} s "
                           f"(stopped by {stopped_by}): {emu.answered} answers, {emu.malformed} malformed "
                           "frames ignored; final state:"]
                          + [f"  module {f['module']}: {f['position_deg']:.3f}° {', '.join(f['flags']) or '-'}"
                             for f in final])
    return result


def _sleep(duration: float | None) -> str:
    threading.Event().wait(duration)
    return "duration"


@contextlib.contextmanager
def _stop_signals_taken():
    """SIGINT and SIGTERM taken for the block by the `wait(duration)` it yields: the signal's name, or
    "duration" after `duration` s (None: no bound).  The kernel may hand a process's signal to any of
    its threads (a numerical library's, the emulator's); Python then runs the handler only once the
    main thread executes bytecode, which a thread blocked in a lock never does.  So the main thread
    waits in `select` on python's signal wake-up socket, which the C-level handler writes the signal
    number to from whichever thread took it.  Off the main thread (a test) `wait` just waits."""
    if threading.current_thread() is not threading.main_thread():
        yield _sleep
        return
    stops = (signal.SIGINT, signal.SIGTERM)
    taken: list[int] = []
    reader, writer = socket.socketpair()
    reader.setblocking(False)
    writer.setblocking(False)

    def wait(duration: float | None) -> str:
        deadline = None if duration is None else time.monotonic() + duration
        while not taken:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return "duration"
            select.select([reader], [], [], left)
            with contextlib.suppress(BlockingIOError):
                taken.extend(n for n in reader.recv(64) if n in stops)
        return signal.Signals(taken[0]).name

    previous_fd = signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    previous = {sig: signal.signal(sig, lambda signum, _frame: taken.append(signum)) for sig in stops}
    try:
        yield wait
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        signal.set_wakeup_fd(previous_fd)
        reader.close()
        writer.close()
