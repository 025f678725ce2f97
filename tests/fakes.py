"""A `hal.Robot` for tests: records every command that passes the base class's checks."""
import numpy as np

from hal.base import JointState, Robot
from rigmodel.kinematics import HOME, JointLimits


class FakeRobot(Robot):
    """A realtime robot at HOME.  `sent` holds (time, q, duration) per step that reached the backend
    (time from `clock`, if given); the `fail_at`-th step raises OSError (a bus failure)."""

    name = "fake"

    def __init__(self, clock=None, fail_at=None):
        super().__init__()
        self.clock, self.fail_at = clock, fail_at
        self.q = HOME.copy()
        self.sent, self.velocities, self.halts, self.waits = [], [], 0, 0

    @property
    def limits(self):
        return JointLimits()

    def joint_positions(self):
        return self.q.copy()

    def joint_velocities(self):
        return np.zeros(7)

    def state(self):
        return [JointState(j + 1, float(self.q[j]), 0.0, ()) for j in range(7)]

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
