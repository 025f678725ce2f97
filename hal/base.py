"""The `Robot` interface every backend implements, and the backend registry.

Modelled on python-can's `BusABC` / `can.Bus(interface=…)`: one abstract class,
each backend in its own sub-package, chosen by name with `open_robot(name, …)`.
"""
from __future__ import annotations

import abc
import importlib
from dataclasses import dataclass

import numpy as np

from hal.errors import LimitViolation, UnknownBackend


def joint_vector(values, n: int, what: str) -> np.ndarray:
    """`values` as a float (n,) array; ValueError naming `what` and the first non-finite joint."""
    v = np.asarray(values, dtype=float)
    if v.shape != (n,):
        raise ValueError(f"{what}: expected {n} joint values ({n} finite numbers), got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what}: joint {int(np.flatnonzero(~np.isfinite(v))[0]) + 1} is not finite")
    return v


def check_within(values, lower, upper, what: str) -> None:
    """LimitViolation for the first joint (numbered from 1) whose value lies outside [lower, upper].

    Backends call it before anything is commanded, so a refused command moves nothing."""
    bad = np.flatnonzero((values < lower) | (values > upper))
    if bad.size:
        j = int(bad[0])
        raise LimitViolation(j + 1, float(values[j]), float(lower[j]), float(upper[j]), what)


@dataclass(frozen=True)
class JointState:
    """Decoded state of one joint: position, velocity and its active flag names."""

    joint: int
    position: float
    velocity: float
    flags: tuple[str, ...]


class Robot(abc.ABC):
    """A 7-joint arm.  Use as a context manager; `close()` releases the backend."""

    #: A camera source (an object with `.grab() -> image` and `.intrinsics`), or None.
    camera = None

    @property
    @abc.abstractmethod
    def limits(self):
        """`vservo.kinematics.JointLimits` in force."""

    @abc.abstractmethod
    def joint_positions(self) -> np.ndarray:
        """Measured joint angles (7,), rad."""

    @abc.abstractmethod
    def joint_velocities(self) -> np.ndarray:
        """Measured joint velocities (7,), rad/s."""

    @abc.abstractmethod
    def move_to(self, q, duration: float) -> None:
        """Start a move reaching q (7,) in `duration` s; raises LimitViolation before sending."""

    @abc.abstractmethod
    def set_velocities(self, qd) -> None:
        """Command joint velocities (7,), rad/s."""

    @abc.abstractmethod
    def halt(self) -> None:
        """Emergency stop of every joint."""

    @abc.abstractmethod
    def reset(self) -> None:
        """Clear faults and halts where the fault allows."""

    @abc.abstractmethod
    def home(self) -> None:
        """Run the homing procedure."""

    @abc.abstractmethod
    def state(self) -> list[JointState]:
        """Per-joint state with decoded flag names."""

    def wait(self, timeout: float | None = None) -> None:
        """Block until the last commanded motion has finished (default: returns at once)."""

    def close(self) -> None:
        """Release the backend (default: nothing to release)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


#: Backend name → "module:factory".  Factories take keyword arguments.
BACKENDS: dict[str, str] = {
    "powercube": "hal.powercube.driver:open_powercube",
    "sim": "hal.sim.robot:open_sim",
}


def open_robot(backend: str, **kwargs) -> Robot:
    """Open a robot by backend name, e.g. `open_robot("powercube", interface="virtual")`."""
    try:
        target = BACKENDS[backend]
    except KeyError:
        raise UnknownBackend(f"unknown robot backend {backend!r}; known: {', '.join(sorted(BACKENDS))}") from None
    module_name, factory = target.split(":")
    return getattr(importlib.import_module(module_name), factory)(**kwargs)
