"""`vservo bench`: every side-by-side benchmark section, in one process.

A section is a module `vservo.bench.<name>` with `run(quick: bool) -> (dict, str)`:
its result (for --json) and a text table.  The long ones run only when asked for: "fuzz" (minutes:
10⁵ fuzzed calls per resolver in fresh processes, every compile order, cold and warm numba cache),
"scaleout" (serial against a process pool and a local Ray cluster), "servo_tradeoff" (the pose
critic's Q against servo iterations) and "online" (what online SNAC updates buy).
"""
from __future__ import annotations

import importlib
import sys

from vservo.cli import add_json_flag
from vservo.cli_types import HelpFormatter

SECTIONS = ("resolver", "kinematics", "training", "frontend", "can_cycle", "bus_budget", "loop")
ON_REQUEST = ("fuzz", "scaleout", "servo_tradeoff", "online")


def register(sub):
    p = sub.add_parser("bench", help="side-by-side timings: resolvers, kinematics, training, front end, CAN cycle, "
                                     "bus budget, loop",
                       formatter_class=HelpFormatter, description=__doc__.splitlines()[0])
    p.add_argument("--only", choices=SECTIONS + ON_REQUEST, action="append",
                   help=f"run only these sections (repeatable; default: {', '.join(SECTIONS)}; "
                        f"{', '.join(ON_REQUEST)} only when named)")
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
        print(f"bench: {name} …", file=sys.stderr, flush=True)
        result[name], text = module.run(quick=args.quick)
        texts.append(text)
    args.text = "\n\n".join(texts)
    return result
