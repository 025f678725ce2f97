"""Cartesian → joint resolvers behind one interface: `solve(q, e) → dq`.

The arm is a model (`rigmodel.arm.ArmModel`, `arm=`; the PowerCube's by default) of n joints whose
first p drive the positioning task (`ArmModel.position_joints`: the PowerCube's θ1..θ6, θ7 rolling the tool).
q: n joint angles; e: the Cartesian step toward the goal, one of
- [Δx, Δy, Δz] in the base frame (metres): the paper's positioning task, on the p position joints
  (the 3×p Jacobian J_v);
- [Δx, Δy, Δz, Δφ_z] (an arm whose last joint rolls the tool, p = n − 1): the same plus a rotation
  about the tool z axis (rad), made by that joint: Δθ_n = Δφ_z − z_nᵀ J_ω,1..p Δθ_1..p, which undoes
  the roll the others cause (the tool's tilt is left free);
- [Δx, Δy, Δz, Δφ_x, Δφ_y, Δφ_z]: a pose step (rotation vector in the base frame)
  on all n joints with the 6×n Jacobian [J_v; J_ω] (square for a 6-joint arm) — what the visual
  servo uses, so that ω_x = ω_y = 0 really holds the camera's tilt.  The critic then needs a
  pose-task critic (`CriticResolver.default_pose()`).
dq: n joint steps.  `secondary` (every resolver; `vservo.resolution.secondary`: none, limits, manipulability,
posture) adds a joint motion in the null space of the task, each method's own (the exact projector for pinv,
DLS and LQR, the critic's approximate inverse for the critic).  Every resolver then applies the same per-step
cap (max |Δθ_i| ≤ max_step) and clamps q + dq to the joint limits (exactly: q + dq never
lies past one); `last_violations` says how many joints the step would have taken past a
limit before clamping, and `violations` counts them over the resolver's life.

Refused with ValueError, by every resolver and whatever the compiled kernels' history:
q or e with NaN/±inf entries, a posture more than `kernels.POSTURE_TOLERANCE` past a
joint limit, and a step the method cannot form finitely.  A step longer than
`kernels.MAX_STEP_NORM` is scaled down to that length (see `vservo.resolution.kernels`).

- `CriticResolver`: Δθ = R⁻¹ Jᵀ λ̂ with the T-S fuzzy critic (eq. 13); no
  pseudo-inverse, no solve, no inverse on this path.
- `PinvResolver`: Δθ = J⁺ e.
- `DLSResolver`: Δθ = Jᵀ (J Jᵀ + δ² I)⁻¹ e (solved).
- `LQRResolver`: the exact per-step optimum the critic approximates: the DARE
  with A = I, B = −J(q) solved at every step, Δθ = (R + Jᵀ P J)⁻¹ Jᵀ P e.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.linalg import solve_discrete_are

from rigmodel.arm import ArmModel
from vservo.paths import CRITIC_DIR
from vservo.resolution import kernels
from vservo.resolution.arms import as_arm, is_paper_arm, robot_argument
from vservo.resolution.critic import CRITIC_STEPS, FuzzyCritic, check_shoulder_frame
from vservo.resolution.secondary import check_secondary, pack_secondary

#: The positioning task's critic: posture premises (`vservo train`'s default, seed 0).
DEFAULT_CRITIC = CRITIC_DIR / "posture_critic.npz"
#: The paper's critic, fuzzified on the flange position (`vservo train --premises position`), for fidelity runs.
PAPER_CRITIC = CRITIC_DIR / "critic.npz"
#: The visual servo's pose-task critic: posture premises, Riccati-fitted over the pose envelope
#: (`vservo train --task pose`; Q = 1000·I, near dead-beat).
DEFAULT_POSE_CRITIC = CRITIC_DIR / "pose_critic.npz"
#: The paper-premise pose critic (eq. (10) at home, every rule alike), for fidelity runs.
PAPER_POSE_CRITIC = CRITIC_DIR / "paper_pose_critic.npz"
DEFAULT_MAX_STEP = 0.5
#: Residual sweeps of the steered step (measured on the Panda's position critic, 1 000 pairs per family: 96.8 %
#: of random-posture pairs within 0.5 mm with 1 sweep, 96.9 % with 2, 97.2 % with 3, 97.1 % with 5).
STEERED_SWEEPS = 3
MAX_SWEEPS = 10
MAX_STEP_CAP = np.pi  # rad: the largest per-step joint cap accepted


def _positive(value, name: str, what: str, high: float = np.inf) -> float:
    """`value` as a float in (0, high]; ValueError naming the resolver and the setting otherwise."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: {name} must be a number, got {value!r}") from None
    if not (np.isfinite(v) and 0 < v <= high):
        raise ValueError(f"{what}: {name} must be a finite number in (0, {high:g}], got {value!r}")
    return v


class Resolver:
    """Base: checks inputs, runs the method's compiled step, keeps limit statistics.  `secondary` names the
    objective of the null-space motion (`vservo.resolution.secondary.NAMES`, default "none": the kernels'
    plain entry points, compiled without it); `_secondary` is its packed parameters for the kernels'
    `*_secondary_step` entry points (None for none), packed for a critic's `trained` costate if so."""

    name = "resolver"
    _kernels: tuple = ()                      # the compiled kernels the method calls
    _secondary_kernels: tuple = ()            # … and those it calls with a secondary objective

    def __init__(self, arm: ArmModel | None = None, max_step: float = DEFAULT_MAX_STEP, secondary: str = "none",
                 trained: bool = False):
        self.arm = as_arm(arm)
        self.max_step = _positive(max_step, "max_step", self.name, MAX_STEP_CAP)
        self.secondary = check_secondary(secondary, self.name)
        self._secondary = pack_secondary(self.secondary, self.arm, self.max_step, trained)
        self._arm = kernels.pack_arm(self.arm, self.max_step)
        self._q_shape = (self.arm.n,)
        #: The steps e it accepts: 3-D, 4-D when the arm's last joint rolls the tool (p = n − 1), 6-D.
        self._step_shapes = ((3,), (4,), (6,)) if tool_rolls(self.arm) else ((3,), (6,))
        kernels.announce_compile(*(self._kernels if self._secondary is None else self._secondary_kernels))
        self.last_violations = 0
        self.violations = 0

    def solve(self, q, e) -> np.ndarray:
        """dq (n,) for posture q (n,) and Cartesian step e (3, 4 or 6); see the module docstring."""
        try:
            q = np.ascontiguousarray(q, dtype=float)
            e = np.ascontiguousarray(e, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{self.name}: q and e must be arrays of numbers") from None
        if q.shape != self._q_shape or e.shape not in self._step_shapes:
            raise ValueError(self._shape_error(q, e))
        dq, n = self._step(q, e)
        if n < 0:
            raise ValueError(self._refusal(n, q, e))
        self.last_violations = n
        self.violations += n
        return dq

    def _shape_error(self, q: np.ndarray, e: np.ndarray) -> str:
        steps = " or ".join(str(shape[0]) for shape in self._step_shapes)
        return (f"{self.name}: q must have {self.arm.n} entries (arm {self.arm.name!r}) and e {steps}, "
                f"got {q.shape} and {e.shape}")

    def _refusal(self, code: int, q: np.ndarray, e: np.ndarray) -> str:
        if code == kernels.NON_FINITE_INPUT:
            what, v = ("posture q", q) if not np.all(np.isfinite(q)) else ("step e", e)
            return f"{self.name}: {what} entry {int(np.flatnonzero(~np.isfinite(v))[0])} is not finite ({v.tolist()})"
        if code == kernels.OUTSIDE_LIMITS:
            lo, hi = self.arm.limits.lower, self.arm.limits.upper
            j = int(np.flatnonzero((q < lo - kernels.POSTURE_TOLERANCE) | (q > hi + kernels.POSTURE_TOLERANCE))[0])
            return (f"{self.name}: posture joint {j + 1} at {q[j]:.4g} rad lies more than "
                    f"{kernels.POSTURE_TOLERANCE} rad outside its limits [{lo[j]:.4g}, {hi[j]:.4g}]")
        return f"{self.name}: the method's joint step is not finite at q={q.tolist()}, e={e.tolist()}"

    def _step(self, q, e):
        raise NotImplementedError


class CriticResolver(Resolver):
    """The paper's resolver: Δθ = R⁻¹ Jᵀ λ̂(x, e), λ̂ from the T-S fuzzy critic.

    `guard` (default on) shortens a step to the first-order optimum along itself
    (see `vservo.resolution.kernels._critic_step`) so that the critic cannot overshoot at
    postures unlike those it was trained on.  `limit_margin` (rad, default 0.1;
    0 turns it off) makes R grow as r·(margin + |Δθ_i|)/d_i for a joint moving
    toward a limit d_i away, so the critic never asks a joint for more than its
    remaining range and steers the others instead of running into the clamp.
    `step` ("plain" or "steered", `CRITIC_STEPS`; default: what the critic's file names, else plain) says how
    the step is formed from λ̂; `refine` (default: `STEERED_SWEEPS` for a steered step, else one for a posture
    critic and none for the paper's) counts the residual sweeps of the critic on the error its own step
    leaves by the plant model (`vservo.resolution.kernels._sweeps`).
    With a `secondary` objective the null-space motion is the critic's own (`vservo.resolution.kernels.
    _critic_null_step`): from its trained costate of that objective when its file has one and `costate` is
    true (`vservo.resolution.costate`: the posture term of its cost, trained by SNAC), else the gradient law.
    The critic must fit the arm (`check_critic_fits`).
    """

    name = "critic"

    def __init__(self, critic: FuzzyCritic, arm: ArmModel | None = None, max_step: float = DEFAULT_MAX_STEP,
                 guard: bool = True, limit_margin: float = 0.1, refine: int | None = None, step: str | None = None,
                 secondary: str = "none", costate: bool = True):
        posture = critic.grid.premises == "posture"
        if secondary == "none":
            self._kernel = kernels.posture_critic_step if posture else kernels.critic_step
        else:
            self._kernel = kernels.posture_critic_secondary_step if posture else kernels.critic_secondary_step
        self._kernels = self._secondary_kernels = (self._kernel,)
        #: The critic's trained costate of the objective is used when its file has one (and `costate`).
        self.costate = bool(costate and posture and secondary in critic.costates)
        super().__init__(arm, max_step, secondary, self.costate)
        if not (np.isfinite(limit_margin) and 0 <= limit_margin <= 1):
            raise ValueError(f"critic: limit_margin must be in [0, 1] rad, got {limit_margin!r}")
        check_critic_fits(critic, self.arm)
        self.critic = critic
        self.step = critic_step(critic) if step is None else step
        if self.step not in CRITIC_STEPS:
            raise ValueError(f"critic: step {self.step!r}: choose one of {', '.join(CRITIC_STEPS)}")
        steered = self.step == "steered"
        if refine is None:
            refine = STEERED_SWEEPS if steered else int(critic.grid.premises == "posture")
        if not isinstance(refine, (bool, int, np.integer)) or not 0 <= refine <= MAX_SWEEPS:
            raise ValueError(f"critic: refine must count 0 to {MAX_SWEEPS} residual sweeps (True: one), got {refine!r}")
        self.refine = int(refine)
        self._params = critic.kernel_params(guard, limit_margin, self.refine, steered)
        if self._secondary is not None:
            self._params = (*self._params, self._secondary)
            if posture:
                n_t = len(critic.r)
                trained = critic.costates[self.secondary].reshape(-1, n_t * n_t) if self.costate else \
                    np.zeros((0, n_t * n_t))
                self._params = (*self._params, np.ascontiguousarray(trained))
        self.task_dim = critic.Q.shape[0]
        self._step_shapes = ((6,),) if self.task_dim == 6 else tuple(s for s in self._step_shapes if s != (6,))

    @classmethod
    def default(cls, **kwargs) -> CriticResolver:
        """The shipped positioning-task critic of the arm (`default_critic_path`; posture premises)."""
        return cls(FuzzyCritic.load(default_critic_path(as_arm(kwargs.get("arm")), "position")), **kwargs)

    @classmethod
    def default_pose(cls, **kwargs) -> CriticResolver:
        """The shipped pose-task critic of the arm (`default_critic_path`; posture premises), for 6-D steps."""
        return cls(FuzzyCritic.load(default_critic_path(as_arm(kwargs.get("arm")), "pose")), **kwargs)

    def _shape_error(self, q, e):
        if q.shape == (self.arm.n,) and e.shape in ((3,), (4,), (6,)):
            return (f"critic: this critic solves a {self.task_dim}-D task, the step has {len(e)} entries"
                    f" (3-D/4-D steps need the positioning critic, 6-D steps the pose critic)")
        return super()._shape_error(q, e)

    def _step(self, q, e):
        return self._kernel(q, e, self._arm, *self._params)


class PinvResolver(Resolver):
    name = "pinv"
    _kernels, _secondary_kernels = (kernels.pinv_step,), (kernels.pinv_secondary_step,)

    def _step(self, q, e):
        if self._secondary is None:
            return kernels.pinv_step(q, e, self._arm)
        return kernels.pinv_secondary_step(q, e, self._arm, self._secondary)


class DLSResolver(Resolver):
    name = "dls"
    _kernels, _secondary_kernels = (kernels.dls_step,), (kernels.dls_secondary_step,)

    def __init__(self, arm: ArmModel | None = None, max_step: float = DEFAULT_MAX_STEP, damping: float = 0.01,
                 secondary: str = "none"):
        super().__init__(arm, max_step, secondary)
        self.damping2 = _positive(damping, "damping", self.name, 10.0) ** 2
        if self.damping2 < 1e-12:
            raise ValueError(f"dls: damping must be ≥ 1e-6 (J Jᵀ + δ² I must stay invertible), got {damping!r}")

    def _step(self, q, e):
        if self._secondary is None:
            return kernels.dls_step(q, e, self._arm, self.damping2)
        return kernels.dls_secondary_step(q, e, self._arm, self.damping2, self._secondary)


class LQRResolver(Resolver):
    name = "lqr"
    _kernels = (kernels.admit, kernels.task_jacobian, kernels.finish_step)
    _secondary_kernels = (kernels.admit, kernels.task_jacobian, kernels.finish_secondary_step)

    def __init__(self, arm: ArmModel | None = None, max_step: float = DEFAULT_MAX_STEP, q: float = 10.0,
                 r: float = 1.0, secondary: str = "none"):
        super().__init__(arm, max_step, secondary)
        self.q_weight = _positive(q, "q", self.name, 1e6)
        self.r_weight = _positive(r, "r", self.name, 1e6)

    def _step(self, q, e):
        code, e = kernels.admit(q, e, self._arm)  # the kernels' input check and step cap, before the DARE
        if code != 0:
            return np.zeros(self.arm.n), code
        m = kernels.task_dimension(e)
        jac = kernels.task_jacobian(q, self._arm, m)
        R = self.r_weight * np.eye(jac.shape[1])
        try:
            P = solve_discrete_are(np.eye(m), -jac, self.q_weight * np.eye(m), R)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"lqr: the Riccati equation has no solution at q={q.tolist()} ({exc})") from None
        dq = np.linalg.solve(R + jac.T @ P @ jac, jac.T @ P @ e[:m])
        if self._secondary is None:
            return kernels.finish_step(q, dq, e, self._arm)
        return kernels.finish_secondary_step(q, dq, e, self._arm, self._secondary)


def shipped_critic(path) -> Path:
    """`path` itself, or for a bare file name that is not a file here, the shipped critic of that name
    (data/critic/, e.g. "pose_critic_q10.npz", which the shipped sequences were recorded with)."""
    path = Path(path)
    if not path.exists() and path.name == str(path) and (CRITIC_DIR / path.name).is_file():
        return CRITIC_DIR / path.name
    return path


RESOLVERS = {"critic": CriticResolver, "pinv": PinvResolver, "dls": DLSResolver, "lqr": LQRResolver}
#: The step each task hands the critic: 3-D positions (the paper's), 6-D poses (the visual servo's).
TASK_DIMENSIONS = {"position": 3, "pose": 6}


def tool_rolls(arm: ArmModel) -> bool:
    """Whether the arm's last joint only rolls the tool (it is not a position joint: p = n − 1)."""
    return len(arm.position_joints) == arm.n - 1


def task_joints(arm: ArmModel, task: str) -> int:
    """How many joints a task's step drives: the p position joints, or all n for the pose task."""
    return arm.n if task == "pose" else len(arm.position_joints)


def default_critic_path(arm: ArmModel, task: str = "position") -> Path:
    """The shipped critic of `task` for `arm`: the PowerCube's `DEFAULT_CRITIC` / `DEFAULT_POSE_CRITIC`, another
    arm's CRITIC_DIR/<arm>_posture_critic.npz / <arm>_pose_critic.npz.  ValueError naming the arm and how
    to train one when there is none."""
    if task not in TASK_DIMENSIONS:
        raise ValueError(f"critic task {task!r}: choose one of {', '.join(TASK_DIMENSIONS)}")
    if is_paper_arm(arm):
        return DEFAULT_POSE_CRITIC if task == "pose" else DEFAULT_CRITIC
    path = CRITIC_DIR / f"{arm.name}_{'pose' if task == 'pose' else 'posture'}_critic.npz"
    if not path.is_file():
        raise ValueError(f"no {task} critic is shipped for arm {arm.name!r}: train one with `vservo train --robot "
                         f"{robot_argument(arm)}{' --task pose' if task == 'pose' else ''}` and pass it with "
                         f"--critic, or choose another resolver (pinv, dls, lqr)")
    return path


def critic_step(critic: FuzzyCritic) -> str:
    """The step the critic's file names (settings "step", `CRITIC_STEPS`): "plain" when it names none."""
    return str(critic.settings.get("step", "plain"))


def default_step(arm: ArmModel) -> str:
    """The step `vservo train` records for a critic of `arm`: plain for the PowerCube (its shipped critics and
    figures), steered for any other arm."""
    return "plain" if is_paper_arm(arm) else "steered"


def check_critic_fits(critic: FuzzyCritic, arm: ArmModel) -> None:
    """ValueError unless `critic` can run on `arm`: R has one entry per joint of its task (p position joints
    for a 3-D critic, n for a 6-D one), posture premises name joints of the arm whose first joint turns about
    the base z axis (`check_shoulder_frame`), and a critic that records the arm it was trained for
    (settings "robot") names this one."""
    m, trained_for = critic.Q.shape[0], critic.settings.get("robot")
    task = "pose" if m == 6 else "position"
    if trained_for is not None and str(trained_for) not in (arm.name, str(arm.urdf_path)):
        raise ValueError(f"critic: trained for arm {trained_for!r}, not {arm.name!r}: train one with "
                         f"`vservo train --robot {robot_argument(arm)}`")
    if m not in TASK_DIMENSIONS.values() or len(critic.r) != task_joints(arm, task):
        raise ValueError(f"critic: a {m}-D critic on {len(critic.r)} joints; arm {arm.name!r} has "
                         f"{task_joints(arm, task)} joints for the {task} task: train one with "
                         f"`vservo train --robot {robot_argument(arm)}`")
    if critic.grid.premises == "posture":
        if max(critic.grid.joints) >= arm.n:
            raise ValueError(f"critic: premise joints {[j + 1 for j in critic.grid.joints]} beyond arm "
                             f"{arm.name!r}'s {arm.n} joints")
        check_shoulder_frame(arm)


def load_critic(path=None, task: str = "position", arm: ArmModel | None = None) -> FuzzyCritic:
    """The critic at `path` (a bare shipped name as `shipped_critic` finds it; None: the shipped one for
    `task` and `arm`, `default_critic_path`), refused with a ValueError naming the file unless it solves that
    task's step."""
    if task not in TASK_DIMENSIONS:
        raise ValueError(f"critic task {task!r}: choose one of {', '.join(TASK_DIMENSIONS)}")
    path = shipped_critic(path) if path else default_critic_path(as_arm(arm), task)
    critic = FuzzyCritic.load(path)
    m, need = critic.Q.shape[0], TASK_DIMENSIONS[task]
    if m != need:
        kind = next((k for k, v in TASK_DIMENSIONS.items() if v == m), "other")
        raise ValueError(f"{path}: a {m}-D ({kind}) critic; the {task} task needs a {need}-D ({task}) critic")
    return critic


def make_resolver(name: str, critic_path=None, q_weight: float | None = None, task: str = "position",
                  arm: ArmModel | None = None, **kwargs) -> Resolver:
    """A resolver by name for `arm` (an `ArmModel`, default the PowerCube's); the critic from `critic_path`
    (default: the shipped one for `task`, "position" or "pose", and the arm: `default_critic_path`).

    `q_weight` sets the LQR reference's Q = q·I (`vservo evaluate` passes the critic's, so
    that the two solve the same problem).  Other keywords go to the resolver's class (`secondary`, `max_step`, …).
    """
    if name not in RESOLVERS:
        raise ValueError(f"unknown resolver {name!r}; choose one of {', '.join(RESOLVERS)}")
    arm = as_arm(arm)
    kwargs["arm"] = arm
    if name == "critic":
        return CriticResolver(load_critic(critic_path, task, arm), **kwargs)
    if name == "lqr" and q_weight is not None:
        kwargs.setdefault("q", q_weight)
    return RESOLVERS[name](**kwargs)
