"""Interaction matrices of moment features for a planar target parallel to the image at depth Z.

ṡ = L·v_c, v_c = [v_x, v_y, v_z, ω_x, ω_y, ω_z] the camera body twist (the target is fixed).
Chaumette 2004 ("Image moments: a general and useful set of features for visual
servoing", IEEE T-RO 20(4)), eq. for the raw moments with the plane 1/Z = A x + B y + C;
here A = B = 0, C = 1/Z:
  L_mij = [ −i C m_{i−1,j},  −j C m_{i,j−1},  (i+j+2) C m_ij,
            (i+j+3) m_{i,j+1} + j m_{i,j−1},  −(i+j+3) m_{i+1,j} − i m_{i−1,j},
            i m_{i−1,j+1} − j m_{i+1,j−1} ].
The features follow by the chain rule: a = m00; x_g = m10/m00, y_g = m01/m00;
μ20 = m20 − m10²/m00, μ02 = m02 − m01²/m00, μ11 = m11 − m10 m01/m00;
α = ½ atan2(2μ11, μ20 − μ02) ⇒ L_α = ((μ20 − μ02) L_μ11 − μ11 (L_μ20 − L_μ02)) / ((μ20 − μ02)² + 4μ11²).
This reproduces Chaumette's closed forms (and ViSP's vpFeatureMomentCentroid /
vpFeatureMomentArea / vpFeatureMomentAlpha, A = B = 0), e.g. with n_ij = μ_ij/a:
  L_xg = [−1/Z, 0, x_g/Z, x_g y_g + 4n11, −(1 + x_g² + 4n20), y_g]
  L_yg = [0, −1/Z, y_g/Z, 1 + y_g² + 4n02, −x_g y_g − 4n11, −x_g]
  L_a  = [0, 0, 2a/Z, 3a y_g, −3a x_g, 0],      L_α = [0, 0, 0, α_ωx, α_ωy, −1].
Normalized set (Tahri & Chaumette 2005, "Point-based and region-based image moments for
visual servoing of planar objects", IEEE T-RO 21(6)): a_n = Z*·sqrt(a*/a) ⇒ L_an = −(a_n/2a) L_a,
x_n = a_n x_g ⇒ L_xn = a_n L_xg + x_g L_an (y_n alike).

The servo law uses only the columns [v_x, v_y, v_z, ω_z] (`SERVO_COLUMNS`), which for a
parallel plane need only x_g, y_g, a (`servo_interaction`, closed form):
  moments:    [[−1/Z, 0, x_g/Z, y_g], [0, −1/Z, y_g/Z, −x_g], [0, 0, 2a/Z, 0], [0, 0, 0, −1]]
  normalized: [[−a_n/Z, 0, 0, y_n], [0, −a_n/Z, 0, −x_n], [0, 0, −a_n/Z, 0], [0, 0, 0, −1]].
"""
from __future__ import annotations

import math

import numpy as np

from vservo.features import Features

SERVO_COLUMNS = (0, 1, 2, 5)  # v_x, v_y, v_z, ω_z
FEATURE_SETS = ("moments", "normalized")


def _check(features: Features, depth: float) -> None:
    if not features.valid:
        raise ValueError(f"interaction matrix of invalid features: {features.reason}")
    if not (math.isfinite(depth) and depth > 0):
        raise ValueError(f"depth must be a finite positive number of metres, got {depth}")


def _raw_moments(features: Features) -> dict[tuple[int, int], float]:
    """Raw normalized moments m_pq, p + q ≤ 3 (enough for the rows of orders ≤ 2)."""
    if features.mu is None:
        raise ValueError("the full interaction matrix needs the central moments (Features.mu); "
                         "features given by value only support servo_interaction")
    a, xg, yg = features.a, features.xg, features.yg
    mu20, mu11, mu02, mu30, mu21, mu12, mu03 = (v * 1.0 for v in features.mu)
    m = {(0, 0): a, (1, 0): a * xg, (0, 1): a * yg}
    m[(2, 0)] = mu20 + a * xg * xg
    m[(1, 1)] = mu11 + a * xg * yg
    m[(0, 2)] = mu02 + a * yg * yg
    m[(3, 0)] = mu30 + 3 * xg * mu20 + a * xg**3
    m[(2, 1)] = mu21 + 2 * xg * mu11 + yg * mu20 + a * xg * xg * yg
    m[(1, 2)] = mu12 + 2 * yg * mu11 + xg * mu02 + a * xg * yg * yg
    m[(0, 3)] = mu03 + 3 * yg * mu02 + a * yg**3
    return m


def _raw_row(m, i: int, j: int, C: float) -> np.ndarray:
    """L_mij for the plane 1/Z = C (module docstring); m_{−1,·} terms carry a zero factor."""
    def g(p, q):
        return m[(p, q)] if p >= 0 and q >= 0 else 0.0

    return np.array([-i * C * g(i - 1, j),
                     -j * C * g(i, j - 1),
                     (i + j + 2) * C * g(i, j),
                     (i + j + 3) * g(i, j + 1) + j * g(i, j - 1),
                     -(i + j + 3) * g(i + 1, j) - i * g(i - 1, j),
                     i * g(i - 1, j + 1) - j * g(i + 1, j - 1)])


def moment_interaction(features: Features, depth: float) -> np.ndarray:
    """The 4×6 interaction matrix of s = [x_g, y_g, a, α] at depth Z (plane parallel to the image)."""
    _check(features, depth)
    m = _raw_moments(features)
    C = 1.0 / depth
    L = {ij: _raw_row(m, *ij, C) for ij in ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))}
    a, xg, yg = features.a, features.xg, features.yg
    mu20, mu11, mu02 = features.mu[:3]
    L_xg = (L[(1, 0)] - xg * L[(0, 0)]) / a
    L_yg = (L[(0, 1)] - yg * L[(0, 0)]) / a
    L_mu20 = L[(2, 0)] - 2 * xg * L[(1, 0)] + xg * xg * L[(0, 0)]
    L_mu02 = L[(0, 2)] - 2 * yg * L[(0, 1)] + yg * yg * L[(0, 0)]
    L_mu11 = L[(1, 1)] - yg * L[(1, 0)] - xg * L[(0, 1)] + xg * yg * L[(0, 0)]
    d = (mu20 - mu02) ** 2 + 4 * mu11 * mu11
    L_alpha = ((mu20 - mu02) * L_mu11 - mu11 * (L_mu20 - L_mu02)) / d
    return np.vstack([L_xg, L_yg, L[(0, 0)], L_alpha])


def _normalize_rows(L: np.ndarray, features: Features, desired_area: float, desired_depth: float) -> np.ndarray:
    """Chain rule from [x_g, y_g, a, α] rows to [x_n, y_n, a_n, α] rows (any set of columns)."""
    if not (desired_area > 0 and desired_depth > 0):
        raise ValueError(f"normalized features need desired_area > 0 and desired_depth > 0, "
                         f"got {desired_area}, {desired_depth}")
    an = desired_depth * math.sqrt(desired_area / features.a)
    L_an = -an / (2 * features.a) * L[2]
    return np.vstack([an * L[0] + features.xg * L_an, an * L[1] + features.yg * L_an, L_an, L[3]])


def normalized_interaction(features: Features, depth: float, *, desired_area: float,
                           desired_depth: float) -> np.ndarray:
    """The 4×6 interaction matrix of s_n = [x_n, y_n, a_n, α] (Tahri & Chaumette 2005)."""
    return _normalize_rows(moment_interaction(features, depth), features, desired_area, desired_depth)


def servo_interaction(features: Features, depth: float, feature_set: str = "moments", *,
                      desired_area: float | None = None, desired_depth: float | None = None) -> np.ndarray:
    """The 4×4 matrix on [v_x, v_y, v_z, ω_z] (the paper's L), closed form from x_g, y_g, a only.

    Equals moment_interaction(...)[:, SERVO_COLUMNS] (or the normalized one); `desired_area`,
    `desired_depth` are required for feature_set="normalized"."""
    _check(features, depth)
    if feature_set not in FEATURE_SETS:
        raise ValueError(f"feature_set must be one of {FEATURE_SETS}, got {feature_set!r}")
    xg, yg, a, iz = features.xg, features.yg, features.a, 1.0 / depth
    L = np.array([[-iz, 0.0, xg * iz, yg],
                  [0.0, -iz, yg * iz, -xg],
                  [0.0, 0.0, 2 * a * iz, 0.0],
                  [0.0, 0.0, 0.0, -1.0]])
    if feature_set == "moments":
        return L
    if desired_area is None or desired_depth is None:
        raise ValueError("feature_set='normalized' needs desired_area and desired_depth")
    return _normalize_rows(L, features, desired_area, desired_depth)
