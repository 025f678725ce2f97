"""The T-S fuzzy critic of the paper (section III): model, Riccati start, save/load.

Rule i:  IF x is F_x^a AND y is F_y^b AND z is F_z^c  THEN  λ̂(k+1) = W_i e(k),

fuzzified on the current flange position x, with Gaussian membership functions
on an evenly spaced grid over the operating region.  The critic's output is the
normalised fuzzy average (eq. 12)

    λ̂(k+1) = Σ_i μ̄_i(x) W_i e(k),   μ̄_i = μ_i / Σ_l μ_l,  μ_i = Π_j μ_j^i(x_j),

and the control is u = Δθ = R⁻¹ Jᵀ λ̂ (eq. 13, with B = −J in eq. 7).

For the positioning dynamics e(k+1) = e(k) − J Δθ (A = I, B = −J), the optimal
linear critic at a fixed Jacobian is eq. (10): W = (I + P B R⁻¹ Bᵀ)⁻¹ P A with P
from the discrete algebraic Riccati equation; every W_i starts there.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are

from vservo.safe_io import load_npz, loads_json

#: The paper's operating region, metres (section IV).
PAPER_REGION = ((0.2, -0.25, 0.0), (0.7, 0.25, 0.3))
FORMAT_VERSION = 1
#: A fuzzified region lies within ±this many metres of the base (the arm reaches ~1.25 m).
MAX_REGION = 10.0
#: The compiled step forms g_k ∝ A^k C_k (`vservo.kernels.critic_step`); its largest exponent is
#: Z(Z − 1)/w² (Z zones, width w), kept below this so that nothing overflows (e^600 ≈ 1e260).
MAX_MEMBERSHIP_EXPONENT = 600.0
#: A critic file holds at most this many bytes (a 12-zone pose critic is 0.5 MB).
MAX_CRITIC_BYTES = 16 * 1024 * 1024
CRITIC_FILE = "a vservo critic file (.npz written by `vservo train`)"


def riccati_weights(jac: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(W, P) of eq. (10) for e(k+1) = e(k) − J u: W = (I + P J R⁻¹ Jᵀ)⁻¹ P.

    P solves the DARE with A = I, B = −J.  (Training-time only: the control path
    never forms an inverse.)
    """
    m = jac.shape[0]
    P = solve_discrete_are(np.eye(m), -jac, Q, R)
    G = jac @ np.linalg.solve(R, jac.T)
    return np.linalg.solve(np.eye(m) + P @ G, P), P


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


@dataclass
class FuzzyCritic:
    """W_i for every rule of a `FuzzyGrid`, with the cost weights Q (m×m) and R = diag(r)."""

    grid: FuzzyGrid
    weights: np.ndarray          # (n_rules, m, m)
    Q: np.ndarray                # (m, m)
    r: np.ndarray                # (n_joints,) diagonal of R
    settings: dict = field(default_factory=dict)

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

    # ------------------------------------------------------------- evaluate
    def costate_batch(self, X: np.ndarray, E: np.ndarray, mu: np.ndarray | None = None) -> np.ndarray:
        """λ̂ = Σ_i μ̄_i(x) W_i e for N positions X (N, 3) and errors E (N, m)."""
        mu = self.grid.memberships(X) if mu is None else mu
        return np.einsum("nij,nj->ni", self.mixed_weights(mu), E)

    def mixed_weights(self, mu: np.ndarray) -> np.ndarray:
        """Σ_i μ̄_i W_i for membership rows mu (N, n_rules): (N, m, m)."""
        m = self.Q.shape[0]
        return (mu @ self.weights.reshape(self.grid.n_rules, m * m)).reshape(-1, m, m)

    def kernel_params(self, guard: bool, limit_margin: float = 0.0) -> np.ndarray:
        """The packed parameter array of `vservo.kernels.critic_step` (layout documented there)."""
        m, n = self.Q.shape[0], self.r.shape[0]
        if (m, n) not in ((3, 6), (6, 7)):
            raise ValueError(f"critic task {m}-D on {n} joints: the compiled step serves the positioning "
                             "task (3-D on θ1..θ6) and the pose task (6-D on θ1..θ7)")
        g = self.grid
        params = np.zeros((4 + m * m, max(5 + max(g.zones), 3 + n, g.n_rules)))
        s, sig = g.spacing, g.sigma
        for j in range(3):
            k = np.arange(g.zones[j])
            params[j, :5] = (g.zones[j], g.lower[j], s[j] / sig[j] ** 2, g.lower[j] - s[j], g.upper[j] + s[j])
            params[j, 5:5 + g.zones[j]] = np.exp(-(k * s[j]) ** 2 / (2 * sig[j] ** 2))
        params[3, :3] = (1.0 if guard else 0.0, limit_margin, m)
        params[3, 3:3 + n] = 1.0 / self.r
        params[4:, :g.n_rules] = self.weights.reshape(g.n_rules, m * m).T
        return params

    # --------------------------------------------------------------- files
    def save(self, path) -> None:
        """Write an .npz with everything needed to use the critic (format version 1)."""
        g = self.grid
        np.savez(path, format_version=FORMAT_VERSION, kind="vservo-fuzzy-critic",
                 lower=g.lower, upper=g.upper, zones=np.array(g.zones), width=g.width,
                 weights=self.weights, Q=self.Q, r=self.r, settings=json.dumps(self.settings))

    @classmethod
    def load(cls, path) -> FuzzyCritic:
        """Read a critic .npz (`vservo.safe_io.load_npz`: sizes checked from the headers first);
        refuse unknown versions, wrong shapes, non-finite values and Q or R not positive definite."""
        data = load_npz(path, max_file_bytes=MAX_CRITIC_BYTES, max_array_bytes=MAX_CRITIC_BYTES,
                        what="critic file", expected=CRITIC_FILE)
        required = ("format_version", "kind", "lower", "upper", "zones", "width", "weights", "Q", "r", "settings")
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"{path}: critic file lacks field(s) {', '.join(missing)}; expected {CRITIC_FILE}")
        for name in ("kind", "settings"):
            if data[name].shape != () or data[name].dtype.kind != "U":
                raise ValueError(f"{path}: field {name!r} must be a text scalar")
        if str(data["kind"]) != "vservo-fuzzy-critic":
            raise ValueError(f"{path}: field 'kind' is {str(data['kind'])!r}, not a vservo fuzzy critic")
        version = data["format_version"]
        if version.shape != () or version.dtype.kind not in "iu" or int(version) != FORMAT_VERSION:
            raise ValueError(f"{path}: critic format version {version.tolist()!r} is not supported "
                             f"(this vservo reads version {FORMAT_VERSION})")
        for name in ("lower", "upper", "zones", "width", "weights", "Q", "r"):
            if data[name].dtype.kind not in "iuf":
                raise ValueError(f"{path}: field {name!r} must hold numbers, has dtype {data[name].dtype}")
        zones = data["zones"]
        if zones.shape != (3,):
            raise ValueError(f"{path}: field 'zones' must hold 3 counts, has shape {zones.shape}")
        if data["width"].shape != ():
            raise ValueError(f"{path}: field 'width' must be one number, has shape {data['width'].shape}")
        settings = loads_json(str(data["settings"]), f"{path}: field 'settings'")
        if not isinstance(settings, dict):
            raise ValueError(f"{path}: field 'settings' must be a JSON object")
        try:
            grid = FuzzyGrid(data["lower"], data["upper"], tuple(zones.tolist()), float(data["width"]))
            return cls(grid, data["weights"], data["Q"], data["r"], settings)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: {exc}") from None
