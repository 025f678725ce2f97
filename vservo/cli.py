"""`vservo` command line.  Each sub-command lives in `vservo.commands.<name>`.

A command module defines `register(subparsers)`, which adds its parser and sets
`func=run`; `run(args)` returns a JSON-serialisable dict (the result) and may set
`args.text` to a human-readable rendering.  With `--json` the dict alone goes to
stdout; otherwise the text (or the dict, pretty-printed).  Progress goes to stderr.
"""
from __future__ import annotations

import argparse
import importlib
import json
import sys

import numpy as np

COMMANDS = ("reach", "train", "evaluate", "bench", "features", "emulate_powercube", "emulate_cia402", "urdf", "servo",
            "replay", "calibrate", "capture")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vservo", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"vservo.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"vservo.commands.{name}":
                continue  # command not built yet
            raise
        module.register(sub)
    return parser


def add_json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.text = None
    from hal.errors import RobotError
    try:
        result = args.func(args)
    except (ValueError, OSError, RobotError) as exc:  # bad input or a HAL fault: a clear message
        print(f"vservo {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if getattr(args, "json", False):
        print(json.dumps(result, default=_jsonable))
    elif args.text is not None:
        print(args.text)
    elif result is not None:
        print(json.dumps(result, default=_jsonable, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
