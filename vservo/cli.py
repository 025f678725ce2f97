"""`vservo` command line.  Each sub-command lives in `vservo.commands.<module>`.

The top level knows its commands from a static table (`COMMANDS`: name, module, one-line help);
a command's module is imported only when its name is parsed (`_Commands`), so `vservo --help` and
`vservo <cmd> --help` import no more than that command's parser needs.  A command module defines
`register(subparsers)`, which adds its parser and sets `func=run`; `run(args)` returns a
JSON-serialisable dict (the result) and may set `args.text` to a human-readable rendering and
`args.status` to the exit status (default 0).  With `--json` the dict alone goes to stdout as strict
JSON (NaN and ±inf, also inside numpy arrays, become null); otherwise the text (or the dict,
pretty-printed).  Progress and logs go to stderr.

`main` installs its SIGINT/SIGTERM handlers first thing, and everything after (parsing, the
command's imports, the run) is guarded: a stop signal becomes `Stopped` (a KeyboardInterrupt, so
worker pools and `finally` blocks wind down), and ends with one line, "vservo <cmd>: interrupted"
(status 130) or "…: terminated" (143); a second signal while winding down is ignored.  The exit
status follows one table: 0 converged, 1 not converged or a fault during the run (the command sets
it), 2 bad usage, or refused before any motion (ValueError, OSError, `hal.errors.RobotError`
escaping the command), 1 for anything unexpected, 130/143 for the signals; `--debug` adds the
traceback.  When an error or a signal leaves the command, the output files and folders it named
(`cli_types.output_path` / `output_folder`) that this run created or changed are removed, so no
partial output is left, and the one line says so ("… (removed the incomplete F)").  A closed
stdout (piped into `head`) ends quietly.  `-v` logs INFO, `-vv` DEBUG (and OpenCV's own log,
silenced otherwise).  A mistyped flag is reported with the sub-command's usage.
"""
from __future__ import annotations

import _thread
import argparse
import contextlib
import importlib
import io
import json
import logging
import math
import os
import signal
import sys
import threading
import traceback

DESCRIPTION = """\
Eye-in-hand visual servoing of a serial arm: a camera on the flange sees a target and the arm moves
until the image matches the desired one.  The arm is the paper's 7-joint PowerCube unless --robot names
another (panda, iiwa14, xarm6 or a URDF file).  It runs in a simulator, or on a real arm over CAN
(PowerCube modules or CiA 402 drives), with a fuzzy adaptive critic (or pinv, DLS, LQR) resolving
the redundant joints."""

EPILOG = """\
start with:
  vservo servo                          servo the simulated arm from random starts (no hardware)
  vservo calibrate camera --help        calibrate a camera from board images
  vservo servo --backend powercube --camera 0 --desired d.png    servo a real arm (asks first)
  vservo COMMAND --help                 the options of a command

exit status: 0 converged; 1 not converged, or a fault during the run; 2 bad usage, or refused
before any motion; 130 interrupted (SIGINT), 143 terminated (SIGTERM)."""

#: name → (module in vservo.commands, one-line help), in the order `vservo --help` lists them.
#: Each help is the one the module's `register` gives (tests/test_cli_core.py checks it).
COMMANDS = {
    "servo": ("servo", "closed-loop eye-in-hand servoing (simulator trials or a live camera)"),
    "replay": ("replay", "run the servo pipeline on a recorded image sequence, a video or a camera"),
    "calibrate": ("calibrate", "camera intrinsics or hand-eye mount from images of a calibration board"),
    "capture": ("capture", "record calibration views (images + flange poses) or the desired image"),
    "features": ("features", "image-moment features (centroid, area, orientation) of one image"),
    "track": ("track", "run the target tracking alone on images, a video or a camera, frame by frame"),
    "reach": ("reach", "move the flange from a start to a goal point, printing the error per step"),
    "evaluate": ("evaluate", "statistics of every resolver over random start/goal pairs in the cube"),
    "train": ("train", "train the fuzzy critic by SNAC (Riccati start) and save it as .npz"),
    "bench": ("bench", "side-by-side timings: resolvers, kinematics, training, front end, CAN cycle, bus budget, "
                       "loop"),
    "urdf": ("urdf", "write the arm's URDF (the PowerCube's from its DH table) or describe a URDF's chain"),
    "emulate-powercube": ("emulate_powercube", "serve emulated PowerCube modules on a CAN bus until stopped"),
    "emulate-cia402": ("emulate_cia402", "emulate a chain of CiA 402 drives (CANopen) on a CAN bus"),
}
EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a writer whose reader went away
EXIT_INTERRUPTED = 128 + signal.SIGINT
EXIT_TERMINATED = 128 + signal.SIGTERM
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_STOP_WORDS = {signal.SIGINT: "interrupted", signal.SIGTERM: "terminated"}


class Stopped(KeyboardInterrupt):
    """A stop signal (SIGINT or SIGTERM) raised in the main thread; `signum` says which.  A
    KeyboardInterrupt, so that every wind-down written for Ctrl-C (executors, progress bars) runs."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class _Commands(argparse._SubParsersAction):
    """Sub-parsers that import a command's module when its name is parsed (placeholders until then)."""

    def add_placeholder(self, name: str, help: str) -> None:
        self.add_parser(name, help=help, add_help=False).placeholder = True

    def load(self, name: str) -> argparse.ArgumentParser:
        """The real parser of `name`: its module imported and registered in place of the placeholder."""
        parser = self._name_parser_map.get(name)
        if parser is None or not getattr(parser, "placeholder", False):
            return parser
        module = importlib.import_module(f"vservo.commands.{COMMANDS[name][0]}")
        del self._name_parser_map[name]
        module.register(self)
        parser = self._name_parser_map[name]
        # also accepted after the command name (kept out of its help)
        parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        parser.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        return parser

    def __call__(self, parser, namespace, values, option_string=None):
        if values:
            self.load(values[0])
        super().__call__(parser, namespace, values, option_string)


class _Version(argparse.Action):
    """--version: the installed distribution's version, looked up only when asked."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help=None):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from importlib.metadata import PackageNotFoundError, version
        try:
            text = version("vservo")
        except PackageNotFoundError:
            text = "unknown (not installed)"
        print(f"vservo {text}")  # on stdout, as argparse's own version action does
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser; each command's own parser is built when its name is parsed."""
    parser = argparse.ArgumentParser(prog="vservo", description=DESCRIPTION, epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=_Version, help="print the version and exit")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="log on stderr: -v progress (INFO), -vv details (DEBUG)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", action=_Commands)
    for name, (_, text) in COMMANDS.items():
        sub.add_placeholder(name, text)
    parser.subcommands = sub.choices
    return parser


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")


# ---------------------------------------------------------------------------- output
def strict_json(obj):
    """`obj` as plain JSON values: numpy arrays and scalars as lists and numbers, paths as text,
    NaN and ±inf (at any depth) as None; TypeError for anything else that JSON cannot hold."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, (str, int)):
        return obj
    if isinstance(obj, dict):
        return {k if isinstance(k, str) else str(strict_json(k)): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    numpy = sys.modules.get("numpy")  # a numpy object exists only if numpy is loaded
    if numpy is not None and isinstance(obj, (numpy.ndarray, numpy.generic)):
        return strict_json(obj.tolist())
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps(obj, **kwargs) -> str:
    """Strict JSON text of `obj` (`strict_json`): never a NaN or Infinity token."""
    return json.dumps(strict_json(obj), allow_nan=False, **kwargs)


def _emit(result, args) -> None:
    if getattr(args, "json", False):
        print(dumps(result))
    elif args.text is not None:
        print(args.text)
    elif result is not None:
        print(dumps(result, indent=2))
    sys.stdout.flush()


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is when a record is emitted (not the stream of the first call)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def configure_logging(verbosity: int) -> None:
    """stderr logging: WARNING by default, INFO with -v, DEBUG with -vv; OpenCV's log only with -vv
    (set through OPENCV_LOG_LEVEL for an OpenCV not yet imported, so that nothing imports it here)."""
    level = logging.WARNING if verbosity <= 0 else logging.INFO if verbosity == 1 else logging.DEBUG
    fmt = "vservo: %(message)s" if verbosity <= 0 else "%(asctime)s %(levelname)s %(name)s: %(message)s"
    root = logging.getLogger()
    for handler in list(root.handlers):
        if isinstance(handler, _StderrHandler):
            root.removeHandler(handler)
    handler = _StderrHandler()
    handler.setFormatter(logging.Formatter(fmt))
    root.addHandler(handler)
    root.setLevel(level)
    opencv_level = "WARNING" if verbosity >= 2 else "SILENT"
    os.environ["OPENCV_LOG_LEVEL"] = opencv_level
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        cv2.utils.logging.setLogLevel(getattr(cv2.utils.logging, f"LOG_LEVEL_{opencv_level}"))


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


# ---------------------------------------------------------------------------- signals
@contextlib.contextmanager
def stop_signals():
    """SIGINT and SIGTERM raise `Stopped` in the main thread for the block (the first one; later ones
    are ignored while the command winds down), the previous handlers restored afterwards.  A signal
    the parent process set to be ignored (nohup, a background job) stays ignored.  A stop raised where
    Python cannot raise (a finalizer run by the collector, e.g. during an import: "Exception ignored in
    …") is delivered again, so it still ends the command.  Yields the list of the signals received."""
    stopping: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield stopping  # only the main thread can handle signals
        return

    def handler(signum, _frame):
        if not stopping:
            stopping.append(signum)
            raise Stopped(signum)

    def unraisable(info):  # the stop raised in a finalizer, which swallows it: deliver it again, later
        if isinstance(info.exc_value, Stopped):
            stopping.clear()
            threading.Timer(0.01, _thread.interrupt_main, (info.exc_value.signum,)).start()
        else:
            previous_hook(info)

    previous_hook, sys.unraisablehook = sys.unraisablehook, unraisable
    previous = {}
    for signum in STOP_SIGNALS:
        if signal.getsignal(signum) is not signal.SIG_IGN:
            previous[signum] = signal.signal(signum, handler)
    try:
        yield stopping
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)
        sys.unraisablehook = previous_hook


def _stop_status(exc: KeyboardInterrupt) -> tuple[int, str]:
    signum = getattr(exc, "signum", signal.SIGINT)
    return 128 + signum, _STOP_WORDS.get(signum, signal.Signals(signum).name)


# ---------------------------------------------------------------------------- main
def _command_name(argv) -> str | None:
    """The command named in argv (the first word that is one), for messages before parsing ends."""
    return next((a for a in argv if a in COMMANDS), None)


def main(argv=None) -> int:
    """Run `vservo` with argv (sys.argv[1:] by default); the exit status (module doc)."""
    with stop_signals() as stopping:
        argv = sys.argv[1:] if argv is None else list(argv)
        prog = f"vservo {_command_name(argv) or ''}".strip()
        args = None
        removed: list = []
        try:
            args, command = _parse(argv)
            prog = f"vservo {args.command}"
            return _run(command, args, removed)
        except KeyboardInterrupt as exc:
            return _stopped(prog, exc, removed)
        except BrokenPipeError:  # the reader (e.g. `head`) went away: nothing more to say, to anyone
            with contextlib.suppress(OSError, ValueError, AttributeError, io.UnsupportedOperation):
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nor at exit's flush
            return EXIT_BROKEN_PIPE
        except Exception as exc:  # noqa: BLE001 — every failure becomes one line (the traceback with --debug)
            if stopping:  # what the stop became on its way out (e.g. an extension's init turns it into ImportError)
                return _stopped(prog, Stopped(stopping[0]), removed)
            return _report(exc, prog, debug=getattr(args, "debug", False) or "--debug" in argv,
                           note=_removed_note(removed))


def _parse(argv):
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    command = parser.subcommands[args.command]
    if extras:
        command.error(f"unrecognized arguments: {' '.join(extras)}")  # the sub-command's usage, exit 2
    configure_logging(args.verbose)
    args.text = None
    return args, command


def _stopped(prog: str, exc: KeyboardInterrupt, removed: list) -> int:
    """The one line of a stopped run ("interrupted", "terminated"); its status, 128 + the signal."""
    status, word = _stop_status(exc)
    print(f"{prog}: {word}{_removed_note(removed)}", file=sys.stderr, flush=True)
    return status


def _removed_note(removed: list) -> str:
    return f" (removed the incomplete {', '.join(map(str, removed))})" if removed else ""


def _run(command: argparse.ArgumentParser, args, removed: list) -> int:
    """check_outputs, run, emit; outputs this run created or changed are removed if it fails (and
    listed in `removed`, for the one line that reports the failure)."""
    from vservo.cli_types import check_outputs, output_snapshot, remove_new_outputs
    check_outputs(command, args)
    before = output_snapshot(command, args)
    try:
        result = args.func(args)
    except BaseException:
        removed.extend(remove_new_outputs(before))
        raise
    _emit(result, args)
    return int(getattr(args, "status", 0) or 0)


def _report(exc: Exception, prog: str, debug: bool, note: str = "") -> int:
    """One line on stderr for `exc`, then `note` (the traceback before it with --debug); its exit status."""
    if debug:
        traceback.print_exc()
    errors = sys.modules.get("hal.errors")  # a RobotError exists only if hal.errors is loaded
    usage = (ValueError, OSError) + ((errors.RobotError,) if errors is not None else ())
    if isinstance(exc, usage):
        print(f"{prog}: error: {_one_line(exc)}{note}", file=sys.stderr)
        return EXIT_USAGE
    kind = "out of memory" if isinstance(exc, MemoryError) else type(exc).__name__
    hint = "" if debug else " (--debug shows the traceback)"
    print(f"{prog}: error: {kind}: {_one_line(exc)}{hint}{note}", file=sys.stderr)
    return 1


if __name__ == "__main__":
    sys.exit(main())
