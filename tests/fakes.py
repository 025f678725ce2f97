"""Shared test helpers: a `hal.Robot` that records every command passing the base class's checks, and
`until`, a bounded wait for a condition."""
import time

import numpy as np

from hal.base import JointState, Robot


class FakeRobot(Robot):
    """A realtime robot of `arm` (None: the PowerCube's model) at its home.  `sent` holds (time, q, duration)
    per step that reached the backend (time from `clock`, if given); the `fail_at`-th step raises OSError
    (a bus failure)."""

    name = "fake"

    def __init__(self, clock=None, fail_at=None, arm=None):
        super().__init__(arm)
        self.clock, self.fail_at = clock, fail_at
        self.q = self.arm.home.copy()
        self.sent, self.velocities, self.halts, self.waits = [], [], 0, 0

    @property
    def limits(self):
        return self.arm.limits

    def joint_positions(self):
        return self.q.copy()

    def joint_velocities(self):
        return np.zeros(self.arm.n)

    def state(self):
        return [JointState(j + 1, float(self.q[j]), 0.0, ()) for j in range(self.arm.n)]

    def _move_to(self, q, duration):
        if self.fail_at is not None and len(self.sent) == self.fail_at:
            raise OSError("bus off")
        self.sent.append((None if self.clock is None else self.clock.t, q.copy(), duration))

    def _set_velocities(self, qd):
        self.velocities.append(qd)

    def _halt(self):
        self.halts += 1

    def _reset(self):
        pass

    def _home(self):
        pass

    def wait(self, timeout=None):
        self.waits += 1


def until(condition, what: str, limit: float = 5.0, poll: float = 0.002) -> None:
    """Wait for condition() to hold; fail the test naming `what` if it does not within `limit` seconds."""
    deadline = time.monotonic() + limit
    while not condition():
        assert time.monotonic() < deadline, f"{what} did not happen"
        time.sleep(poll)
