"""Interaction matrices of image moments and points, for a planar target parallel to the image at depth Z.

ṡ = L·v_c, v_c = [v_x, v_y, v_z, ω_x, ω_y, ω_z] the camera body twist (the target is fixed).
Chaumette 2004 ("Image moments: a general and useful set of features for visual
servoing", IEEE T-RO 20(4)), with the plane 1/Z = A x + B y + C and here A = B = 0, C = 1/Z.
Central moments μ_ij (normalized coordinates, n_ij = μ_ij/a):
  L_μij = [0, 0, (i+j+2) C μ_ij,
           (i+j+3) μ_{i,j+1} + i x_g μ_{i−1,j+1} + (i+2j+3) y_g μ_ij − 4i n11 μ_{i−1,j} − 4j n02 μ_{i,j−1},
           −(i+j+3) μ_{i+1,j} − (2i+j+3) x_g μ_ij − j y_g μ_{i+1,j−1} + 4i n20 μ_{i−1,j} + 4j n11 μ_{i,j−1},
           i μ_{i−1,j+1} − j μ_{i+1,j−1}]
(orders i + j need the moments of order i + j + 1).  Centroid, area and orientation:
  L_xg = [−1/Z, 0, x_g/Z, x_g y_g + 4n11, −(1 + x_g² + 4n20), y_g]
  L_yg = [0, −1/Z, y_g/Z, 1 + y_g² + 4n02, −x_g y_g − 4n11, −x_g]
  L_a  = [0, 0, 2a/Z, 3a y_g, −3a x_g, 0]
  L_α  = [0, 0, 0, α_ωx, α_ωy, −1],  α = ½ atan2(2μ11, μ20 − μ02) ⇒
         (α_ωx, α_ωy) = ((μ20 − μ02) L_μ11 − μ11 (L_μ20 − L_μ02)) / ((μ20 − μ02)² + 4μ11²)  (ω_x, ω_y columns)
(ViSP's vpFeatureMomentCentroid / Area / Alpha with A = B = 0).  Features given by value
(no central moments) have unknown ω_x, ω_y columns: NaN there, the other columns exact.
A point (x, y) at depth Z (Chaumette & Hutchinson 2006):
  L_x = [−1/Z, 0, x/Z, x y, −(1 + x²), y],   L_y = [0, −1/Z, y/Z, 1 + y², −x y, −x].
"""
from __future__ import annotations

import math

import numpy as np

from vservo.vision.features import Features

SERVO_COLUMNS = (0, 1, 2, 5)  # the paper's law: v_x, v_y, v_z, ω_z
NAN = float("nan")


def check_features(features: Features, depth: float) -> None:
    if not features.valid:
        raise ValueError(f"interaction matrix of invalid features: {features.reason}")
    if not (math.isfinite(depth) and depth > 0):
        raise ValueError(f"depth must be a finite positive number of metres, got {depth}")


def central_array(features: Features, order: int) -> np.ndarray:
    """μ_pq as an array [p, q] up to `order` (from `central`, or from `mu` for order ≤ 3)."""
    if features.order < order:
        raise ValueError(f"this interaction matrix needs the central moments up to order {order}; the "
                         f"features have order {features.order} (extract them with order={order})")
    if features.central is not None:
        return features.central
    mu = np.zeros((4, 4))
    mu[0, 0] = features.a
    (mu[2, 0], mu[1, 1], mu[0, 2], mu[3, 0], mu[2, 1], mu[1, 2], mu[0, 3]) = features.mu
    return mu


def central_moment_row(mu: np.ndarray, xg: float, yg: float, depth: float, i: int, j: int) -> np.ndarray:
    """L_μij (module docstring) from the central moments `mu` [p, q] (order ≥ i + j + 1)."""
    def g(p, q):
        return mu[p, q] if p >= 0 and q >= 0 else 0.0

    a = mu[0, 0]
    n20, n11, n02 = mu[2, 0] / a, mu[1, 1] / a, mu[0, 2] / a
    s = i + j
    return np.array([0.0, 0.0, (s + 2) * g(i, j) / depth,
                     (s + 3) * g(i, j + 1) + i * xg * g(i - 1, j + 1) + (i + 2 * j + 3) * yg * g(i, j)
                     - 4 * i * n11 * g(i - 1, j) - 4 * j * n02 * g(i, j - 1),
                     -(s + 3) * g(i + 1, j) - (2 * i + j + 3) * xg * g(i, j) - j * yg * g(i + 1, j - 1)
                     + 4 * i * n20 * g(i - 1, j) + 4 * j * n11 * g(i, j - 1),
                     i * g(i - 1, j + 1) - j * g(i + 1, j - 1)])


def centroid_rows(features: Features, depth: float) -> np.ndarray:
    """[L_xg; L_yg] (2, 6)."""
    check_features(features, depth)
    xg, yg, iz = features.xg, features.yg, 1.0 / depth
    wx_x = wy_x = wx_y = wy_y = NAN
    if features.mu is not None:
        n20, n11, n02 = (m / features.a for m in features.mu[:3])
        wx_x, wy_x = xg * yg + 4 * n11, -(1 + xg * xg + 4 * n20)
        wx_y, wy_y = 1 + yg * yg + 4 * n02, -xg * yg - 4 * n11
    return np.array([[-iz, 0.0, xg * iz, wx_x, wy_x, yg],
                     [0.0, -iz, yg * iz, wx_y, wy_y, -xg]])


def area_row(features: Features, depth: float) -> np.ndarray:
    check_features(features, depth)
    a, iz = features.a, 1.0 / depth
    return np.array([0.0, 0.0, 2 * a * iz, 3 * a * features.yg, -3 * a * features.xg, 0.0])


def alpha_row(features: Features, depth: float) -> np.ndarray:
    check_features(features, depth)
    if features.mu is None:
        return np.array([0.0, 0.0, 0.0, NAN, NAN, -1.0])
    mu = central_array(features, 3)
    L20, L11, L02 = (central_moment_row(mu, features.xg, features.yg, depth, i, j)
                     for i, j in ((2, 0), (1, 1), (0, 2)))
    mu20, mu11, mu02 = mu[2, 0], mu[1, 1], mu[0, 2]
    d = (mu20 - mu02) ** 2 + 4 * mu11 * mu11
    w = ((mu20 - mu02) * L11 - mu11 * (L20 - L02)) / d
    return np.array([0.0, 0.0, 0.0, w[3], w[4], -1.0])


def moment_interaction(features: Features, depth: float) -> np.ndarray:
    """The 4×6 interaction matrix of s = [x_g, y_g, a, α] (NaN in ω_x, ω_y without central moments)."""
    return np.vstack([centroid_rows(features, depth), area_row(features, depth), alpha_row(features, depth)])


def point_rows(points, depth) -> np.ndarray:
    """(2N, 6): [L_x1; L_y1; L_x2; …] of the points (N, 2) at depths `depth` (scalar or (N,))."""
    pts = np.asarray(points, float)
    z = np.broadcast_to(np.asarray(depth, float), (len(pts),))
    if not np.all(np.isfinite(z) & (z > 0)):
        raise ValueError(f"point depths must be finite and > 0, got {z}")
    x, y, iz = pts[:, 0], pts[:, 1], 1.0 / z
    zero = np.zeros_like(x)
    Lx = np.stack([-iz, zero, x * iz, x * y, -(1 + x * x), y], axis=1)
    Ly = np.stack([zero, -iz, y * iz, 1 + y * y, -x * y, -x], axis=1)
    return np.stack([Lx, Ly], axis=1).reshape(-1, 6)
