"""Secondary objectives in the null space of the task: `--secondary none|limits|manipulability|posture`.

A redundant arm reaches a Cartesian step with a family of joint steps; a secondary objective h(q) picks
among them by adding a joint motion that leaves the task's step unchanged:

    Δθ = Δθ_task + N z,   z = −k ∇h(q)   (N z capped, then the shared tail: step cap, clamp, backtracking)

over the task's joints (the p position joints of a 3-D step, all n of a pose step).  The objectives:

- limits: h = ½ Σ_i δ_i², δ_i = max(0, b_i⁻ − q_i) + max(0, q_i − b_i⁺) (rad), the depth of q_i into a band
  of width ρ (q_max,i − q_min,i) inside each limit, b_i⁻ = q_min,i + ρ r_i, b_i⁺ = q_max,i − ρ r_i
  (ρ = `BAND`): zero in the middle of the range, C¹ at the band's edge, so that, after Marey & Chaumette
  (2010) and ViSP's joint-limit avoidance, only joints near a limit are pushed; ∇h_i = ±δ_i.  (ViSP's large
  projection operator and its tuned gain are not reproduced: the activation band is.)
- manipulability: h = −w(q), w = √det(J Jᵀ) of the task Jacobian (Yoshikawa), its gradient analytic:
  w = Π_j σ_j, ∂σ_j/∂q_k = u_jᵀ (∂J/∂q_k) v_j (`vservo.resolution.null_space`); the step is taken along
  −∇h/|h| = ∇ log w, so that its gain does not depend on the arm's size (w is in m³).
- posture: h = ½ ‖q − q_home‖² (the model's `home`), ∇h = q − q_home.

N is each method's own: the exact projector I − J⁺J (SVD, rank-tolerant) for pinv, DLS and LQR, so J N z = 0;
for the critic, which takes no pseudo-inverse, its own approximate inverse N_c = I − R⁻¹ Jᵀ Λ J, Λ x the
critic's costate of a step x with `CRITIC_SWEEPS` residual sweeps (`vservo.resolution.kernels._critic_null_step`),
whose J N_c z is the critic's one-step error ε^(sweeps + 1) applied to J z (‖ε‖ ≈ 0.6 at the PowerCube's home
for the shipped pose critic without a sweep, 0.13 with one, 0.013 with three).  That leak into the task,
J N_c z, is known exactly (products only), and the critic's null-space motion is scaled so that it stays within
`CRITIC_LEAK` per step (where the critic is far from its training, ε ≥ 1, it then moves little).

Gains (`GAINS`, k of z = −k∇h): limits 0.5 (half a joint's depth into the band per step), manipulability 0.5
(z = 0.5 ∇ log w; at 0.05 the PowerCube's pose task, whose one null direction holds little of ∇ log w, moved
~1e-5 rad per step), posture 0.1 (a tenth of the way home per step).  The null-space motion N z
is then scaled to at most `NULL_FRACTION` of the resolver's step cap on any joint (0.01 rad at the default cap
0.5 rad, 0.1 rad/s at the servo's dt = 0.1 s): far from the objective's optimum it moves at that pace, near it
in proportion to ∇h, and its second-order effect on the tip (J N z = 0 to first order only) stays below
~25 µm per step on a 0.5 m arm, which the next step removes.  Whatever the objective, the null-space motion
never carries a joint into the band of the limits objective (ρ of its range from a limit) nor further into
it (`vservo.resolution.null_space.cap_null_motion`): without that, manipulability drives the PowerCube's θ3 into
its limit on a circular task, where the clamp then breaks the task.
"""
from __future__ import annotations

import numpy as np

from rigmodel.arm import ArmModel

#: The objectives, by name, and their code in the packed parameters (`pack_secondary`).
OBJECTIVES = {"none": 0, "limits": 1, "manipulability": 2, "posture": 3}
NAMES = tuple(OBJECTIVES)
#: k of z = −k ∇h, per objective (module doc).
GAINS = {"limits": 0.5, "manipulability": 0.5, "posture": 0.1}
#: The activation band of the limits objective, as a fraction ρ of each joint's range.
BAND = 0.1
#: rad per step: how far the null-space motion may still move a joint in the band toward its limit (rounding).
BAND_CREEP = 1e-9
#: The largest null-space motion per joint, as a fraction of the resolver's step cap.
NULL_FRACTION = 0.02
#: Residual sweeps of the critic's null-space term (`CRITIC_SWEEPS` ≥ the shipped critics' one).
CRITIC_SWEEPS = 3
#: The largest task-space leak ‖J N_c z‖ of the critic's null-space motion per step (m, and rad for a pose step
#: at ρ = 1 m/rad): the exact projector's second-order term, ~25 µm.
CRITIC_LEAK = 2.5e-5
#: Where q_home starts in the packed parameters (`pack_secondary`).
HOME = 6
#: w below which ∇ log w is taken as ∇w / W_FLOOR (at a singularity of the task Jacobian).
W_FLOOR = 1e-9


def check_secondary(name, what: str) -> str:
    """`name` if it names an objective (`NAMES`); ValueError naming `what` and the choices otherwise."""
    if not isinstance(name, str) or name not in OBJECTIVES:
        raise ValueError(f"{what}: secondary {name!r}: choose one of {', '.join(NAMES)}")
    return name


def pack_secondary(name: str, arm: ArmModel, max_step: float, trained: bool = False) -> np.ndarray | None:
    """The kernels' parameters of objective `name` on `arm`: [code, k, null cap (rad), ρ, critic sweeps,
    critic leak, q_home (n)]; None for "none" (the kernels' path of today, compiled without the term).
    k is `GAINS`'s, or 1 for a critic's `trained` costate (z = −∇h, which its costate turns into the step)."""
    if OBJECTIVES[name] == 0:
        return None
    gain = 1.0 if trained else GAINS[name]
    head = [OBJECTIVES[name], gain, NULL_FRACTION * max_step, BAND, CRITIC_SWEEPS, CRITIC_LEAK]  # HOME long
    return np.concatenate([head, arm.home])
