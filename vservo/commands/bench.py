"""`vservo bench`: every side-by-side benchmark section, in one process.

A section is a module `vservo.bench.<name>` with `run(quick: bool) -> (dict, str)`:
its result (for --json) and a text table.  The long ones run only when asked for: "fuzz" (minutes:
10⁵ fuzzed calls per resolver in fresh processes, every compile order, cold and warm numba cache),
"scaleout" (serial against a process pool and a local Ray cluster), "servo_tradeoff" (the pose
critic's Q against servo iterations) and "online" (what online SNAC updates buy).

A section that fails does not end the bench: its entry is {"error": "<Type>: <message>"}, the
sections after it still run, "failed" lists the failed ones and the exit status is 1 (a stop signal ends the bench
as it ends every command: one line, 130 / 143).

`--robot` measures another arm in the sections whose `run` takes `arm=` (the model); the others measure
the PowerCube only: named with --only they are refused before any section runs, by default they are
left out and listed in "skipped".
"""
from __future__ import annotations

import importlib
import logging
import sys

from vservo.cli import add_json_flag
from vservo.cli_types import HelpFormatter, add_robot_arguments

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
    add_robot_arguments(p)
    add_json_flag(p)
    p.set_defaults(func=run)


logger = logging.getLogger(__name__)


def _module(name: str):
    """The section module `vservo.bench.<name>`, None if this installation has none."""
    try:
        return importlib.import_module(f"vservo.bench.{name}")
    except ModuleNotFoundError as exc:
        if exc.name == f"vservo.bench.{name}":
            return None
        raise


def _section(name: str, quick: bool, arm_kw: dict):
    """(result, text) of section `name` (on the arm of `arm_kw`, `arm_option.arm_keyword`), None if there is none."""
    module = _module(name)
    if module is None:
        return None
    print(f"bench: {name} …", file=sys.stderr, flush=True)
    return module.run(quick=quick, **arm_kw)


def _for_arm(names, arm, named: bool) -> tuple[list, list]:
    """(sections that measure `arm`, sections left out: those that measure only the PowerCube); ValueError for
    one of those when the sections were `named` (--only)."""
    from vservo.commands.arm_option import arm_keyword, is_default

    if is_default(arm):
        return list(names), []
    kept, skipped = [], []
    for name in names:
        module = _module(name)
        try:
            if module is not None:
                arm_keyword(arm, module.run)
        except ValueError:
            if named:
                raise ValueError(f"--robot {arm.name}: bench section {name} measures only the PowerCube so far") from None
            skipped.append(name)
        else:
            kept.append(name)
    return kept, skipped


def run(args):
    from vservo.commands.arm_option import arm_keyword, arm_summary, load_robot

    arm = load_robot(args)
    names, skipped = _for_arm(dict.fromkeys(args.only or SECTIONS), arm, named=bool(args.only))
    if not names:
        raise ValueError(f"--robot {arm.name}: no bench section measures another arm than the PowerCube so far")
    result, texts, failed = arm_summary(arm), [], []
    if skipped:
        result["skipped"] = skipped
        print(f"bench: {', '.join(skipped)} measure only the PowerCube: left out", file=sys.stderr, flush=True)
    for name in names:
        try:
            section = _section(name, args.quick, arm_keyword(arm))
        except Exception as exc:  # noqa: BLE001 — one section's failure is reported beside the others
            logger.debug("bench section %s failed", name, exc_info=True)
            message = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
            result[name] = {"error": message}
            texts.append(f"{name}: FAILED: {message}")
            failed.append(name)
            continue
        if section is not None:
            result[name], text = section
            texts.append(text)
    if failed:
        result["failed"] = failed
        args.status = 1
        print(f"bench: {len(failed)} section(s) failed: {', '.join(failed)}", file=sys.stderr, flush=True)
    args.text = "\n\n".join(texts)
    return result
