"""`vservo bench`: every side-by-side benchmark section, in one process.

A section is a module `vservo.bench.<name>` with `run(quick: bool) -> (dict, str)`:
its result (for --json) and a text table.
"""
from __future__ import annotations

import importlib
import sys

from vservo.cli import add_json_flag

SECTIONS = ("resolver", "training", "frontend", "can_cycle", "loop")


def register(sub):
    p = sub.add_parser("bench", help="side-by-side timings: resolvers, training, front end, CAN cycle, loop")
    p.add_argument("--only", choices=SECTIONS, action="append", help="run only these sections (repeatable)")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (for a smoke test)")
    add_json_flag(p)
    p.set_defaults(func=run)


def run(args):
    result, texts = {}, []
    for name in args.only or SECTIONS:
        try:
            module = importlib.import_module(f"vservo.bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"vservo.bench.{name}":
                continue
            raise
        print(f"bench: {name} …", file=sys.stderr)
        result[name], text = module.run(quick=args.quick)
        texts.append(text)
    args.text = "\n\n".join(texts)
    return result
