"""Ridge least squares for a T-S critic's linear consequents: preconditioned conjugate gradients on the
normal equations, with compiled products that use the regressor's structure, in a fixed order.

A sample p (its firing rules idx_p,k and weights μ̄_p,k, a matrix V_p of r rows × m) predicts
V_p Σ_k μ̄_p,k X_{idx_p,k} from the consequents X (n_rules, m, c): its rows of the regressor are
φ_p = μ̄_pᵀ ⊗ V_p (μ̄_p,k V_p in the m columns of rule idx_p,k; never written out).  The fit is

    δ = argmin Σ_p ‖φ_p δ − R_p‖² + ρ ‖δ‖²,   ρ = ridge · mean diag(φᵀφ),

one column of δ per column of R.  Its normal matrix is Σ_p (μ̄_p μ̄_pᵀ) ⊗ V_pᵀV_p: the m×m block of two
rules is non-zero only where they fire together.  `ridge_cg` runs CG on the normal equations
(φᵀφ + ρI) δ = φᵀR from δ = 0, preconditioned by the column scaling 1/√(diag(φᵀφ) + ρ), for at most
`iterations` steps or until the normal residual falls by 10⁶ — the iterates of CGLS on φ — given the
product with φᵀφ by one of:

- `FuzzyRows` (SNAC's fit: one row per sample, V_p = ẽ_pᵀ): matrix-free, φᵀ(φ x) sample by sample —
  each row's prediction (parallel over samples), then each rule's sum over the rows it fires in (parallel
  over rules, each in sample order; `rule_incidence`);
- `NormalBlocks` (a posture critic's Riccati fit: V_p = G_p, m rows per posture): the normal matrix itself,
  accumulated chunk by chunk (its size is set by the rules, not by the number of samples), stored once per
  pair of rules that can fire together (rules whose knot indices differ by at most one on every premise,
  `block_pattern`), and multiplied rule by rule.

Every compiled loop writes each output entry from one thread in a fixed order and the vector algebra is
numpy's (no BLAS), so the result does not depend on a thread count.  Inside `with reporting(callback):`
every `ridge_cg` calls `callback(done, iterations)` after each iteration (and once more with done =
iterations when it stops early), so that a caller of a fit that does not take a callback can show its
progress.
"""
from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from contextvars import ContextVar

import numba
import numpy as np

_progress: ContextVar[Callable[[int, int], None] | None] = ContextVar("ridge_cg_progress", default=None)
_SERIAL = {"cache": True, "error_model": "numpy"}
_PARALLEL = {**_SERIAL, "parallel": True}


@contextlib.contextmanager
def reporting(callback: Callable[[int, int], None]) -> Iterator[None]:
    """`callback(done, iterations)` after each iteration of every `ridge_cg` run in the block."""
    token = _progress.set(callback)
    try:
        yield
    finally:
        _progress.reset(token)


def ridge_cg(normal: Callable[[np.ndarray], np.ndarray], diagonal: np.ndarray, rhs: np.ndarray, ridge: float,
             iterations: int) -> np.ndarray:
    """δ (shape of rhs: (n_rules, m, c)) minimising ‖φ δ − R‖² + ρ‖δ‖², from `normal(x)` = φᵀφ x,
    diag(φᵀφ) (n_rules, m) and rhs = φᵀR (see the module docstring)."""
    shape = rhs.shape
    column2 = diagonal.reshape(-1)
    rho = ridge * column2.mean()
    scale = 1.0 / np.sqrt(column2 + max(rho, 1e-300))
    g = np.array(rhs, dtype=float).reshape(len(column2), -1)       # the normal residual φᵀr − ρδ
    delta, p, sp = np.zeros_like(g), g * scale[:, None], np.empty_like(g)
    gamma = np.einsum("ij,ij->j", p, p)
    stop = 1e-12 * gamma
    report = _progress.get()
    for done in range(iterations):
        if np.all(gamma <= stop):
            break
        if report is not None and done:
            report(done, iterations)
        np.multiply(p, scale[:, None], out=sp)
        _cg_step(sp, normal(sp.reshape(shape)).reshape(g.shape), rho, scale, g, delta, p, gamma)
    if report is not None:
        report(iterations, iterations)
    return delta.reshape(shape)


@numba.njit(**_SERIAL)
def _cg_step(sp, w, rho, scale, g, delta, p, gamma):
    """One CG step per column j, given the scaled direction sp = S p and w = φᵀφ sp: α = γ/(spᵀw + ρ spᵀsp),
    δ += α sp, g −= α (w + ρ sp), s = S g, γ' = sᵀs, p = s + (γ'/γ) p; gamma ← γ'.  Fixed order."""
    rows, columns = g.shape
    for j in range(columns):
        den, den2 = 0.0, 0.0
        for i in range(rows):
            den += sp[i, j] * w[i, j]
            den2 += sp[i, j] * sp[i, j]
        alpha = gamma[j] / max(den + rho * den2, 1e-300)
        total = 0.0
        for i in range(rows):
            delta[i, j] += alpha * sp[i, j]
            g[i, j] -= alpha * (w[i, j] + rho * sp[i, j])
            s = g[i, j] * scale[i]
            total += s * s
        beta = total / max(gamma[j], 1e-300)
        for i in range(rows):
            p[i, j] = g[i, j] * scale[i] + beta * p[i, j]
        gamma[j] = total


@numba.njit(**_SERIAL)
def rule_incidence(idx: np.ndarray, n_rules: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(start (n_rules + 1), samples, slots (N·K)): the entries (n, k) of idx (N, K) whose rule is r are
    (samples[t], slots[t]) for t in start[r]..start[r + 1] − 1, in sample order (a stable counting sort)."""
    start = np.zeros(n_rules + 1, np.int64)
    for n in range(idx.shape[0]):
        for k in range(idx.shape[1]):
            start[idx[n, k] + 1] += 1
    for r in range(n_rules):
        start[r + 1] += start[r]
    fill = start[:-1].copy()
    samples, slots = np.empty(idx.size, np.int64), np.empty(idx.size, np.int64)
    for n in range(idx.shape[0]):
        for k in range(idx.shape[1]):
            t = fill[idx[n, k]]
            samples[t], slots[t] = n, k
            fill[idx[n, k]] += 1
    return start, samples, slots


@numba.njit(inline="always")
def _axpy(dst, src, w):
    """dst += w · src (1-D, equal lengths; a runtime length, which LLVM vectorises behind an alias check)."""
    for i in range(dst.shape[0]):
        dst[i] += w * src[i]


@numba.njit(inline="always")
def _outer_into(out, v, y):
    """out (m·c, row-major) = v yᵀ."""
    c = y.shape[0]
    for b in range(v.shape[0]):
        for i in range(c):
            out[b * c + i] = v[b] * y[i]


@numba.njit(**_PARALLEL)
def _predicted_outers(idx, mu, v, x, out):
    """out[n] = v_n (φ_n x)ᵀ (m·c), φ_n x = v_nᵀ Σ_k μ̄_n,k x[idx_n,k] (x (n_rules, m·c) row-major m×c),
    parallel over the samples."""
    m = v.shape[1]
    c = x.shape[1] // m
    for n in numba.prange(idx.shape[0]):
        mixed, y = np.zeros(m * c), np.empty(c)
        for k in range(idx.shape[1]):
            if mu[n, k] != 0.0:
                _axpy(mixed, x[idx[n, k]], mu[n, k])
        for i in range(c):
            total = 0.0
            for b in range(m):
                total += v[n, b] * mixed[b * c + i]
            y[i] = total
        _outer_into(out[n], v[n], y)


@numba.njit(**_PARALLEL)
def _outers(v, y, out):
    """out[n] = v_n y_nᵀ (m·c), parallel over the samples."""
    for n in numba.prange(v.shape[0]):
        _outer_into(out[n], v[n], y[n])


@numba.njit(**_PARALLEL)
def _incident_sums(start, samples, weights, rows, out):
    """out[r] = Σ_t weights[t] rows[samples[t]] over rule r's entries t (`rule_incidence`), parallel over the
    rules, each in sample order."""
    for r in numba.prange(out.shape[0]):
        acc = out[r]
        acc[:] = 0.0
        for t in range(start[r], start[r + 1]):
            if weights[t] != 0.0:
                _axpy(acc, rows[samples[t]], weights[t])


class FuzzyRows:
    """φ with one row per sample, φ_n = μ̄_nᵀ ⊗ v_nᵀ, kept as its
    factors: firing rules idx (N, K), weights mu (N, K), vectors v (N, m).  The samples are taken cell by
    cell (sorted by their lowest rule) so that the rules of a cell stay cached."""

    def __init__(self, idx: np.ndarray, mu: np.ndarray, v: np.ndarray, n_rules: int):
        self.order = np.argsort(idx.min(axis=1), kind="stable")
        self.idx = np.ascontiguousarray(idx[self.order], dtype=np.int64)
        self.mu = np.ascontiguousarray(mu[self.order], dtype=float)
        self.v = np.ascontiguousarray(v[self.order], dtype=float)
        self.n_rules = n_rules
        self.start, self.samples, slots = rule_incidence(self.idx, n_rules)
        self.weights = self.mu[self.samples, slots]

    def transpose_times(self, y: np.ndarray) -> np.ndarray:
        """φᵀ y for y (N, c) in the caller's sample order: (n_rules, m, c)."""
        y = np.ascontiguousarray(y[self.order], dtype=float)
        outers = np.empty((len(y), self.v.shape[1] * y.shape[1]))
        _outers(self.v, y, outers)
        return self._sums(self.weights, outers, y.shape[1])

    def normal(self, x: np.ndarray) -> np.ndarray:
        """φᵀφ x for x (n_rules, m, c)."""
        outers = np.empty((len(self.idx), x.shape[1] * x.shape[2]))
        _predicted_outers(self.idx, self.mu, self.v, np.ascontiguousarray(x).reshape(len(x), -1), outers)
        return self._sums(self.weights, outers, x.shape[2])

    def diagonal(self) -> np.ndarray:
        """diag(φᵀφ) (n_rules, m): Σ_n μ̄_n,k² v_n,c² for rule k, component c."""
        return self._sums(self.weights ** 2, self.v ** 2, 1)[:, :, 0]

    def _sums(self, weights, rows, columns):
        out = np.empty((self.n_rules, rows.shape[1]))
        _incident_sums(self.start, self.samples, weights, np.ascontiguousarray(rows), out)
        return out.reshape(self.n_rules, -1, columns)


#: The most bytes the normal blocks of a Riccati fit may take (`NormalBlocks`).
MAX_BLOCK_BYTES = 2 * 1024 ** 3
#: Samples added to `NormalBlocks` at a time by its callers: their working arrays stay a few megabytes.
SAMPLE_CHUNK = 8192


def block_pattern(zones: tuple) -> tuple[np.ndarray, np.ndarray, int]:
    """The pairs of rules of a posture grid (`zones` knots per premise, rules row-major) that can fire
    together: (pos (n_rules, 3^D) int32, offsets (3^D,), n_blocks).  Offset code o = Σ_j (δ_j + 1) 3^(D−1−j)
    (δ ∈ {−1, 0, 1}^D, the first premise most significant, as the rule numbering) names the neighbour
    r + offsets[o], offsets[o] = Σ_j δ_j stride_j; pos[r, o] is the index of that pair's block, −1 where the
    neighbour lies outside the grid.  A pair has one block, numbered at its lower rule: codes above the
    centre (3^D − 1)/2 lead to higher rules, and pos[r, o] = pos[r + offsets[o], 3^D − 1 − o]."""
    zones = np.asarray(zones, dtype=np.int64)
    d, n_rules = len(zones), int(np.prod(zones))
    strides = np.cumprod(np.concatenate([[1], zones[:0:-1]]))[::-1]
    deltas = np.stack(np.unravel_index(np.arange(3 ** d), (3,) * d), axis=1) - 1      # (3^D, D)
    valid = np.ones((n_rules, 3 ** d), dtype=bool)
    for j, digit in enumerate(np.unravel_index(np.arange(n_rules), tuple(zones))):
        neighbour = digit[:, None] + deltas[:, j]
        valid &= (neighbour >= 0) & (neighbour < zones[j])
    centre = (3 ** d - 1) // 2
    owned = valid.copy()
    owned[:, :centre] = False
    pos = np.full(valid.shape, -1, dtype=np.int32)
    pos[owned] = np.arange(int(owned.sum()))
    offsets = deltas @ strides
    rules, codes = np.nonzero(valid[:, :centre])
    pos[rules, codes] = pos[rules + offsets[codes], 3 ** d - 1 - codes]
    return pos, offsets, int(owned.sum())


def normal_blocks_bytes(zones: tuple, m: int) -> int:
    """Bytes `NormalBlocks` holds for a grid of `zones` and m×m consequents: of the Π_j (3 Z_j − 2) ordered
    pairs of rules that fire together, each unordered pair's m×m block once and each ordered pair's
    neighbour and block numbers; the position table."""
    zones = np.asarray(zones, dtype=np.int64)
    n_rules, pairs = int(np.prod(zones)), int(np.prod(3 * zones - 2))
    return 8 * m * m * (pairs + n_rules) // 2 + 8 * pairs + 4 * n_rules * 3 ** len(zones)


@numba.njit(**_SERIAL)
def _corner_codes(idx, strides, out):
    """out[p, a] = Σ_j c_j 3^(D−1−j) for the corner c ∈ {0, 1}^D of rule idx[p, a] in its cell (the cell's
    lowest rule is corner 0; rule − lowest = Σ_j c_j stride_j, decoded from the largest stride down)."""
    d = strides.shape[0]
    for p in range(idx.shape[0]):
        low = idx[p, 0]
        for a in range(idx.shape[1]):
            low = min(low, idx[p, a])
        for a in range(idx.shape[1]):
            rest, code = idx[p, a] - low, 0
            for j in range(d):
                code *= 3
                if rest >= strides[j]:
                    rest -= strides[j]
                    code += 1
            out[p, a] = code


@numba.njit(**_PARALLEL)
def _accumulate_blocks(idx, mu, H, B, codes, start, samples, slots, pos, centre, blocks, rhs):
    """blocks[pos[r, ·]] += μ̄_a μ̄_b H_p for every pair of firing rules r = idx[p, a] ≤ idx[p, b] of every
    sample p, and rhs[r] += μ̄_a B_p (H (N, m·m), B (N, m·c), blocks and rhs flat alike): parallel over the
    rules r (each block is its lower rule's), each in sample order (`rule_incidence`)."""
    for r in numba.prange(rhs.shape[0]):
        for t in range(start[r], start[r + 1]):
            p, a = samples[t], slots[t]
            if mu[p, a] == 0.0:
                continue
            _axpy(rhs[r], B[p], mu[p, a])
            row = centre - codes[p, a]
            for b in range(idx.shape[1]):
                if idx[p, b] >= r and mu[p, b] != 0.0:
                    _axpy(blocks[pos[r, row + codes[p, b]]], H[p], mu[p, a] * mu[p, b])


@numba.njit(inline="always")
def _product_into(acc, a, a_row, x, x_row, m, c):
    """acc (m·c) += A X with A = a[a_row] (m×m) and X = x[x_row] (m×c), both row-major."""
    for i in range(m):
        for b in range(m):
            f = a[a_row, i * m + b]
            for j in range(c):
                acc[i * c + j] += f * x[x_row, b * c + j]


@numba.njit(inline="always")
def _row_products(acc, first, last, numbers, neighbours, blocks, x, m, c):
    """acc (m·c) += Σ_t blocks[numbers[t]] x[neighbours[t]] for t in first..last − 1."""
    for t in range(first, last):
        _product_into(acc, blocks, numbers[t], x, neighbours[t], m, c)


@numba.njit(**_PARALLEL)
def _blocks_times(start, neighbours, numbers, blocks, x, out, m):
    """out[r] = Σ_t A_(r, neighbours[t]) x[neighbours[t]] over row r's pairs t (blocks[numbers[t]], m×m
    and symmetric; x, out (n_rules, m·c)), parallel over the rules; the 3-D and 6-D tasks' sizes compiled
    as constants (unrolled, vectorised)."""
    c = x.shape[1] // m
    for r in numba.prange(x.shape[0]):
        acc = np.zeros((1, m * c))
        if m == 3 and c == 3:
            _row_products(acc[0], start[r], start[r + 1], numbers, neighbours, blocks, x, 3, 3)
        elif m == 6 and c == 6:
            _row_products(acc[0], start[r], start[r + 1], numbers, neighbours, blocks, x, 6, 6)
        else:
            _row_products(acc[0], start[r], start[r + 1], numbers, neighbours, blocks, x, m, c)
        out[r] = acc[0]


class NormalBlocks:
    """The normal equations of a fit over a posture grid, φᵀφ = Σ_p (μ̄_p μ̄_pᵀ) ⊗ V_pᵀV_p and φᵀY =
    Σ_p μ̄_p ⊗ V_pᵀY_p, accumulated sample chunk by sample chunk (`add`): what they hold depends on the
    grid and m only (`normal_blocks_bytes`), not on the number of samples."""

    def __init__(self, zones: tuple, strides: np.ndarray, m: int, columns: int):
        need = normal_blocks_bytes(zones, m)
        if need > MAX_BLOCK_BYTES:
            raise ValueError(f"least squares: {int(np.prod(zones)):,} rules on a {m}-D task need about "
                             f"{need / 1024 ** 3:.1f} GiB for the normal equations, more than the "
                             f"{MAX_BLOCK_BYTES / 1024 ** 3:.0f} GiB allowed: use fewer zones")
        self.pos, offsets, n_blocks = block_pattern(zones)
        rules, codes = np.nonzero(self.pos >= 0)
        self.start = np.searchsorted(rules, np.arange(len(self.pos) + 1))
        self.neighbours, self.numbers = rules + offsets[codes], self.pos[rules, codes].astype(np.int64)
        self.strides = np.asarray(strides, dtype=np.int64)
        self.centre = (3 ** len(zones) - 1) // 2
        self.m, self.columns = m, columns
        self.blocks = np.zeros((n_blocks, m * m))
        self.rhs = np.zeros((len(self.pos), m, columns))
        self.target2 = 0.0

    def add(self, idx: np.ndarray, mu: np.ndarray, V: np.ndarray, Y: np.ndarray) -> None:
        """Add samples: firing rules idx, weights mu (N, 2^D), rows V (N, r, m) and targets Y (N, r, c);
        taken cell by cell (sorted by their lowest rule), so that a cell's blocks are reused while cached."""
        cells = np.argsort(idx.min(axis=1), kind="stable")
        idx = np.ascontiguousarray(idx[cells], dtype=np.int64)
        mu, V, Y = (np.asarray(a, dtype=float)[cells] for a in (mu, V, Y))
        codes = np.empty_like(idx)
        _corner_codes(idx, self.strides, codes)
        start, samples, slots = rule_incidence(idx, len(self.pos))
        H = np.ascontiguousarray(np.swapaxes(V, 1, 2) @ V).reshape(len(idx), -1)
        B = np.ascontiguousarray(np.swapaxes(V, 1, 2) @ Y).reshape(len(idx), -1)
        _accumulate_blocks(idx, np.ascontiguousarray(mu), H, B, codes, start, samples, slots, self.pos,
                           self.centre, self.blocks, self.rhs.reshape(len(self.pos), -1))
        self.target2 += float(np.einsum("nij,nij->", Y, Y))

    def normal(self, x: np.ndarray) -> np.ndarray:
        """φᵀφ x for x (n_rules, m, c)."""
        out = np.empty((len(x), x.shape[1] * x.shape[2]))
        _blocks_times(self.start, self.neighbours, self.numbers, self.blocks,
                      np.ascontiguousarray(x).reshape(len(x), -1), out, self.m)
        return out.reshape(x.shape)

    def diagonal(self) -> np.ndarray:
        """diag(φᵀφ) (n_rules, m)."""
        own = self.blocks[self.pos[:, self.centre]].reshape(-1, self.m, self.m)
        return np.diagonal(own, axis1=1, axis2=2).copy()

    def residual2(self, x: np.ndarray) -> float:
        """‖φ x − Y‖² = xᵀφᵀφx − 2 xᵀφᵀY + ‖Y‖² over the samples added."""
        return max(0.0, float(np.vdot(x, self.normal(x)) - 2.0 * np.vdot(x, self.rhs)) + self.target2)
