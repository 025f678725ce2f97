"""Backends by name, as python-can's `can.Bus(interface=…)` finds its interfaces: a built-in table
extended by an entry-point group, each entry "module:factory", the module imported only when its
name is opened.  This module imports nothing heavy, so that a command's `--help` can list the
backends without loading any of them.
"""
from __future__ import annotations

import importlib
import importlib.metadata

from hal.errors import UnknownBackend

#: Built-in robot backends: name → "module:factory".  Factories take keyword arguments.
BACKENDS: dict[str, str] = {
    "powercube": "hal.powercube.driver:open_powercube",
    "cia402": "hal.cia402.driver:open_cia402",
    "sim": "hal.sim.robot:open_sim",
}
#: Entry-point group through which other distributions add robot backends.
ENTRY_POINT_GROUP = "vservo.robots"


def _registry(builtin: dict[str, str], group: str) -> dict[str, str]:
    """`builtin` and the entry points of `group` (a built-in name wins)."""
    found = dict(builtin)
    for ep in importlib.metadata.entry_points(group=group):
        found.setdefault(ep.name, ep.value)
    return found


def _load(registry: dict[str, str], name: str, what: str):
    """The factory registered as `name`; UnknownBackend listing the known names otherwise."""
    try:
        target = registry[name]
    except KeyError:
        raise UnknownBackend(f"unknown {what} {name!r}; known: {', '.join(sorted(registry))}") from None
    module_name, factory = target.split(":")
    return getattr(importlib.import_module(module_name), factory)


def backend_names() -> list[str]:
    """Names `open_robot` accepts: the built-in backends and those of installed entry points."""
    return sorted(_registry(BACKENDS, ENTRY_POINT_GROUP))


def open_robot(backend: str, **kwargs):
    """Open a robot (a `hal.base.Robot`) by backend name, e.g. `open_robot("powercube", interface="virtual")`."""
    return _load(_registry(BACKENDS, ENTRY_POINT_GROUP), backend, "robot backend")(**kwargs)
