"""Exact-area anti-aliasing of planar polygons: the coverage of each pixel by a polygon.

Pixel (i, j) is the unit square [i − ½, i + ½] × [j − ½, j + ½] (pixel centres at integers, the
OpenCV convention of `hal.sim.scene`).  Its coverage by a polygon P is area(P ∩ pixel), exact to
rounding, computed from the cumulative area

    F(x, y) = area(P ∩ {X ≤ x, Y ≤ y}) = ∮_∂P g dX,   g(X, Y) = −min(Y, y)·[X ≤ x]

(Green's theorem: −∂g/∂Y = [Y < y]·[X ≤ x]), a sum over the edges of closed-form integrals of a
piecewise-linear function, evaluated at the pixel corners of a region of interest; then

    coverage(i, j) = F(i+½, j+½) − F(i−½, j+½) − F(i+½, j−½) + F(i−½, j−½).

The contour integral is signed: the sum of several contours is the area of their union when they
do not overlap and holes run the other way round (`polygon_coverage` orients each given polygon
so that its own area counts positive, unless `oriented` is set, and then takes the contours as given).
"""
from __future__ import annotations

import numpy as np

_FLAT = 1e-9  # |dY/dX| below which an edge is integrated as horizontal (no cancellation in G(h)/m)


def _edge_integral(xa: float, ya: float, xb: float, yb: float, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """∫ from xa to xb along the edge of g dX at the corners (xs (1, W), ys (H, 1)) (module doc)."""
    dx = xb - xa
    if dx == 0.0:
        return np.zeros((ys.shape[0], xs.shape[1]))
    m = (yb - ya) / dx
    u0, u1 = (xa, xb) if dx > 0 else (xb, xa)
    y_u0 = ya + m * (u0 - xa)
    U = np.clip(xs, u0, u1)
    L = U - u0                                           # (1, W) length of the edge left of x
    h0 = y_u0 - ys                                       # (H, 1) Y − y at u0
    if abs(m) < _FLAT:
        neg = L * np.minimum(h0 + 0.5 * m * L, 0.0)      # ∫ min(h, 0) dX with h ≈ its middle value
    else:
        hU = h0 + m * L                                  # (H, W) Y − y at U
        neg = (np.minimum(hU, 0.0) ** 2 - np.minimum(h0, 0.0) ** 2) / (2.0 * m)
    sign = 1.0 if dx > 0 else -1.0
    return -sign * (ys * L + neg)


def polygon_coverage(polygons, x0: int, y0: int, width: int, height: int, *, oriented: bool = False) -> np.ndarray:
    """Coverage (height, width) float64 in [0, 1] of pixels x0…x0+width−1, y0…y0+height−1 by the
    polygons (each (N, 2) vertices in pixels, N ≥ 3); see the module doc for several polygons."""
    xs = (x0 - 0.5 + np.arange(width + 1, dtype=float))[None, :]
    ys = (y0 - 0.5 + np.arange(height + 1, dtype=float))[:, None]
    F = np.zeros((height + 1, width + 1))
    for poly in polygons:
        v = np.asarray(poly, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:
            raise ValueError(f"polygon: need (N >= 3, 2) vertices, got shape {v.shape}")
        w = np.roll(v, -1, axis=0)
        if not oriented and float(np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1])) < 0.0:
            v, w = w[::-1], v[::-1]  # the same edges run the other way round
        for (xa, ya), (xb, yb) in zip(v, w, strict=True):
            F += _edge_integral(xa, ya, xb, yb, xs, ys)
    cov = F[1:, 1:] - F[:-1, 1:] - F[1:, :-1] + F[:-1, :-1]
    return np.clip(cov, 0.0, 1.0)
