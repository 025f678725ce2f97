"""The T-S fuzzy critic of the paper (section III): model, Riccati start, save/load.

Two premise spaces, one consequent form (a local linear costate per rule):

- the paper's (`FuzzyGrid`): IF x is F_x^a AND y is F_y^b AND z is F_z^c THEN λ̂(k+1) = W_i e(k),
  fuzzified on the current flange position x with Gaussian membership functions on an evenly
  spaced grid over the operating region;
- posture-aware (`PostureGrid`): IF θ2 is F^a AND … AND θ6 is F^e THEN λ̂_s(k+1) = W_i e_s(k),
  fuzzified on the arm's configuration with triangular memberships (2^D rules fire), the
  consequents in the shoulder frame that turns with θ1 (e_s = R_z(θ1)ᵀ e, λ̂ = R_z(θ1) λ̂_s):
  J(θ) = R_z(θ1) J(0, θ2, …), so one rule serves every base rotation.  Unlike postures at one
  flange position get their own rules.

The critic's output is the normalised fuzzy average (eq. 12)

    λ̂(k+1) = Σ_i μ̄_i W_i e(k),   μ̄_i = μ_i / Σ_l μ_l,  μ_i = Π_j μ_j^i,

and the control is u = Δθ = R⁻¹ Jᵀ λ̂ (eq. 13, with B = −J in eq. 7).

For the positioning dynamics e(k+1) = e(k) − J Δθ (A = I, B = −J), the optimal
linear critic at a fixed Jacobian is eq. (10): W = (I + P B R⁻¹ Bᵀ)⁻¹ P A with P
from the discrete algebraic Riccati equation.  The paper's critic starts every W_i there at
one reference Jacobian; a posture critic starts each W_i there at its own rule's posture.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are

from vservo.outputs.safe_io import load_npz, loads_json
from vservo.resolution.arms import as_arm
from vservo.resolution.sparse_fit import SAMPLE_CHUNK, NormalBlocks, ridge_cg

#: How a critic forms its step from λ̂ = W̄ e (`vservo.resolution.kernels._sweeps`), as its file names it
#: (settings "step", written by `vservo train`; a file that names none is "plain"):
#: - plain: one residual sweep for a posture critic (none for the paper's), then the limit-aware R — the
#:   PowerCube's shipped critics;
#: - steered: the limit-aware R (step-relative) first, then `vservo.resolution.resolver.STEERED_SWEEPS`
#:   minimal-residual sweeps on the plant with that R, so the other joints take up what a joint near its
#:   limit cannot do.
CRITIC_STEPS = ("plain", "steered")

#: The paper's operating region, metres (section IV).
PAPER_REGION = ((0.2, -0.25, 0.0), (0.7, 0.25, 0.3))
FORMAT_VERSION = 2               # 2 adds the posture premises; version 1 files (position premises) still load
#: A fuzzified region lies within ±this many metres of the base (the arm reaches ~1.25 m).
MAX_REGION = 10.0
#: The compiled step forms g_k ∝ A^k C_k (`vservo.resolution.kernels._critic_step`); its largest exponent is
#: Z(Z − 1)/w² (Z zones, width w), kept below this so that nothing overflows (e^600 ≈ 1e260).
MAX_MEMBERSHIP_EXPONENT = 600.0
#: A critic file holds at most this many bytes (a 12-zone pose critic is 0.5 MB).
MAX_CRITIC_BYTES = 16 * 1024 * 1024
CRITIC_FILE = "a vservo critic file (.npz written by `vservo train`)"
#: The secondary objectives a posture critic can hold a trained costate of (`vservo.resolution.costate`), each
#: in the file's field COSTATE_FIELD + name.
COSTATE_OBJECTIVES = ("limits", "manipulability", "posture")
COSTATE_FIELD = "costate_"


def riccati_weights(jac: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(W, P) of eq. (10) for e(k+1) = e(k) − J u: W = (I + P J R⁻¹ Jᵀ)⁻¹ P.

    P solves the DARE with A = I, B = −J.  (Training-time only: the control path
    never forms an inverse.)
    """
    m = jac.shape[0]
    P = solve_discrete_are(np.eye(m), -jac, Q, R)
    G = jac @ np.linalg.solve(R, jac.T)
    return np.linalg.solve(np.eye(m) + P @ G, P), P


def isotropic_riccati_weights(jac: np.ndarray, q: float, r: float, g_floor: float = 1e-3) -> np.ndarray:
    """Eq. (10)'s W for Jacobians (N, m, n) with Q = q·I and R = r·I, in closed form: (N, m, m).

    With A = I these weights make the DARE diagonal in the eigenbasis of G = J Jᵀ/r = U diag(g) Uᵀ:
    each p solves p = q + p − p²g/(1 + pg), i.e. g p² − q g p − q = 0, so
    p = (q g + √(q²g² + 4 q g))/(2g) and W = U diag(p/(1 + p g)) Uᵀ.  The eigenvalues are floored at
    `g_floor` (m²/rad²), where J loses rank and the exact W grows as √(q/g): the start stays bounded.
    """
    g, U = np.linalg.eigh(jac @ np.swapaxes(jac, -1, -2) / r)
    g = np.maximum(g, g_floor)
    p = (q * g + np.sqrt(q * q * g * g + 4.0 * q * g)) / (2.0 * g)
    return (U * (p / (1.0 + p * g))[..., None, :]) @ np.swapaxes(U, -1, -2)


def shoulder_rotations(theta1: np.ndarray, m: int) -> np.ndarray:
    """R_z(θ1) per posture (N, m, m): block-diagonal for a pose task (m = 6) [position; rotation]."""
    c, s = np.cos(theta1), np.sin(theta1)
    out = np.zeros((len(theta1), m, m))
    for b in range(0, m, 3):
        out[:, b, b], out[:, b, b + 1], out[:, b + 1, b], out[:, b + 1, b + 1] = c, -s, s, c
        out[:, b + 2, b + 2] = 1.0
    return out


@dataclass
class FuzzyGrid:
    """Gaussian membership functions on an evenly spaced grid over a box.

    Zone centres c_j,k = lower_j + k s_j (k = 0..Z_j − 1, s_j the spacing) and width
    σ_j = width · s_j.  The default width 0.5 makes the two neighbouring zones
    prominent at each point: midway between two centres both weigh e^{−1/2} ≈ 0.61,
    the next ones e^{−4.5} ≈ 0.011.
    """

    lower: np.ndarray = field(default_factory=lambda: np.array(PAPER_REGION[0]))
    upper: np.ndarray = field(default_factory=lambda: np.array(PAPER_REGION[1]))
    zones: tuple[int, int, int] = (5, 5, 5)
    width: float = 0.5
    premises = "position"
    shoulder_frame = False

    def __post_init__(self):
        try:
            self.lower = np.asarray(self.lower, float).reshape(3)
            self.upper = np.asarray(self.upper, float).reshape(3)
            zones = np.broadcast_to(np.asarray(self.zones, float), (3,))
            self.width = float(self.width)
        except (TypeError, ValueError):
            raise ValueError("fuzzy grid: lower and upper must be 3 numbers, zones 1 or 3 integers, "
                             "width a number") from None
        for name, v in (("lower", self.lower), ("upper", self.upper)):
            if not np.all(np.isfinite(v) & (np.abs(v) <= MAX_REGION)):
                raise ValueError(f"fuzzy grid: {name} {v.tolist()} must be finite, within ±{MAX_REGION} m")
        if not np.all(self.upper > self.lower):
            raise ValueError(f"fuzzy grid: upper {self.upper} must exceed lower {self.lower} on every axis")
        if not np.all(np.isfinite(zones) & (zones == np.round(zones)) & (zones >= 2)):
            raise ValueError(f"fuzzy grid: zones must be whole numbers ≥ 2 per axis, got {zones.tolist()}")
        self.zones = tuple(int(z) for z in zones)
        if not (np.isfinite(self.width) and 0 < self.width <= 10):
            raise ValueError(f"fuzzy grid: width must be in (0, 10] spacings, got {self.width}")
        if max(self.zones) > self.max_zones(self.width):
            raise ValueError(f"fuzzy grid: {max(self.zones)} zones on an axis with width {self.width:g}: at most "
                             f"{self.max_zones(self.width)} (Z(Z − 1)/width² ≤ {MAX_MEMBERSHIP_EXPONENT:g}, "
                             f"so that the compiled memberships cannot overflow)")

    @staticmethod
    def max_zones(width: float = 0.5) -> int:
        """The most zones per axis for a membership width: Z(Z − 1)/w² ≤ MAX_MEMBERSHIP_EXPONENT."""
        bound = MAX_MEMBERSHIP_EXPONENT * width * width
        return int((1 + np.sqrt(1 + 4 * bound)) / 2)

    @property
    def spacing(self) -> np.ndarray:
        return (self.upper - self.lower) / (np.array(self.zones) - 1)

    @property
    def sigma(self) -> np.ndarray:
        return self.width * self.spacing

    @property
    def n_rules(self) -> int:
        return int(np.prod(self.zones))

    @property
    def firing(self) -> int:
        """Rules that fire at a point: every one (Gaussian memberships)."""
        return self.n_rules

    n_premises = 3  # x, y, z

    def centers(self, axis: int) -> np.ndarray:
        return self.lower[axis] + self.spacing[axis] * np.arange(self.zones[axis])

    def memberships(self, X: np.ndarray) -> np.ndarray:
        """Normalised rule weights μ̄ for positions X (N, 3): (N, n_rules), rows sum to 1.

        Positions are clipped to the region grown by one spacing (as the
        compiled single-step path does), so weights never underflow.
        """
        X = np.clip(np.atleast_2d(X), self.lower - self.spacing, self.upper + self.spacing)
        per_axis = []
        for j in range(3):
            d = (X[:, j:j + 1] - self.centers(j)) / self.sigma[j]
            g = np.exp(-0.5 * d * d)
            per_axis.append(g / g.sum(axis=1, keepdims=True))
        gx, gy, gz = per_axis
        return (gx[:, :, None, None] * gy[:, None, :, None] * gz[:, None, None, :]).reshape(len(X), -1)

    def active(self, q: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The firing rules and their weights (idx, μ̄), both (N, K): every rule fires here (K = n_rules)."""
        mu = self.memberships(x)
        return np.broadcast_to(np.arange(self.n_rules), mu.shape), mu


#: The posture premises by default: θ2..θ6 (θ1 is the shoulder frame, θ7 does not move the flange).
POSTURE_JOINTS = (1, 2, 3, 4, 5)
#: Zones per premise joint by default: 5 for the shoulder and wrist pivots θ2, θ6 (±115°), 7 for the
#: rolls θ3, θ5 (±160°) and the elbow θ4 (measured: 76.1 % of random-posture pairs within 0.5 mm against
#: 74.5 % with 5 elbow zones, on the same 2 000 pairs).
POSTURE_ZONES = (5, 7, 7, 7, 5)
MAX_POSTURE_RULES = 200_000
#: Zones of a premise joint chosen from the model (`premise_zones`): the first and last premise (shoulder and
#: wrist pivots) and the inner ones (rolls and elbow), as the PowerCube's measured `POSTURE_ZONES`.
OUTER_ZONES, INNER_ZONES = 5, 7


def premise_joints(arm) -> tuple[int, ...]:
    """The joints (0-based) whose angles shape the task Jacobians in the shoulder frame: θ2..θ_p, p the
    position joints (`ArmModel.position_joints`).  θ1 is the shoulder frame's turn (J(θ) = R_z(θ1) J(0, θ2, …)
    when θ1 turns about the base z axis, `check_shoulder_frame`); a last joint that only rolls the tool
    changes neither J_v nor J_ω in base axes.  The PowerCube's: θ2..θ6, `POSTURE_JOINTS`."""
    return tuple(range(1, len(as_arm(arm).position_joints)))


def premise_zones(arm, task: str = "position") -> tuple[int, ...]:
    """Zones per premise joint: for the position task `OUTER_ZONES` on the first and last premise and
    `INNER_ZONES` between (the PowerCube's `POSTURE_ZONES`); for the pose task `OUTER_ZONES` on each."""
    d = len(premise_joints(arm))
    if task == "pose":
        return (OUTER_ZONES,) * d
    return (OUTER_ZONES,) + (INNER_ZONES,) * (d - 2) + (OUTER_ZONES,)


def check_shoulder_frame(arm) -> None:
    """ValueError unless the arm's first joint turns about the base +z axis, which the posture critic's
    shoulder-frame consequents (R_z(θ1)) assume."""
    arm = as_arm(arm)
    axis = arm.origins[0, :3, :3] @ arm.axes[0]
    if not np.allclose(axis, (0.0, 0.0, 1.0), rtol=0.0, atol=1e-9):
        raise ValueError(f"arm {arm.name!r}: its first joint turns about {np.round(axis, 6).tolist()} in the base "
                         "frame; the posture critic's shoulder frame needs it to turn about the base +z axis")


@dataclass
class PostureGrid:
    """Triangular memberships over selected joint angles: a fuzzy partition with 2^D rules firing.

    Axis j has knots t_0 < … < t_{Z−1} (Z ≥ 2) over joint `joints[j]`;
    μ_k(θ) = max(0, 1 − |θ − t_k| / (t_{k±1} − t_k)) on the side θ lies, so Σ_k μ_k = 1
    (Ruspini) and μ̄ = Π_j μ_j needs no normalisation.  θ is clipped to [t_0, t_{Z−1}].
    Rule r = Σ_j k_j · stride_j (row-major over the axes).
    """

    knots: tuple
    joints: tuple = POSTURE_JOINTS
    premises = "posture"
    shoulder_frame = True

    def __post_init__(self):
        try:
            self.joints = tuple(int(j) for j in self.joints)
            self.knots = tuple(np.asarray(k, float).reshape(-1) for k in self.knots)
        except (TypeError, ValueError):
            raise ValueError("posture grid: joints must be integers and knots sequences of numbers") from None
        if not 1 <= len(self.joints) <= 6 or len(self.knots) != len(self.joints):
            raise ValueError(f"posture grid: 1 to 6 premise joints, one knot vector each; got joints "
                             f"{list(self.joints)} and {len(self.knots)} knot vectors")
        if sorted(set(self.joints)) != list(self.joints) or not all(1 <= j for j in self.joints):
            raise ValueError(f"posture grid: premise joints must be distinct, increasing, from θ2 on "
                             f"(indices ≥ 1; θ1 turns the shoulder frame), got {list(self.joints)}")
        for j, k in zip(self.joints, self.knots):
            if len(k) < 2 or not np.all(np.isfinite(k)) or not np.all(np.diff(k) > 0) or np.abs(k).max() > 2 * np.pi:
                raise ValueError(f"posture grid: knots of θ{j + 1} must be ≥ 2 finite, increasing angles within "
                                 f"±2π rad, got {np.round(k, 4).tolist()}")
        if self.n_rules > MAX_POSTURE_RULES:
            raise ValueError(f"posture grid: {self.n_rules:,} rules, more than the {MAX_POSTURE_RULES:,} allowed")

    @classmethod
    def uniform(cls, lower, upper, zones=POSTURE_ZONES, joints=POSTURE_JOINTS) -> PostureGrid:
        """Evenly spaced knots over [lower_j, upper_j] (usually the joint limits) of each premise joint."""
        zones = np.broadcast_to(np.asarray(zones), (len(joints),))
        if not np.all((zones == np.round(zones)) & (zones >= 2)):
            raise ValueError(f"posture grid: zones must be whole numbers ≥ 2 per axis, got {zones.tolist()}")
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        return cls(tuple(np.linspace(lower[j], upper[j], int(z)) for j, z in zip(joints, zones)), joints)

    @classmethod
    def from_postures(cls, postures, lower, upper, zones=POSTURE_ZONES, joints=POSTURE_JOINTS) -> PostureGrid:
        """Knots placed where the postures are: the inner knots of each premise joint at the quantiles
        k/(Z − 1) of its angles over `postures`, the outer ones at [lower_j, upper_j] (the joint limits)."""
        zones = np.broadcast_to(np.asarray(zones), (len(joints),))
        postures, lower, upper = np.atleast_2d(postures), np.asarray(lower, float), np.asarray(upper, float)
        knots = []
        for j, z in zip(joints, zones):
            k = np.quantile(np.clip(postures[:, j], lower[j], upper[j]), np.linspace(0.0, 1.0, int(z)))
            k[0], k[-1] = lower[j], upper[j]
            knots.append(k)
        return cls(tuple(knots), joints)

    @property
    def zones(self) -> tuple:
        return tuple(len(k) for k in self.knots)

    @property
    def n_rules(self) -> int:
        return int(np.prod(self.zones))

    @property
    def firing(self) -> int:
        """Rules that fire at a point: 2^D (two triangles per premise)."""
        return 2 ** len(self.joints)

    @property
    def n_premises(self) -> int:
        return len(self.joints)

    @property
    def strides(self) -> np.ndarray:
        return np.cumprod((1,) + self.zones[:0:-1])[::-1]

    def centers(self) -> np.ndarray:
        """Each rule's premise point (n_rules, D): the knots it peaks at."""
        return np.stack(np.meshgrid(*self.knots, indexing="ij"), axis=-1).reshape(-1, len(self.knots))

    def active(self, q: np.ndarray, x: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The 2^D firing rules (idx) and weights μ̄ for postures q (N, n), both (N, 2^D); rows of μ̄ sum to 1."""
        q = np.atleast_2d(q)
        idx = np.zeros((len(q), 1), dtype=np.int64)
        w = np.ones((len(q), 1))
        for knots, joint, stride in zip(self.knots, self.joints, self.strides):
            theta = np.clip(q[:, joint], knots[0], knots[-1])
            k = np.clip(np.searchsorted(knots, theta, side="right") - 1, 0, len(knots) - 2)
            t = ((theta - knots[k]) / (knots[k + 1] - knots[k]))[:, None]
            idx = np.concatenate([idx + (k * stride)[:, None], idx + ((k + 1) * stride)[:, None]], axis=1)
            w = np.concatenate([w * (1.0 - t), w * t], axis=1)
        return idx, w


@dataclass
class FuzzyCritic:
    """W_i for every rule of a `FuzzyGrid` or `PostureGrid`, with the cost weights Q (m×m) and R = diag(r)."""

    grid: FuzzyGrid | PostureGrid
    weights: np.ndarray          # (n_rules, m, m)
    Q: np.ndarray                # (m, m)
    r: np.ndarray                # (n_joints,) diagonal of R
    settings: dict = field(default_factory=dict)
    #: The trained costates of secondary objectives, by name (`vservo.resolution.costate`): V_r (n_rules, n, n),
    #: λ̂_θ = Σ_r μ̄_r V_r ∇h(θ) over the task's n joints; a posture critic only.
    costates: dict = field(default_factory=dict)

    def __post_init__(self):
        try:
            self.weights = np.asarray(self.weights, float)
            self.Q = np.asarray(self.Q, float)
            self.r = np.asarray(self.r, float)
        except (TypeError, ValueError):
            raise ValueError("critic: weights, Q and r must be arrays of numbers") from None
        if self.Q.ndim != 2 or self.Q.shape[0] != self.Q.shape[1] or self.r.ndim != 1:
            raise ValueError(f"critic: Q must be square and r a vector, got shapes {self.Q.shape} and {self.r.shape}")
        m = self.Q.shape[0]
        if self.weights.shape != (self.grid.n_rules, m, m):
            raise ValueError(f"critic weights: shape {self.weights.shape}, expected {(self.grid.n_rules, m, m)}")
        for name, value in (("weights", self.weights), ("Q", self.Q), ("R", self.r)):
            if not np.all(np.isfinite(value)):
                raise ValueError(f"critic: {name} has NaN or infinite entries")
        if not np.all(self.r > 0):
            raise ValueError(f"critic: R must be positive definite (every r_i > 0), got r = {self.r.tolist()}")
        if not np.allclose(self.Q, self.Q.T, rtol=1e-12, atol=0.0):
            raise ValueError(f"critic: Q must be symmetric positive definite; it is not symmetric: {self.Q.tolist()}")
        if np.linalg.eigvalsh(self.Q).min() <= 0:
            raise ValueError(f"critic: Q must be symmetric positive definite, got eigenvalues "
                             f"{np.round(np.linalg.eigvalsh(self.Q), 6).tolist()}")
        self.costates = {name: self._checked_costate(name, v) for name, v in dict(self.costates).items()}

    def _checked_costate(self, name, value) -> np.ndarray:
        """The costate of objective `name` as an array (n_rules, n, n); ValueError naming it otherwise."""
        if name not in COSTATE_OBJECTIVES:
            raise ValueError(f"critic: costate {name!r}: a secondary objective has one of "
                             f"{', '.join(COSTATE_OBJECTIVES)}")
        if self.grid.premises != "posture":
            raise ValueError(f"critic: costate {name!r}: only a posture critic has one (the paper's premises, the "
                             "flange position, cannot tell the postures of one position apart)")
        try:
            value = np.asarray(value, float)
        except (TypeError, ValueError):
            raise ValueError(f"critic: costate {name!r} must be an array of numbers") from None
        n = self.r.shape[0]
        if value.shape != (self.grid.n_rules, n, n):
            raise ValueError(f"critic: costate {name!r} has shape {value.shape}, expected {(self.grid.n_rules, n, n)}")
        if not np.all(np.isfinite(value)):
            raise ValueError(f"critic: costate {name!r} has NaN or infinite entries")
        return value

    # ---------------------------------------------------------------- build
    @classmethod
    def from_riccati(cls, jac_ref: np.ndarray, grid: FuzzyGrid | None = None, q: float = 10.0,
                     r: float = 1.0, settings: dict | None = None) -> FuzzyCritic:
        """Every W_i = eq. (10)'s W at the reference Jacobian (the paper's initialisation)."""
        grid = grid or FuzzyGrid()
        m, n = jac_ref.shape
        Q, R = q * np.eye(m), r * np.eye(n)
        W, _ = riccati_weights(jac_ref, Q, R)
        return cls(grid, np.broadcast_to(W, (grid.n_rules, m, m)).copy(), Q, np.full(n, r), dict(settings or {}))

    @classmethod
    def from_riccati_nodes(cls, arm, grid: PostureGrid, task: str = "position", q: float = 1000.0,
                           r: float = 1.0, settings: dict | None = None) -> FuzzyCritic:
        """A posture critic whose every W_i is eq. (10)'s W at its own rule's posture (θ1 = 0, so the
        shoulder frame is the base frame there; joints that are not premises at 0), in closed form
        (`isotropic_riccati_weights`).  The arm's first joint must turn about the base z axis
        (`check_shoulder_frame`)."""
        arm = as_arm(arm)
        check_shoulder_frame(arm)
        postures = np.zeros((grid.n_rules, arm.n))
        postures[:, list(grid.joints)] = grid.centers()
        if task == "position":
            jac = arm.position_jacobian_batch(postures)[1]
        elif task == "pose":
            jac = arm.jacobian_batch(postures)
        else:
            raise ValueError(f"critic task {task!r}: choose position or pose")
        m, n = jac.shape[1:]
        W = isotropic_riccati_weights(jac, q, r)
        return cls(grid, W, q * np.eye(m), np.full(n, float(r)), {"task": task, **(settings or {})})

    def fit_riccati(self, arm, postures: np.ndarray, iterations: int = 60, ridge: float = 1e-4,
                    chunk: int = SAMPLE_CHUNK) -> float:
        """Project eq. (10) onto the posture critic in the metric of the step it makes: over `postures`
        (N, n), min Σ_n ‖G_n (W̄_n − W*_n)‖²_F with G = J_s R⁻¹ J_sᵀ and W* = eq. (10)'s W at J_s, J_s the
        Jacobian in the shoulder frame (θ1 = 0), so the one-step error e(k+1) = (I − G W̄) e(k) of the
        fitted critic is that of the Riccati solution's as nearly as the rules allow; ridge-regularised
        towards the current weights (`vservo.resolution.sparse_fit.ridge_cg`).  Posture n's rows of the
        regressor are μ̄_nᵀ ⊗ G_n; their normal equations are accumulated `chunk` postures at a time
        (`vservo.resolution.sparse_fit.NormalBlocks`), so the fit's memory does not grow with N.  In place;
        returns the relative residual ‖G (W̄ − W*)‖/‖G W*‖ over the postures."""
        if self.grid.premises != "posture":
            raise ValueError("fit_riccati: a posture critic only (the paper's critic starts at one Jacobian)")
        m, arm, grid = self.Q.shape[0], as_arm(arm), self.grid
        if not (np.allclose(self.Q, self.Q[0, 0] * np.eye(m)) and np.allclose(self.r, self.r[0])):
            raise ValueError("fit_riccati: the closed-form Riccati solution needs Q = q·I and R = r·I")
        q, r = float(self.Q[0, 0]), float(self.r[0])
        normal = NormalBlocks(grid.zones, grid.strides, m, m)
        postures = np.asarray(postures, dtype=float)
        for start in range(0, len(postures), chunk):
            q0 = postures[start:start + chunk].copy()
            q0[:, 0] = 0.0
            jac = arm.position_jacobian_batch(q0)[1] if m == 3 else arm.jacobian_batch(q0)
            gram = jac @ np.swapaxes(jac, 1, 2) / r
            normal.add(*grid.active(q0), gram, gram @ isotropic_riccati_weights(jac, q, r))
        x_old = self.weights                                 # x[rule, b, c] = W_rule[b, c]
        step = ridge_cg(normal.normal, normal.diagonal(), normal.rhs - normal.normal(x_old), ridge, iterations)
        self.weights = x_old + step
        return float(np.sqrt(normal.residual2(self.weights) / normal.target2))

    # ------------------------------------------------------------- evaluate
    def mixed_weights(self, idx: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """W̄ = Σ_i μ̄_i W_i over the firing rules (`grid.active`): (N, m, m), in the consequents' frame."""
        m = self.Q.shape[0]
        if self.grid.premises == "position":
            return (mu @ self.weights.reshape(self.grid.n_rules, m * m)).reshape(-1, m, m)
        return np.einsum("nk,nkij->nij", mu, self.weights[idx])

    def base_weights(self, q: np.ndarray, active: tuple) -> np.ndarray:
        """W̄ in the base frame (N, m, m): R_z(θ1) W̄_s R_z(θ1)ᵀ for shoulder-frame consequents."""
        mixed = self.mixed_weights(*active)
        if not self.grid.shoulder_frame:
            return mixed
        rot = shoulder_rotations(np.atleast_2d(q)[:, 0], self.Q.shape[0])
        return rot @ mixed @ np.swapaxes(rot, 1, 2)

    def costate_batch(self, q: np.ndarray, x: np.ndarray, E: np.ndarray, active: tuple | None = None) -> np.ndarray:
        """λ̂ = Σ_i μ̄_i W_i e (base frame) for N postures q (N, n), tip positions x (N, 3; a posture critic
        ignores them: None will do) and errors E (N, m)."""
        active = self.grid.active(q, x) if active is None else active
        return np.einsum("nij,nj->ni", self.base_weights(q, active), E)

    def kernel_params(self, guard: bool, limit_margin: float = 0.0, refine: int = 0, steered: bool = False) -> tuple:
        """The packed arguments of the compiled step: (params,) for `vservo.resolution.kernels.critic_step` (paper
        grid), (head, weights) for `vservo.resolution.kernels.posture_critic_step` (layouts documented in their
        bodies, `_critic_step`, `_posture_critic_step`);
        `refine` residual sweeps (True: one), plain or `steered` (`vservo.resolution.kernels._sweeps`)."""
        m, n = self.Q.shape[0], self.r.shape[0]
        if m not in (3, 6):
            raise ValueError(f"critic task {m}-D on {n} joints: the compiled step serves the positioning "
                             "task (3-D on the arm's position joints) and the pose task (6-D on all its joints)")
        g = self.grid
        if g.premises == "posture":
            d = len(g.joints)
            head = np.zeros((d + 1, max(3 + max(g.zones), 6 + n)))
            for j, (knots, joint, stride) in enumerate(zip(g.knots, g.joints, g.strides)):
                head[j, :3] = (len(knots), joint, stride)
                head[j, 3:3 + len(knots)] = knots
            head[d, :6] = (1.0 if guard else 0.0, limit_margin, m, d, int(refine), 1.0 if steered else 0.0)
            head[d, 6:6 + n] = 1.0 / self.r
            return head, np.ascontiguousarray(self.weights.reshape(g.n_rules, m * m))
        params = np.zeros((4 + m * m, max(5 + max(g.zones), 5 + n, g.n_rules)))
        s, sig = g.spacing, g.sigma
        for j in range(3):
            k = np.arange(g.zones[j])
            params[j, :5] = (g.zones[j], g.lower[j], s[j] / sig[j] ** 2, g.lower[j] - s[j], g.upper[j] + s[j])
            params[j, 5:5 + g.zones[j]] = np.exp(-(k * s[j]) ** 2 / (2 * sig[j] ** 2))
        params[3, :3] = (1.0 if guard else 0.0, limit_margin, m)
        params[3, 3:3 + n] = 1.0 / self.r
        params[3, 3 + n:5 + n] = (int(refine), 1.0 if steered else 0.0)
        params[4:, :g.n_rules] = self.weights.reshape(g.n_rules, m * m).T
        return (params,)

    # --------------------------------------------------------------- files
    def save(self, path) -> None:
        """Write an .npz with everything needed to use the critic (format version 2: the premises are
        "position" — lower, upper, zones, width — or "posture" — joints, zones, knots padded to the
        longest axis)."""
        g = self.grid
        common = dict(format_version=FORMAT_VERSION, kind="vservo-fuzzy-critic", premises=g.premises,
                      zones=np.array(g.zones), weights=self.weights, Q=self.Q, r=self.r,
                      settings=json.dumps(self.settings),
                      **{COSTATE_FIELD + name: v for name, v in self.costates.items()})
        if g.premises == "posture":
            knots = np.zeros((len(g.knots), max(g.zones)))
            for j, k in enumerate(g.knots):
                knots[j, :len(k)] = k
            np.savez(path, joints=np.array(g.joints), knots=knots, **common)
        else:
            np.savez(path, lower=g.lower, upper=g.upper, width=g.width, **common)

    @classmethod
    def load(cls, path) -> FuzzyCritic:
        """Read a critic .npz (`vservo.outputs.safe_io.load_npz`: sizes checked from the headers first);
        refuse unknown versions, wrong shapes, non-finite values and Q or R not positive definite.
        A version 1 file (it names no premises) is a position-premise critic; a file that names no robot
        (settings "robot") was trained for the PowerCube (every file before per-arm training was)."""
        data = load_npz(path, max_file_bytes=MAX_CRITIC_BYTES, max_array_bytes=MAX_CRITIC_BYTES,
                        what="critic file", expected=CRITIC_FILE)
        required = ("format_version", "kind", "zones", "weights", "Q", "r", "settings")
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"{path}: critic file lacks field(s) {', '.join(missing)}; expected {CRITIC_FILE}")
        for name in ("kind", "settings") + (("premises",) if "premises" in data else ()):
            if data[name].shape != () or data[name].dtype.kind != "U":
                raise ValueError(f"{path}: field {name!r} must be a text scalar")
        if str(data["kind"]) != "vservo-fuzzy-critic":
            raise ValueError(f"{path}: field 'kind' is {str(data['kind'])!r}, not a vservo fuzzy critic")
        version = data["format_version"]
        if version.shape != () or version.dtype.kind not in "iu" or int(version) not in (1, FORMAT_VERSION):
            raise ValueError(f"{path}: critic format version {version.tolist()!r} is not supported "
                             f"(this vservo reads versions 1 and {FORMAT_VERSION})")
        premises = str(data["premises"]) if "premises" in data and int(version) >= 2 else "position"
        fields = {"position": ("lower", "upper", "width"), "posture": ("joints", "knots")}.get(premises)
        if fields is None:
            raise ValueError(f"{path}: field 'premises' is {premises!r}; expected position or posture")
        missing = [k for k in fields if k not in data]
        if missing:
            raise ValueError(f"{path}: a {premises}-premise critic file lacks field(s) {', '.join(missing)}")
        for name in ("zones", "weights", "Q", "r") + fields:
            if data[name].dtype.kind not in "iuf":
                raise ValueError(f"{path}: field {name!r} must hold numbers, has dtype {data[name].dtype}")
        zones = data["zones"]
        settings = loads_json(str(data["settings"]), f"{path}: field 'settings'")
        if not isinstance(settings, dict):
            raise ValueError(f"{path}: field 'settings' must be a JSON object")
        settings.setdefault("robot", "powercube")
        if settings.get("step", "plain") not in CRITIC_STEPS:
            raise ValueError(f"{path}: settings 'step' is {settings['step']!r}; expected one of {', '.join(CRITIC_STEPS)}")
        try:
            if premises == "posture":
                joints, knots = data["joints"], data["knots"]
                if zones.ndim != 1 or np.any(zones < 2) or joints.shape != zones.shape or \
                        knots.shape != (len(zones), zones.max(initial=0)):
                    raise ValueError(f"fields 'joints' {joints.shape}, 'zones' {zones.shape} and 'knots' "
                                     f"{knots.shape} do not match (one joint and one padded knot row per axis)")
                grid = PostureGrid(tuple(k[:z] for k, z in zip(knots, zones.astype(int))), tuple(joints.tolist()))
            else:
                if zones.shape != (3,):
                    raise ValueError(f"field 'zones' must hold 3 counts, has shape {zones.shape}")
                if data["width"].shape != ():
                    raise ValueError(f"field 'width' must be one number, has shape {data['width'].shape}")
                grid = FuzzyGrid(data["lower"], data["upper"], tuple(zones.tolist()), float(data["width"]))
            costates = {k[len(COSTATE_FIELD):]: data[k] for k in data if k.startswith(COSTATE_FIELD)}
            for name, value in costates.items():
                if value.dtype.kind not in "iuf":
                    raise ValueError(f"field {COSTATE_FIELD + name!r} must hold numbers, has dtype {value.dtype}")
            return cls(grid, data["weights"], data["Q"], data["r"], settings, costates)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: {exc}") from None
