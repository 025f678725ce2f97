"""Typed errors of the hardware abstraction layer (cf. python-can's CanError tree)."""
from __future__ import annotations


class RobotError(Exception):
    """Base of every HAL error."""


class CommunicationTimeout(RobotError):
    """A module or device did not answer within the allowed time (after retries)."""


class BusError(RobotError):
    """The bus itself failed (a send refused, bus-off, an interface error); the chain is halted."""


class ModuleError(RobotError):
    """A module reports a fault.  `module` is its id/name, `flags` its decoded state flags."""

    def __init__(self, module, flags, message: str = ""):
        self.module = module
        self.flags = tuple(flags)
        text = message or "module fault"
        super().__init__(f"module {module}: {text} [{', '.join(self.flags) or 'no flags'}]")


class RobotClosed(RobotError):
    """The robot was closed (`close()`); nothing can be asked of it any more."""


class RobotHalted(RobotError):
    """Motion refused: the robot is halted (by `halt()` or after a fault) until `reset()`.

    `reason` says what halted it."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(f"robot halted, motion refused until reset(): {reason}")


def joint_label(joint: int, name: str | None = None) -> str:
    """"joint 3 (panda_joint3)": the joint's number (from 1) and its model name, left out when it only
    repeats the number ("joint3")."""
    return f"joint {joint}" if name in (None, "", f"joint{joint}") else f"joint {joint} ({name})"


class LimitViolation(RobotError):
    """A command would take a joint past its position, velocity or acceleration limit; nothing was sent.
    `joint` is numbered from 1, `name` its name in the arm model (None: not known)."""

    def __init__(self, joint, value, lower, upper, what: str = "position", name: str | None = None):
        self.joint, self.value, self.lower, self.upper, self.what = joint, value, lower, upper, what
        self.name = name
        super().__init__(f"{joint_label(joint, name)}: {what} {value:.6g} outside [{lower:.6g}, {upper:.6g}]")


class JointCountMismatch(RobotError, ValueError):
    """A chain's joint count (modules, nodes) is not its arm model's: `found` and `expected` say both."""

    def __init__(self, backend: str, found: int, what: str, arm: str, expected: int):
        self.found, self.expected = found, expected
        super().__init__(f"{backend}: {found} {what}, the arm model {arm!r} has {expected} joints")


class ProtocolError(RobotError):
    """A frame or message that does not follow the protocol."""


class CameraLost(RobotError):
    """A camera gave no fresh frame within its timeout, or could not be opened or read."""


class CameraEnded(CameraLost, EOFError):
    """A recorded source (a video file) has no more frames: the end of an offline run."""


class UnknownBackend(RobotError, ValueError):
    """`open_robot` / `open_camera` was asked for a name that is not registered."""
