"""`SimRobot`: the pybullet arm of a `SimScene` behind the `hal.Robot` interface.

Motion is driven through a joint reference q_ref(t):
- `move_to(q, duration)` ramps q_ref linearly from the present angles to q over
  `duration` s of simulated time (velocity (q − q₀)/duration), then holds q;
- `set_velocities(qd)` integrates q_ref += qd·Δt while `advance(seconds)` runs, each
  joint stopping at its limit.
With `kinematic=True` the joints are set exactly to q_ref at every step (no dynamics);
otherwise pybullet's POSITION_CONTROL tracks q_ref (target velocity = reference
velocity, torque capped at the URDF effort) while the physics steps.

The shared checks of `hal.base.Robot` come first (limits, step velocity from the present
angles, the halted state → `RobotHalted` until `reset()`).  `realtime` is False: `move_to`
runs the physics over the step's simulated duration before it returns.
"""
from __future__ import annotations

import numpy as np
import pybullet as p

from hal.base import JointState, Robot, check_timeout
from hal.sim.scene import SimScene


class SimRobot(Robot):
    """A `hal.Robot` moving the arm of `scene`; closing it closes the scene."""

    name = "sim"
    realtime = False

    def __init__(self, scene: SimScene, *, kinematic: bool = False, position_gain: float = 0.3,
                 velocity_gain: float = 1.0):
        super().__init__(scene.arm)
        self.scene = scene
        self.kinematic = bool(kinematic)
        self._gains = (float(position_gain), float(velocity_gain))
        self._forces = [p.getJointInfo(scene.robot_id, j, physicsClientId=scene.client)[10]
                        for j in scene.joint_indices]
        self._qd_cmd = np.zeros(self.scene.arm.n)
        self._target = scene.configuration()
        self._drive(self._target, np.zeros(self.scene.arm.n), step=False)

    # ------------------------------------------------------------------ state
    @property
    def limits(self):
        return self.scene.arm.limits

    def joint_positions(self) -> np.ndarray:
        self._check_open()
        return self.scene.configuration()

    def joint_velocities(self) -> np.ndarray:
        return self._qd_cmd.copy() if self.kinematic else self.scene.joint_velocities()

    def state(self) -> list[JointState]:
        """Per joint: angle, velocity and flags ("halted" after halt(), "moving" above 1e-3 rad/s)."""
        q, qd = self.joint_positions(), self.joint_velocities()
        halted = ("halted",) if self.halted else ()
        return [JointState(j + 1, float(q[j]), float(qd[j]), halted + (("moving",) if abs(qd[j]) > 1e-3 else ()))
                for j in range(len(q))]

    def step_start(self) -> np.ndarray:
        """A simulated step ramps from the present angles."""
        return self.joint_positions()

    # ------------------------------------------------------------------ motion
    def _drive(self, q_ref, qd_ref, step: bool = True) -> None:
        """Apply one reference sample, then advance one physics step (if `step`)."""
        s = self.scene
        if self.kinematic:
            s.set_configuration(q_ref)
            return
        kp, kd = self._gains
        n = len(s.joint_indices)
        p.setJointMotorControlArray(s.robot_id, s.joint_indices, p.POSITION_CONTROL,
                                    targetPositions=list(q_ref), targetVelocities=list(qd_ref),
                                    forces=self._forces, positionGains=[kp] * n, velocityGains=[kd] * n,
                                    physicsClientId=s.client)
        if step:
            s.step()

    def _move_to(self, q: np.ndarray, duration: float) -> None:
        """Ramp to q over `duration` s of simulated time (see the module doc)."""
        q0 = self.joint_positions()
        qd = (q - q0) / duration
        self._qd_cmd = np.zeros(self.scene.arm.n)
        self._target = q
        if self.kinematic:
            self.scene.set_configuration(q)
            return
        n = max(1, int(round(duration / self.scene.time_step)))
        for k in range(1, n + 1):
            self._drive(q0 + (q - q0) * (k / n), qd if k < n else np.zeros(self.scene.arm.n))

    def _set_velocities(self, qd: np.ndarray) -> None:
        """Command joint velocities; they act while simulated time passes (`advance`)."""
        self._qd_cmd = qd
        self._target = self.joint_positions()

    def advance(self, seconds: float) -> None:
        """Let `seconds` of simulated time pass under the present command."""
        n = max(1, int(round(seconds / self.scene.time_step)))
        dt = self.scene.time_step
        lo, hi = self.limits.lower, self.limits.upper
        for _ in range(n):
            if self._qd_cmd.any():
                nxt = np.clip(self._target + self._qd_cmd * dt, lo, hi)
                self._qd_cmd = np.where(nxt == self._target, 0.0, self._qd_cmd)  # stopped at a limit
                self._target = nxt
            self._drive(self._target, self._qd_cmd)

    def wait(self, timeout: float | None = None) -> None:
        """Step until the joints settle on the last move_to target (|Δq| < 1e-5 rad, |q̇| < 1e-4 rad/s)
        or `timeout` s of simulated time (default 2 s) have passed."""
        timeout = check_timeout(timeout, "wait")
        self._check_open()
        if self.kinematic or self._qd_cmd.any():
            return
        for _ in range(int(round((2.0 if timeout is None else timeout) / self.scene.time_step))):
            if (np.abs(self.joint_positions() - self._target).max() < 1e-5
                    and np.abs(self.scene.joint_velocities()).max() < 1e-4):
                return
            self._drive(self._target, np.zeros(self.scene.arm.n))

    def _halt(self) -> None:
        """Stop every joint where it is."""
        self._qd_cmd = np.zeros(self.scene.arm.n)
        self._target = self.joint_positions()
        self._drive(self._target, np.zeros(self.scene.arm.n), step=False)
        if not self.kinematic:
            for j, angle in zip(self.scene.joint_indices, self._target, strict=True):  # kill the residual motion
                p.resetJointState(self.scene.robot_id, j, float(angle), 0.0,
                                  physicsClientId=self.scene.client)

    def _reset(self) -> None:
        """Nothing to clear; the joint reference is taken afresh (the scene may have been set meanwhile)."""
        self._qd_cmd = np.zeros(self.scene.arm.n)
        self._target = self.joint_positions()
        self._drive(self._target, np.zeros(self.scene.arm.n), step=False)

    def _home(self) -> None:
        """Move to the arm's home (`ArmModel.home`) at 80 % of the velocity limit and wait until settled."""
        self.point_move(self.scene.arm.home, speed=0.8)

    def _close(self) -> None:
        self.scene.close()


def open_sim(*, kinematic: bool = False, scene: SimScene | None = None, **scene_kwargs) -> SimRobot:
    """The "sim" backend of `hal.open_robot`: a SimRobot on `scene`, or on SimScene(**scene_kwargs)."""
    if scene is not None and scene_kwargs:
        raise ValueError(f"open_sim: give either scene or scene options, not both ({', '.join(scene_kwargs)})")
    return SimRobot(scene or SimScene(**scene_kwargs), kinematic=kinematic)
