"""Ridge least squares on a sparse regressor by preconditioned CGLS, in a fixed order.

    δ = argmin ‖φ δ − r‖² + ρ ‖δ‖²,   ρ = ridge · mean diag(φᵀφ),

one column of δ per column of r.  CGLS (conjugate gradients on the normal equations without
forming φᵀφ) from δ = 0, preconditioned by the column scaling 1/√(diag(φᵀφ) + ρ), for at most
`iterations` steps or until the normal residual falls by 10⁶.  Every product runs in scipy's
sparse kernels and numpy's sums, single-threaded, in a fixed order, so the result does not depend
on a BLAS thread count.  The fits of SNAC (`vservo.resolution.snac`) and of a posture critic's Riccati start
(`vservo.resolution.critic`) use it.  Inside `with reporting(callback):` every `ridge_step` calls
`callback(done, iterations)` after each iteration (and once more with done = iterations when it
stops early), so that a caller of a fit that does not take a callback can show its progress.
"""
from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextvars import ContextVar

import numpy as np
from scipy import sparse

_progress: ContextVar[Callable[[int, int], None] | None] = ContextVar("ridge_step_progress", default=None)


@contextlib.contextmanager
def reporting(callback: Callable[[int, int], None]) -> Iterator[None]:
    """`callback(done, iterations)` after each iteration of every `ridge_step` run in the block."""
    token = _progress.set(callback)
    try:
        yield
    finally:
        _progress.reset(token)


def fuzzy_regressor(idx: np.ndarray, mu: np.ndarray, v: np.ndarray, n_rules: int) -> sparse.csr_matrix:
    """The regressor of a T-S critic's linear consequents, λ = Σ_k μ̄_k W_k v: row n holds μ̄_n,k v_n,c at
    column idx_n,k·m + c (idx, mu (N, K) the firing rules and their weights, v (N, m)), so that
    φ X with X[(rule, c), i] = W_rule[i, c] is row n's λ."""
    rows, firing = idx.shape
    m = v.shape[1]
    width = firing * m
    cols = (idx[:, :, None] * m + np.arange(m)).reshape(-1)
    vals = (mu[:, :, None] * v[:, None, :]).reshape(-1)
    return sparse.csr_matrix((vals, cols, np.arange(0, rows * width + 1, width)), shape=(rows, n_rules * m))


def ridge_step(phi: sparse.csr_matrix, residual: np.ndarray, ridge: float, iterations: int = 30) -> np.ndarray:
    """δ (columns, k) minimising ‖φ δ − residual‖² + ρ‖δ‖² (see the module docstring)."""
    phi_t = phi.T.tocsr()
    column2 = np.asarray(phi.multiply(phi).sum(axis=0)).reshape(-1)
    rho = ridge * column2.mean()
    scale = (1.0 / np.sqrt(column2 + max(rho, 1e-300)))[:, None]
    residual = np.array(residual, dtype=float)
    delta = np.zeros((phi.shape[1], residual.shape[1]))
    s = (phi_t @ residual) * scale
    p = s.copy()
    gamma = np.einsum("ij,ij->j", s, s)
    stop = 1e-12 * gamma
    report = _progress.get()
    for done in range(iterations):
        if np.all(gamma <= stop):
            break
        if report is not None and done:
            report(done, iterations)
        sp = p * scale
        q = phi @ sp
        alpha = gamma / np.maximum(np.einsum("ij,ij->j", q, q) + rho * np.einsum("ij,ij->j", sp, sp), 1e-300)
        delta += alpha * sp
        residual -= alpha * q
        s = (phi_t @ residual - rho * delta) * scale
        gamma, previous = np.einsum("ij,ij->j", s, s), gamma
        p = s + (gamma / np.maximum(previous, 1e-300)) * p
    if report is not None:
        report(iterations, iterations)
    return delta
