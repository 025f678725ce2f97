"""`vservo` command line.  Each sub-command lives in `vservo.commands.<name>`.

A command module defines `register(subparsers)`, which adds its parser and sets
`func=run`; `run(args)` returns a JSON-serialisable dict (the result) and may set
`args.text` to a human-readable rendering and `args.status` to the exit status (default 0).
With `--json` the dict alone goes to stdout; otherwise the text (or the dict, pretty-printed).
Progress and logs go to stderr.

`main` turns every failure into one line on stderr, `vservo <command>: error: …`: status 2
for bad input (ValueError), a file or device problem (OSError) or a robot fault (RobotError),
1 for anything unexpected; `--debug` adds the traceback.  Ctrl-C prints "interrupted" and
exits 130; a closed stdout (piped into `head`) ends quietly.  `-v` logs INFO, `-vv` DEBUG
(and OpenCV's own log, silenced otherwise).  A mistyped flag is reported with the
sub-command's usage.  Output files (`vservo.cli_types.output_path`) that exist are not
overwritten without `--force`.
"""
from __future__ import annotations

import argparse
import importlib
import io
import json
import logging
import os
import sys
import traceback

import numpy as np

COMMANDS = ("reach", "train", "evaluate", "bench", "features", "emulate_powercube", "emulate_cia402", "urdf", "servo",
            "replay", "calibrate", "capture")
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a writer whose reader went away


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vservo", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="log on stderr: -v progress (INFO), -vv details (DEBUG)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"vservo.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"vservo.commands.{name}":
                continue  # command not built yet
            raise
        module.register(sub)
    for p in sub.choices.values():  # also accepted after the command name (kept out of its help)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    parser.subcommands = sub.choices
    return parser


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is when a record is emitted (not the stream of the first call)."""

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, value):
        pass


def configure_logging(verbosity: int) -> None:
    """stderr logging: WARNING by default, INFO with -v, DEBUG with -vv; OpenCV's log only with -vv."""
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
    import cv2
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_WARNING if verbosity >= 2
                                  else cv2.utils.logging.LOG_LEVEL_SILENT)


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _emit(result, args) -> None:
    if getattr(args, "json", False):
        print(json.dumps(result, default=_jsonable))
    elif args.text is not None:
        print(args.text)
    elif result is not None:
        print(json.dumps(result, default=_jsonable, indent=2))
    sys.stdout.flush()


def main(argv=None) -> int:
    parser = build_parser()
    args, extras = parser.parse_known_args(argv)
    command = parser.subcommands[args.command]
    if extras:
        command.error(f"unrecognized arguments: {' '.join(extras)}")  # the sub-command's usage, exit 2
    configure_logging(args.verbose)
    args.text = None
    prog = f"vservo {args.command}"
    from hal.errors import RobotError
    from vservo.cli_types import check_outputs
    try:
        check_outputs(command, args)
        result = args.func(args)
        _emit(result, args)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader (e.g. `head`) went away: nothing more to say, to anyone
        try:  # and nothing at exit either, when Python flushes stdout again
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError, AttributeError, io.UnsupportedOperation):
            pass
        return EXIT_BROKEN_PIPE
    except Exception as exc:  # noqa: BLE001 — every failure becomes one line (the traceback with --debug)
        if args.debug:
            traceback.print_exc()
        if isinstance(exc, (ValueError, OSError, RobotError)):
            print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
            return 2
        kind = "out of memory" if isinstance(exc, MemoryError) else type(exc).__name__
        hint = "" if args.debug else " (--debug shows the traceback)"
        print(f"{prog}: error: {kind}: {_one_line(exc)}{hint}", file=sys.stderr)
        return 1
    return int(getattr(args, "status", 0) or 0)


if __name__ == "__main__":
    sys.exit(main())
