"""The arm of a command: `--robot NAME|FILE.urdf`, `--base-link`, `--tip-link` (`vservo.cli_types.add_robot_arguments`).

`load_robot(args)` loads the model before any work, so that a missing file, a URDF without a chain of 6
or more revolute joints or an unknown link ends the command with one line (a ValueError or OSError
naming the file or link: exit status 2).  `arm_keyword(arm, *callees)` is what a command hands the
library: nothing for the default arm (the library's own default is the PowerCube, so its figures are
those of the code it always ran), `arm=` the model for another arm — refused, naming the call, when a
callee does not take an arm yet.
"""
from __future__ import annotations

import functools
import inspect

from rigmodel import DEFAULT_ARM


def load_robot(args):
    """The `rigmodel.arm.ArmModel` of `args.robot`, `args.base_link`, `args.tip_link` (`rigmodel.load_arm`; the
    default arm for a command without --robot), loaded once per spec."""
    return _load_arm(*_arm_spec(args))


def names_an_arm(args) -> bool:
    """Whether the options name another arm than the default one."""
    return _arm_spec(args) != (DEFAULT_ARM, None, None)


def _arm_spec(args) -> tuple[str, str | None, str | None]:
    return (getattr(args, "robot", None) or DEFAULT_ARM, getattr(args, "base_link", None),
            getattr(args, "tip_link", None))


@functools.lru_cache(maxsize=4)
def _load_arm(spec: str, base_link: str | None, tip_link: str | None):
    from rigmodel import load_arm

    return load_arm(spec, base_link, tip_link)


def is_default(arm) -> bool:
    """Whether `arm` is the default arm's shipped model (the PowerCube of the paper's DH table)."""
    return arm.name == DEFAULT_ARM and arm.urdf_path is None


def _takes_arm(callee) -> bool:
    parameters = inspect.signature(callee).parameters.values()
    return any(p.name == "arm" or p.kind is p.VAR_KEYWORD for p in parameters)


def arm_keyword(arm, *callees) -> dict:
    """{} for the default arm; {"arm": arm} for another, if every callee takes `arm` (ValueError naming the
    first that does not)."""
    if is_default(arm):
        return {}
    for callee in callees:
        if not _takes_arm(callee):
            raise ValueError(f"--robot {arm.name}: {callee.__module__}.{callee.__qualname__} takes only the "
                             f"{DEFAULT_ARM} so far")
    return {"arm": arm}


def arm_summary(arm) -> dict:
    """How a command's JSON names its arm: {"robot": name, "joints": n}."""
    return {"robot": arm.name, "joints": arm.n}
