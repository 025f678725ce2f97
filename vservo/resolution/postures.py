"""Start postures and start/goal pairs in the operating region, batched, for any arm model.

Two families, because a critic fuzzified on the tip position x alone meets
several arm postures for one x:

- ``home``: the posture the arm takes when it moves the tip from its home
  posture (`ArmModel.home`) to x, with damped least squares — how a real
  session reaches a start point;
- ``random``: joint angles drawn uniformly within the limits (a joint that only rolls the tool at 0),
  kept when the tip falls inside the region (rejection sampling);
- ``mixed`` (for training a posture critic on what an arm meets): a quarter home-reached, the
  rest random;
- ``envelope`` (the pose task's): the postures the arm takes when it moves the tip from home
  to a *pose*: a position in the box, home's tool orientation turned about the tool axis by up to
  ±`ENVELOPE_ROLL` and tilted by up to `ENVELOPE_TILT` about an axis across it — small and large
  rotations, as an eye-in-hand camera's starts have (rolls are wrist rolls, tilts move every joint).
"""
from __future__ import annotations

import numpy as np

from rigmodel.arm import ArmModel
from rigmodel.kinematics import rotation_exp, rotation_log
from vservo.resolution.arms import as_arm, is_paper_arm
from vservo.resolution.critic import PAPER_REGION

FAMILIES = ("home", "random")
TRAINING_FAMILIES = FAMILIES + ("mixed", "envelope")
ENVELOPE_OFFSET = 0.15              # m per base axis about home's tip position (`envelope_box`)
ENVELOPE_ROLL = np.pi               # rad about the tool axis
ENVELOPE_TILT = np.radians(35.0)    # rad, the largest tilt of the tool axis from home's
MAX_ROUNDS = 200  # sampling rounds before a box no posture of the family reaches is refused


def operating_region(arm: ArmModel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of the tip positions a positioning run works in: the paper's region for the
    PowerCube (`PAPER_REGION`, centred on its home tip position), for another arm the same box
    (0.5 × 0.5 × 0.3 m) centred on that arm's home tip position."""
    arm = as_arm(arm)
    lower, upper = np.array(PAPER_REGION[0]), np.array(PAPER_REGION[1])
    if is_paper_arm(arm):
        return lower, upper
    centre = arm.fk(arm.home)[:3, 3]
    return centre - (upper - lower) / 2, centre + (upper - lower) / 2


def uniform_in_box(rng: np.random.Generator, n: int, lower, upper) -> np.ndarray:
    return rng.uniform(lower, upper, size=(n, 3))


def damped_step(jac: np.ndarray, e: np.ndarray, damping: float, max_step: float) -> np.ndarray:
    """Δθ = Jᵀ (J Jᵀ + δ² I)⁻¹ e per configuration (jac (N, m, n), e (N, m)), scaled down so that no
    joint moves more than max_step."""
    eye = damping ** 2 * np.eye(jac.shape[1])
    step = np.einsum("nji,nj->ni", jac, np.linalg.solve(jac @ jac.transpose(0, 2, 1) + eye, e[..., None])[..., 0])
    peak = np.abs(step).max(axis=1, keepdims=True)
    return step * np.minimum(1.0, max_step / np.maximum(peak, 1e-300))


def reach_from(arm: ArmModel | None, goals: np.ndarray, q_start=None, iterations: int = 60, damping: float = 1e-3,
               max_step: float = 0.2, tol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Batched damped-least-squares reach of tip positions goals (N, 3) on the p position joints from q_start
    (default the arm's home; `damped_step`, clamped to the limits): postures (N, n) and a mask of those
    within tol.  A posture within `SETTLED`·tol stops iterating (`_iterate`).  Set-up only, not a control
    path."""
    arm = as_arm(arm)
    goals = np.atleast_2d(goals)
    q = np.tile(np.asarray(arm.home if q_start is None else q_start, float), (len(goals), 1))
    p = len(arm.position_joints)
    lo, hi = arm.limits.lower[:p], arm.limits.upper[:p]

    def error(q, rows):
        x, jac = arm.position_jacobian_batch(q)
        return goals[rows] - x, jac

    def step(q, e, jac):
        q = q.copy()
        q[:, :p] = np.clip(q[:, :p] + damped_step(jac, e, damping, max_step), lo, hi)
        return q
    return _iterate(q, error, step, iterations, tol)


def reach_pose_from(arm: ArmModel | None, T_goals: np.ndarray, q_start=None, iterations: int = 100,
                    damping: float = 1e-3, max_step: float = 0.2, tol: float = 1e-7) -> tuple[np.ndarray, np.ndarray]:
    """Batched damped-least-squares reach of tip poses T_goals (N, 4, 4) on all n joints from q_start
    (default home), with e = [p_d − p; log(R_d Rᵀ)] and the 6×n Jacobian (`damped_step`, clamped to the
    limits), as `ArmModel.inverse_kinematics` does one at a time: postures (N, n) and a mask of those within
    tol (m and rad).  A posture within `SETTLED`·tol stops iterating (`_iterate`).  Set-up only, not a
    control path."""
    arm = as_arm(arm)
    q = np.tile(np.asarray(arm.home if q_start is None else q_start, float), (len(T_goals), 1))
    lo, hi = arm.limits.lower, arm.limits.upper

    def error(q, rows):
        T, jac = arm.fk_jacobian_batch(q)
        goal = T_goals[rows]
        rot = rotation_log(goal[:, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2))
        return np.concatenate([goal[:, :3, 3] - T[:, :3, 3], rot], axis=1), jac
    return _iterate(q, error, lambda q, e, jac: np.clip(q + damped_step(jac, e, damping, max_step), lo, hi),
                    iterations, tol)


#: A reach's posture whose error is within SETTLED·tol is done: the next damped step (nearly Gauss–Newton at
#: δ = 1e-3) would change it by about that error, far below tol.
SETTLED = 1e-3


def _iterate(q: np.ndarray, error, step, iterations: int, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """q ← step(q, e, J) on the rows still moving, `iterations` times, e, J = error(q, rows): a row whose
    max|e| falls within SETTLED·tol leaves the batch (the rest iterate on alone, the batch shrinking as the
    reach converges); returns q and the mask of rows within tol at the end."""
    rows = np.arange(len(q))
    for _ in range(iterations):
        e, jac = error(q[rows], rows)
        moving = np.abs(e).max(axis=1) > SETTLED * tol
        rows, e, jac = rows[moving], e[moving], jac[moving]
        if not len(rows):
            break
        q[rows] = step(q[rows], e, jac)
    return q, np.abs(error(q, np.arange(len(q)))[0]).max(axis=1) < tol


def envelope_box(arm: ArmModel | None, offset: float = ENVELOPE_OFFSET) -> tuple[np.ndarray, np.ndarray]:
    """The box of the ``envelope`` family's tip positions: home's ± `offset` per base axis."""
    arm = as_arm(arm)
    x_home = arm.fk(arm.home)[:3, 3]
    return x_home - offset, x_home + offset


def envelope_goals(arm: ArmModel | None, rng: np.random.Generator, n: int, lower, upper) -> np.ndarray:
    """Tip poses (n, 4, 4) of the ``envelope`` family: positions uniform in the box, home's
    orientation R_h turned as exp(τ [cos β, sin β, 0]_h) exp(ψ z_h) R_h, ψ uniform in ±ENVELOPE_ROLL, the tilt
    τ with the density of a uniform direction within ENVELOPE_TILT of the tool axis, β uniform."""
    arm = as_arm(arm)
    R_home = arm.fk(arm.home)[:3, :3]
    roll = rng.uniform(-ENVELOPE_ROLL, ENVELOPE_ROLL, size=n)
    tilt = np.arccos(rng.uniform(np.cos(ENVELOPE_TILT), 1.0, size=n))
    beta = rng.uniform(0.0, 2 * np.pi, size=n)
    axis = np.stack([np.cos(beta), np.sin(beta), np.zeros(n)], axis=1) @ R_home.T
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rotation_exp(tilt[:, None] * axis) @ rotation_exp(roll[:, None] * R_home[:, 2]) @ R_home
    T[:, :3, 3] = uniform_in_box(rng, n, lower, upper)
    return T


def sample_postures(arm: ArmModel | None, rng: np.random.Generator, n: int, family: str, lower,
                    upper) -> np.ndarray:
    """n postures (n, joints) whose tip lies in the box [lower, upper], from the given family.

    Sampling runs in rounds (each tries the postures still missing); a box the family reaches
    too rarely is refused (ValueError) after `MAX_ROUNDS` rounds, or after 3 without one hit."""
    if family not in TRAINING_FAMILIES:
        raise ValueError(f"posture family {family!r}: choose one of {', '.join(TRAINING_FAMILIES)}")
    arm = as_arm(arm)
    if n < 1:
        raise ValueError(f"{family} postures: ask for at least one, got n = {n}")
    if family == "mixed":
        home = max(1, n // 4)
        return np.concatenate([sample_postures(arm, rng, home, "home", lower, upper),
                               sample_postures(arm, rng, n - home, "random", lower, upper)]) if n > home else \
            sample_postures(arm, rng, n, "home", lower, upper)
    out = []
    have = 0
    for round_ in range(MAX_ROUNDS + 1):
        if have >= n:
            break
        if round_ == MAX_ROUNDS or (round_ >= 3 and have == 0):
            raise ValueError(f"{family} postures: only {have} of {n} found with the tip in the box "
                             f"{np.round(lower, 4).tolist()} – {np.round(upper, 4).tolist()} m after {round_} "
                             f"rounds (is the box within the arm's reach?)")
        want = n - have
        if family == "home":
            q, ok = reach_from(arm, uniform_in_box(rng, want, lower, upper))
        elif family == "envelope":
            q, ok = reach_pose_from(arm, envelope_goals(arm, rng, want, lower, upper))
        else:
            q = rng.uniform(arm.limits.lower, arm.limits.upper, size=(8 * want + 64, arm.n))
            q[:, len(arm.position_joints):] = 0.0
            x, _ = arm.position_jacobian_batch(q)
            ok = np.all((x >= lower) & (x <= upper), axis=1)
        out.append(q[ok][:want])
        have += len(out[-1])
    return np.concatenate(out)[:n]


def sample_pairs(arm: ArmModel | None, rng: np.random.Generator, n: int, family: str, lower, upper):
    """(q_start (n, joints), x_goal (n, 3)): start postures of a family, goals uniform in the box."""
    return sample_postures(arm, rng, n, family, lower, upper), uniform_in_box(rng, n, lower, upper)
