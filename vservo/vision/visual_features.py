"""Visual features as objects (after ViSP's vpBasicFeature / vpFeatureMoment*), and the sets the servo stacks.

A `VisualFeature` knows, for the planar target seen in an image (`vservo.vision.features.Features`),
its value s, its desired value s* (from the desired features it was built with, at depth Z*),
its error e = s − s* and its interaction matrix L (ṡ = L v_c, `vservo.vision.interaction`) at the
current pose (depth estimated Z = Z*·sqrt(a*/a), exact for a target parallel to the image), at
the desired pose (L*, constant) or their mean ½(L + L*).  Features:

- `Centroid` x_g, y_g; `Area` a; `Alpha` α (the paper's);
- `NormalizedCentroid` x_n = a_n x_g, y_n = a_n y_g and `NormalizedArea` a_n = Z*·sqrt(a*/a)
  (Tahri & Chaumette 2005, "Point-based and region-based image moments for visual servoing of
  planar objects", IEEE T-RO 21(6)): L_an = −(a_n/2a) L_a, L_xn = a_n L_xg + x_g L_an (y_n alike);
  at a parallel pose their translation block is −I;
- `TiltInvariants` s_x, s_y (of a centrally symmetric target), which drive ω_x, ω_y (Tahri & Chaumette
  2005; ViSP's vpMomentCInvariant Sx, Sy from normalized moments).  With the complex moments c20 = μ20 − μ02 + 2i μ11,
  c11 = μ20 + μ02, c30 = (μ30 − 3μ12) + i(3μ21 − μ03):
      P = s_y − i s_x = c30 · sqrt(a) · c11^(−3/2) · conj(c20)/c20,
  invariant to image translation and scale (so to v_x, v_y, v_z at a parallel pose), turning
  as e^(−iθ) when the image turns by θ.  They are built from the third-order moments, which
  vanish for a centrally symmetric target seen parallel (the paper's rectangle) and grow at
  first order with the tilt (perspective).  For the 6 cm × 4 cm target at 10 cm,
  ∂(s_x, s_y)/∂(ω_x, ω_y) at the desired pose has singular values 0.39 and 0.29 (condition 1.3),
  where the second-order invariants (ViSP's P_x) have a zero derivative and c21·sqrt(a)/c11^(3/2)
  singular values 0.065 and 0.031 (condition 2.1); and the e^(−iθ) turning keeps L(θ) L*⁻¹ positive
  definite over ±90° of roll (c21 and c30·conj(c20)/|c20|, which turn as e^(+iθ), have negative
  eigenvalues at 90°).  L_P = g L_c30 + P (L_a/2a − 3/2 L_c11/c11 + conj(L_c20)/conj(c20)
  − L_c20/c20), g = P/c30; they need the central moments up to order 4.  Their resolution is
  that of the image: on an aliased render (edges resolved to whole pixels) a view of this
  target parallel to the pixel grid does not change at all for tilts up to ~1.5° (measured in
  the simulator), so the tilt is only as good as that; weighting the edge pixels by their
  coverage (`EXTRACTION`) on a 1/4-px anti-aliased render brings its scatter to 0.15° (std);
- `ShapeMoments`: a target's complex moments of orders 3 and 4 in its own frame (for one that is not centrally
  symmetric; "Full turn" below);
- `Corners`: the target's 4 corners as points (classic IBVS), matched to the desired ones.

Sets (`FEATURE_SETS`), controlled twist axes, and what "converged" adds to the moment tolerances:
- "moments" (default): [x_n, y_n, a_n, s_x, s_y, α], all 6 axes, v_c = −K L̂⁻¹ e (6×6), or with
  `ShapeMoments` for s_x, s_y (12 rows) by least squares; converged also needs the rotation that the tilt
  error τ = ‖C*⁺ Δs_tilt‖ (C* = ∂s_tilt/∂(ω_x, ω_y) at the desired pose) and the α error stand for,
  sqrt(τ² + Δα²), below the α tolerance;
- "paper": [x_g, y_g, a, α] on [v_x, v_y, v_z, ω_z] (ω_x = ω_y = 0; the pipeline holds the tilt);
- "points": the 4 corners, all 6 axes by least squares v_c = −K L̂⁺ e (8×6); converged also
  needs every corner within the centroid tolerance (px).

α is defined modulo π for a centrally symmetric target.  The paper's set wraps its error into
(−π/2, π/2].  The others resolve the half turn once per run, at its first valid frame
(`FeatureSet.begin`): the homography H from the desired to the current corners, for a
desired view parallel to the target, is ∝ [r1 r2 r3 + t/Z*] (X_c = R X_d + t), so the camera's
roll from the desired pose is φ = atan2(H10 − H01, H00 + H11) (the twist of R about the optical
axis, exact whatever the tilt).  Of the four cyclic corner matchings the two rigid ones
(orthonormal r1, r2) differ by a half turn; the one with |φ| ≤ 90° is taken: the corners are
matched so, and α's error is followed continuously from the branch nearest φ
(e = wrap(α − α*) + kπ, k making it nearest c, the previous error).  A start whose |φ| lies within
`AMBIGUOUS_MARGIN_DEG` of 90° is flagged ambiguous (the two half turns are then nearly as far).
Without corners at that frame the error is wrapped as in the paper's set.

Full turn (`Alpha.full_turn`): for a target that is not centrally symmetric (the desired features'
`symmetric` False, by their third-order moments) the α error of every set is the target's rotation from the
desired view over the whole turn, θ ∈ (−π, π] (`vservo.vision.features.full_turn_alpha` relative to s*), so a
start rolled by 170° turns back by 170°, not on by 190°.  Such a target's s_x, s_y are not zero seen parallel
and can sense the tilt poorly: white noise on the arrow's outline scatters the pose through them 5.6× as
much as the least it can (the Gauss–Markov bound of its vertices as the features), the rectangle's 1.04×.
Its moment set takes instead `ShapeMoments`, the complex moments of orders 3 and 4 in the target's own
frame (derotated by θ, so a roll asks for no tilt), 8 rows solved by least squares with the others: the
arrow 1.6× that bound, an L 1.4× (1.7× with s_x, s_y; tests/test_shape_moments.py).  Their interaction
needs the moments up to order 5.
A fiducial tag (`Features.tag_id`, corners in the tag's own order) is a square: its second-order moments
have no axis, so its α is the direction of its x axis from its corners, over the whole turn, α's
interaction row is the corners' (`vservo.vision.markers.tag_alpha_row`), the corner features match its corners
by identity, and s_x, s_y are undefined (the moment set is refused: `vservo.settings` gives a tag the
points set).  A centrally symmetric target (the rectangle) keeps the half-turn resolution above exactly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vservo.settings import DEFAULTS, FEATURE_SETS, INTERACTIONS  # noqa: F401 — INTERACTIONS re-exported
from vservo.vision.features import Features, full_turn_alpha, wrap_half_pi
from vservo.vision.interaction import (
    SERVO_COLUMNS,
    alpha_row,
    area_row,
    central_array,
    central_moment_row,
    centroid_rows,
    check_features,
    point_rows,
)

#: The set names and the default (Tahri & Chaumette's 6-DOF set; "paper" for fidelity runs) are stated once,
#: in `vservo.settings`.
DEFAULT_FEATURE_SET = DEFAULTS.features
#: How each set's features are extracted (`vservo.vision.features.extract_features` options): the paper's
#: set keeps the binary mask it was built on; the others weigh edge pixels by their coverage.
EXTRACTION = {"moments": {"order": 4, "weights": "coverage"}, "paper": {"order": 3, "weights": "binary"},
              "points": {"order": 3, "weights": "coverage"}}
ALL_COLUMNS = (0, 1, 2, 3, 4, 5)
AMBIGUOUS_MARGIN_DEG = 2.0
RIGID_TOLERANCE = 0.05  # the two rigid corner matchings must beat the others by this residual


class VisualFeature:
    """One feature (module docstring): `names` of its rows, the moment `order` its interaction
    matrix needs, whether it needs the target's `corners`."""

    names: tuple[str, ...] = ()
    order: int = 3
    corners: bool = False

    def __init__(self, desired: Features, depth: float):
        check_features(desired, depth)
        self.desired, self.depth = desired, float(depth)
        self.s_star = self.value(desired)
        self.L_star = self.interaction(desired, self.depth)

    def value(self, f: Features) -> np.ndarray:
        raise NotImplementedError

    def interaction(self, f: Features, depth: float) -> np.ndarray:
        """L (len(names), 6) at the pose seen in `f`, the target parallel to the image at `depth`."""
        raise NotImplementedError

    def error(self, f: Features) -> np.ndarray:
        return self.value(f) - self.s_star

    def interaction_at(self, f: Features, mode: str) -> np.ndarray:
        """L̂ at the desired pose (L*), the current pose, or their mean (INTERACTIONS)."""
        if mode == "desired":
            return self.L_star
        L = self.interaction(f, self.depth * math.sqrt(self.desired.a / f.a))
        return L if mode == "current" else 0.5 * (L + self.L_star)

    def begin(self, f: Features, roll: RollEstimate | None) -> None:
        """A run starts with these features (and the camera roll from the desired pose, if known)."""


class Centroid(VisualFeature):
    names = ("x_g", "y_g")

    def value(self, f):
        return np.array([f.xg, f.yg])

    def interaction(self, f, depth):
        return centroid_rows(f, depth)


class Area(VisualFeature):
    names = ("a",)

    def value(self, f):
        return np.array([f.a])

    def interaction(self, f, depth):
        return area_row(f, depth)[None, :]


class Alpha(VisualFeature):
    """α; `track`: follow the error continuously from the branch set by `begin` (module docstring),
    else wrap it into (−π/2, π/2].  `full_turn` (a target that is not centrally symmetric, or a tag):
    the error is the target's rotation from the desired view over the whole turn, `turn`, in (−π, π]."""

    names = ("alpha",)

    def __init__(self, desired: Features, depth: float, *, track: bool = False):
        self.tag = desired.tag_id is not None and desired.corners is not None
        self.full_turn = self.tag or (desired.symmetric is not None and not desired.symmetric)
        super().__init__(desired, depth)
        self.track = track
        self.branch = 0.0

    def value(self, f):
        return np.array([f.alpha])

    def interaction(self, f, depth):
        """The moments' α row; for a tag (a square: that row is 0/0) its corners' (`markers.tag_alpha_row`)."""
        if self.tag:
            from vservo.vision.markers import tag_alpha_row
            return tag_alpha_row(f, depth)[None, :]
        return alpha_row(f, depth)[None, :]

    def turn(self, f: Features) -> float | None:
        """θ ∈ (−π, π], the rotation of the target from the desired view over the whole turn: for a tag, of
        the direction of its x axis d = (c1 − c0) + (c2 − c3) (its corners in ArUco order), for a region
        `features.full_turn_alpha` relative to the desired features (the third-order moments pick the half
        turn); None when it cannot be told (no full-turn target, a current view tested symmetric, no corners)."""
        if not self.full_turn:
            return None
        if self.tag:
            if f.corners is None:
                return None
            (dx, dy), (rx, ry) = (_tag_axis(c) for c in (f.corners, self.desired.corners))
            return math.remainder(math.atan2(dy, dx) - math.atan2(ry, rx), 2 * math.pi)
        if f.symmetric is None or f.symmetric:
            return None
        return math.remainder(full_turn_alpha(f, self.desired) - self.s_star[0], 2 * math.pi)

    def rotation(self, f: Features) -> float:
        """The target's rotation from the desired view as `error` gives it, without following it (`turn`, else
        α − α* on the branch nearest the last error)."""
        theta = self.turn(f)
        if theta is not None:
            return theta
        e = float(wrap_half_pi(f.alpha - self.s_star[0]))
        return e + math.pi * round((self.branch - e) / math.pi)

    def error(self, f):
        theta = self.turn(f)
        if theta is not None:  # the full turn: the branch is known, the shorter way round
            self.branch = theta
            return np.array([theta])
        e = wrap_half_pi(f.alpha - self.s_star[0])
        e += math.pi * round((self.branch - e) / math.pi)  # the branch nearest the last error
        if self.track or self.full_turn:
            self.branch = float(e)
        return np.array([e])

    def begin(self, f, roll):
        theta = self.turn(f)
        if theta is not None:
            self.branch = theta
        else:
            self.branch = roll.phi if self.track and roll is not None else 0.0


def _tag_axis(corners) -> np.ndarray:
    """A tag's x axis in the image from its corners in ArUco order: (c1 − c0) + (c2 − c3)."""
    c = np.asarray(corners, float)
    return (c[1] - c[0]) + (c[2] - c[3])


class _Normalized(VisualFeature):
    """Shared by x_n, y_n, a_n: a_n = Z*·sqrt(a*/a) and L_an = −(a_n/2a) L_a."""

    def _an(self, f: Features) -> float:
        return self.depth * math.sqrt(self.desired.a / f.a)

    def _an_row(self, f: Features, depth: float) -> np.ndarray:
        return -self._an(f) / (2 * f.a) * area_row(f, depth)


class NormalizedArea(_Normalized):
    names = ("a_n",)

    def value(self, f):
        return np.array([self._an(f)])

    def interaction(self, f, depth):
        return self._an_row(f, depth)[None, :]


class NormalizedCentroid(_Normalized):
    names = ("x_n", "y_n")

    def value(self, f):
        an = self._an(f)
        return np.array([an * f.xg, an * f.yg])

    def interaction(self, f, depth):
        an, L_an = self._an(f), self._an_row(f, depth)
        Lg = centroid_rows(f, depth)
        return np.vstack([an * Lg[0] + f.xg * L_an, an * Lg[1] + f.yg * L_an])


def _complex_moments(mu: np.ndarray) -> tuple[complex, float, complex]:
    """(c20, c11, c30) of the central moments (module docstring)."""
    c20 = complex(mu[2, 0] - mu[0, 2], 2 * mu[1, 1])
    c30 = complex(mu[3, 0] - 3 * mu[1, 2], 3 * mu[2, 1] - mu[0, 3])
    return c20, float(mu[2, 0] + mu[0, 2]), c30


class TiltInvariants(VisualFeature):
    """s_x, s_y (module docstring): P = s_y − i s_x = c30 · sqrt(a) · c11^(−3/2) · conj(c20)/c20."""

    names = ("s_x", "s_y")
    order = 4

    @staticmethod
    def _p(f: Features) -> tuple[complex, complex, np.ndarray]:
        mu = central_array(f, 3)
        c20, c11, c30 = _complex_moments(mu)
        if abs(c20) < 1e-12 * c11:
            raise ValueError("s_x, s_y need an anisotropic target (μ20 ≠ μ02 or μ11 ≠ 0)")
        g = math.sqrt(f.a) * c11 ** -1.5 * c20.conjugate() / c20
        return c30 * g, g, mu

    def value(self, f):
        P = self._p(f)[0]
        return np.array([-P.imag, P.real])

    def interaction(self, f, depth):
        P, g, _ = self._p(f)
        mu = central_array(f, 4)
        L = {(i, j): central_moment_row(mu, f.xg, f.yg, depth, i, j)
             for i, j in ((2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))}
        c20, c11, _ = _complex_moments(mu)
        L_c20 = (L[2, 0] - L[0, 2]) + 2j * L[1, 1]
        L_c11 = L[2, 0] + L[0, 2]
        L_c30 = (L[3, 0] - 3 * L[1, 2]) + 1j * (3 * L[2, 1] - L[0, 3])
        L_a = area_row(f, depth)
        L_P = g * L_c30 + P * (L_a / (2 * f.a) - 1.5 * L_c11 / c11 + L_c20.conjugate() / c20.conjugate()
                               - L_c20 / c20)
        return np.vstack([-L_P.imag, L_P.real])


def complex_moment_terms(p: int, q: int) -> dict[tuple[int, int], complex]:
    """c_pq = Σ z^p z̄^q (z = x + iy, about the centroid) as Σ coef·μ_ij: the binomial expansion of
    (x + iy)^p (x − iy)^q.  A rotation of the region by θ multiplies c_pq by e^(i(p − q)θ)."""
    terms: dict[tuple[int, int], complex] = {}
    for k in range(p + 1):
        for m in range(q + 1):
            key = (k + m, p + q - k - m)
            terms[key] = terms.get(key, 0) + math.comb(p, k) * math.comb(q, m) * 1j ** (p - k) * (-1j) ** (q - m)
    return terms


class ShapeMoments(VisualFeature):
    """The target's shape in its own frame, for a target that is not centrally symmetric (module docstring):
    the complex moments c_pq of orders n = p + q = 3 and 4 (c21, c30, c31, c40), normalized and derotated,
        V_pq = c_pq · a^((n − 2)/2) · c11^(−n/2) · e^(−i(p − q)θ),
    θ the target's rotation from the desired view over the whole turn (`Alpha.rotation`).  Each is invariant
    to image translation, scale and rotation, so at a parallel pose only the tilt moves them; their real and
    imaginary parts are 8 rows for ω_x, ω_y, solved by least squares with the others.  With N = c·a^β·c11^(−γ)
    and k = p − q:  L_N = a^β c11^(−γ) L_c + N (β L_a / a − γ L_c11 / c11),  L_V = e^(−ikθ) (L_N − i k N L_θ),
    L_θ = α's row.  The rows need the central moments up to order 5."""

    PAIRS = ((2, 1), (3, 0), (3, 1), (4, 0))
    names = tuple(f"c{p}{q}_{part}" for p, q in PAIRS for part in ("re", "im"))
    TERMS = {pq: complex_moment_terms(*pq) for pq in PAIRS}  # expanded once, not per frame
    order = 5

    def __init__(self, desired: Features, depth: float, *, alpha: Alpha):
        self.alpha = alpha
        super().__init__(desired, depth)

    def _normalized(self, f: Features, mu: np.ndarray, rows: dict | None = None):
        c11 = float(mu[2, 0] + mu[0, 2])
        theta = self.alpha.rotation(f)
        for p, q in self.PAIRS:
            n, k = p + q, p - q
            beta, gamma = (n - 2) / 2, n / 2
            terms = self.TERMS[p, q]
            c = sum(coef * mu[ij] for ij, coef in terms.items())
            scale = f.a ** beta * c11 ** -gamma
            turn = complex(math.cos(k * theta), -math.sin(k * theta))
            if rows is None:
                yield c * scale * turn
            else:
                L_c = sum(coef * rows[ij] for ij, coef in terms.items())
                N = c * scale
                L_N = scale * L_c + N * (beta * rows["a"] / f.a - gamma * rows["c11"] / c11)
                yield turn * (L_N - 1j * k * N * rows["theta"])

    def value(self, f):
        return np.array([part for v in self._normalized(f, central_array(f, 4))
                         for part in (v.real, v.imag)])

    def interaction(self, f, depth):
        mu = central_array(f, 5)
        rows = {(i, j): central_moment_row(mu, f.xg, f.yg, depth, i, j)
                for n in (2, 3, 4) for i in range(n + 1) for j in (n - i,)}
        rows.update(a=area_row(f, depth), c11=rows[2, 0] + rows[0, 2],
                    theta=self.alpha.interaction(f, depth)[0])
        return np.vstack([part for L in self._normalized(f, mu, rows) for part in (L.real, L.imag)])


class Corners(VisualFeature):
    """The 4 corners [x_1, y_1, …, x_4, y_4] (normalized), desired corner i ↔ current corner (i + k) mod 4:
    k chosen by `begin` (module docstring), then each frame the shift nearest the previous frame's match;
    a tag's corners (`identified`, in the tag's own order) are matched as they come, k = 0, over the whole turn."""

    names = tuple(f"{c}_{i}" for i in range(1, 5) for c in ("x", "y"))
    corners = True

    def __init__(self, desired: Features, depth: float):
        if desired.corners is None:
            raise ValueError("the corner features need the desired image's 4 corners (none were found)")
        self.identified = desired.tag_id is not None  # a tag's corners come in its own order: no matching
        self._matched = np.asarray(desired.corners, float)
        super().__init__(desired, depth)
        self._previous: np.ndarray | None = None

    def _match(self, f: Features) -> np.ndarray:
        if f.corners is None:
            raise ValueError("target corners not found")
        if f is self.desired:
            return self._matched
        if self.identified:
            return np.asarray(f.corners, float)
        ref = self._previous if self._previous is not None else self._matched
        options = [np.roll(f.corners, -k, axis=0) for k in range(4)]
        return min(options, key=lambda c: float(np.sum((c - ref) ** 2)))

    def value(self, f):
        return self._match(f).ravel()

    def interaction(self, f, depth):
        return point_rows(self._match(f), depth)

    def error(self, f):
        matched = self._match(f)
        self._previous = matched
        return matched.ravel() - self.s_star

    def begin(self, f, roll):
        self._previous = None
        if roll is not None and f.corners is not None:
            self._previous = np.roll(f.corners, -roll.shift, axis=0)


@dataclass(frozen=True)
class RollEstimate:
    """The camera's roll φ (rad) from the desired pose, the corner matching shift it implies, and
    whether the half turn was ambiguous (|φ| within AMBIGUOUS_MARGIN_DEG of 90°)."""

    phi: float
    shift: int
    ambiguous: bool


def homography(src, dst) -> np.ndarray:
    """H (3×3, H[2, 2] = 1) with dst ~ H src for 4 point pairs (N, 2) (direct linear solve)."""
    A, b = [], []
    for (x, y), (u, v) in zip(np.asarray(src, float), np.asarray(dst, float)):
        A += [[x, y, 1, 0, 0, 0, -u * x, -u * y], [0, 0, 0, x, y, 1, -v * x, -v * y]]
        b += [u, v]
    return np.append(np.linalg.solve(np.array(A), np.array(b)), 1.0).reshape(3, 3)


def roll_estimate(desired_corners, corners) -> RollEstimate | None:
    """The roll of the camera from the desired pose and the matching of the corners (module docstring);
    None when no matching is rigid (no quadrilateral view of a rectangle)."""
    d = np.asarray(desired_corners, float)
    rows = []
    for k in range(4):
        try:
            H = homography(d, np.roll(corners, -k, axis=0))
        except np.linalg.LinAlgError:
            continue
        H *= math.copysign(1.0, H[2] @ np.append(d.mean(axis=0), 1.0))  # positive depth
        h1, h2 = H[:, 0], H[:, 1]
        n1, n2 = float(np.linalg.norm(h1)), float(np.linalg.norm(h2))
        residual = 2 * abs(n1 - n2) / (n1 + n2) + abs(float(h1 @ h2)) / (n1 * n2)
        rows.append((residual, k, math.atan2(H[1, 0] - H[0, 1], H[0, 0] + H[1, 1])))
    rows.sort()
    if len(rows) < 2 or (len(rows) > 2 and rows[2][0] - rows[1][0] < RIGID_TOLERANCE) or \
            (rows[0][1] - rows[1][1]) % 2:
        return None
    _, shift, phi = min(rows[:2], key=lambda r: abs(r[2]))
    return RollEstimate(phi, shift, abs(phi) > math.radians(90.0 - AMBIGUOUS_MARGIN_DEG))


class FeatureSet:
    """Stacked features (ViSP's vpServo::addFeature): s, e, L̂ and the controlled twist `columns`.

    `alpha` gives the α error of every set (the records' [Δx_g, Δy_g, Δa, Δα]), tracked alike."""

    def __init__(self, name: str, features: list[VisualFeature], columns, alpha: Alpha, *, tilt_hold: bool):
        self.name, self.features, self.columns, self.alpha = name, features, tuple(columns), alpha
        self.tilt_hold = tilt_hold
        self.weights = EXTRACTION[name]["weights"]
        self.desired = features[0].desired
        self.names = tuple(n for ft in features for n in ft.names)
        self.order = max(ft.order for ft in features)
        self.needs_corners = any(ft.corners for ft in features)
        self.roll: RollEstimate | None = None
        self._fresh = True

    def reset(self) -> None:
        """A new run: the next valid features set the α branch and the corner matching."""
        self._fresh, self.roll = True, None

    def begin(self, f: Features) -> None:
        if self.desired.corners is not None and f.corners is not None:
            self.roll = roll_estimate(self.desired.corners, f.corners)
        for ft in self.features if self.alpha in self.features else (*self.features, self.alpha):
            ft.begin(f, self.roll)
        self._fresh = False

    def missing(self, f: Features) -> str:
        """Why the valid features `f` still give no error for this set ("" when they do)."""
        return "target corners not found" if self.needs_corners and f.corners is None else ""

    def error(self, f: Features) -> np.ndarray:
        if self._fresh:
            self.begin(f)
        return np.concatenate([ft.error(f) for ft in self.features])

    def moment_error(self, f: Features) -> np.ndarray:
        """[x_g − x_g*, y_g − y_g*, a − a*, e_α] (e_α of `alpha`)."""
        d = self.desired
        return np.array([f.xg - d.xg, f.yg - d.yg, f.a - d.a, self.alpha.error(f)[0]])

    def interaction(self, f: Features, mode: str) -> np.ndarray:
        """L̂ (rows, controlled columns)."""
        return np.vstack([ft.interaction_at(f, mode) for ft in self.features])[:, self.columns]

    def converged(self, moment_error, feature_error, tolerances, intrinsics) -> bool:
        """The moment tolerances (centroid px, area fraction, α degrees), and what the set adds."""
        e = moment_error
        if not (math.hypot(e[0] * intrinsics.fx, e[1] * intrinsics.fy) < tolerances.centroid_px
                and abs(e[2]) / self.desired.a < tolerances.area and abs(math.degrees(e[3])) < tolerances.alpha_deg):
            return False
        return self._extra_converged(np.asarray(feature_error), tolerances, intrinsics)

    def _extra_converged(self, feature_error, tolerances, intrinsics) -> bool:
        return True


def _shaped(desired: Features) -> bool:
    """Whether the moment set's tilt rows are `ShapeMoments` (a region that is not centrally symmetric), not
    s_x, s_y (a centrally symmetric one; a tag, a square, has neither)."""
    return desired.symmetric is False and desired.tag_id is None


class _MomentSet(FeatureSet):
    def __init__(self, desired: Features, depth: float):
        alpha = Alpha(desired, depth, track=True)
        self.tilt = ShapeMoments(desired, depth, alpha=alpha) if _shaped(desired) else TiltInvariants(desired, depth)
        super().__init__("moments", [NormalizedCentroid(desired, depth), NormalizedArea(desired, depth),
                                     self.tilt, alpha], ALL_COLUMNS, alpha, tilt_hold=False)
        self._tilt_rows = slice(self.names.index(self.tilt.names[0]), self.names.index(self.tilt.names[-1]) + 1)
        self._tilt_inverse = np.linalg.pinv(self.tilt.L_star[:, 3:5])

    def tilt_error(self, feature_error) -> float:
        """The tilt the error of the tilt rows stands for, rad: ‖C*⁺ Δs_tilt‖, C* = ∂s_tilt/∂(ω_x, ω_y) at s*."""
        return float(np.linalg.norm(self._tilt_inverse @ feature_error[self._tilt_rows]))

    def _extra_converged(self, feature_error, tolerances, intrinsics):
        return math.degrees(math.hypot(self.tilt_error(feature_error), feature_error[-1])) < tolerances.alpha_deg

class _PointSet(FeatureSet):
    def __init__(self, desired: Features, depth: float):
        super().__init__("points", [Corners(desired, depth)], ALL_COLUMNS, Alpha(desired, depth, track=True),
                         tilt_hold=False)

    def _extra_converged(self, feature_error, tolerances, intrinsics):
        px = feature_error.reshape(-1, 2) * (intrinsics.fx, intrinsics.fy)
        return float(np.max(np.hypot(px[:, 0], px[:, 1]))) < tolerances.centroid_px


def make_feature_set(name: str, desired: Features, depth: float) -> FeatureSet:
    """The feature set `name` (FEATURE_SETS) with s* from `desired`, seen at depth Z* = `depth`."""
    if name not in FEATURE_SETS:
        raise ValueError(f"feature set {name!r}: choose one of {', '.join(FEATURE_SETS)}")
    if not desired.valid:
        raise ValueError(f"desired features are invalid: {desired.reason}")
    if name == "paper":
        alpha = Alpha(desired, depth)
        return FeatureSet(name, [Centroid(desired, depth), Area(desired, depth), alpha], SERVO_COLUMNS, alpha,
                          tilt_hold=True)
    need = (ShapeMoments if _shaped(desired) else TiltInvariants).order
    if name == "moments" and desired.order < need:
        raise ValueError(f"feature set 'moments' needs the desired view's central moments up to order {need} "
                         "(a desired image; desired features given by value support only 'paper')")
    return _MomentSet(desired, depth) if name == "moments" else _PointSet(desired, depth)
