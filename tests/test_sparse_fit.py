"""The critic's least squares (vservo.resolution.sparse_fit) against the regressor written out densely."""
import numpy as np
import pytest

from rigmodel.kinematics import PowerCube
from vservo.resolution.critic import PostureGrid
from vservo.resolution.sparse_fit import (
    FuzzyRows,
    NormalBlocks,
    block_pattern,
    normal_blocks_bytes,
    ridge_cg,
)

ARM = PowerCube()
GRID = PostureGrid.uniform(ARM.limits.lower, ARM.limits.upper, (3, 4, 3, 3, 4))


def firing(n, seed):
    rng = np.random.default_rng(seed)
    return GRID.active(rng.uniform(ARM.limits.lower, ARM.limits.upper, size=(n, 7)))


def dense_rows(idx, mu, V):
    """φ written out: sample p's rows V_p (r × m) times μ̄_p,k at the columns of rule idx_p,k (rule-major, m each)."""
    n, r, m = V.shape
    phi = np.zeros((n * r, GRID.n_rules * m))
    for p in range(n):
        for rule, w in zip(idx[p], mu[p]):
            phi[p * r:(p + 1) * r, rule * m:(rule + 1) * m] += w * V[p]
    return phi


def test_fuzzy_rows_are_the_regressor_written_out():
    idx, mu = firing(300, 1)
    rng = np.random.default_rng(2)
    v, y, x = rng.normal(size=(300, 3)), rng.normal(size=(300, 3)), rng.normal(size=(GRID.n_rules, 3, 3))
    phi = dense_rows(idx, mu, v[:, None, :])
    rows = FuzzyRows(idx, mu, v, GRID.n_rules)
    flat = x.reshape(-1, 3)
    np.testing.assert_allclose(rows.transpose_times(y).reshape(-1, 3), phi.T @ y, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.normal(x).reshape(-1, 3), phi.T @ (phi @ flat), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rows.diagonal().reshape(-1), np.sum(phi ** 2, axis=0), rtol=1e-12, atol=1e-14)


def test_the_normal_blocks_accumulated_in_chunks_are_the_dense_normal_equations():
    idx, mu = firing(400, 3)
    rng = np.random.default_rng(4)
    V, Y = rng.normal(size=(400, 3, 3)), rng.normal(size=(400, 3, 3))
    normal = NormalBlocks(GRID.zones, GRID.strides, 3, 3)
    for start in range(0, 400, 128):  # chunks of postures: what the sum holds does not depend on them
        part = slice(start, start + 128)
        normal.add(idx[part], mu[part], V[part], Y[part])
    phi = dense_rows(idx, mu, V)
    x = rng.normal(size=(GRID.n_rules, 3, 3))
    flat, target = x.reshape(-1, 3), Y.reshape(-1, 3)
    np.testing.assert_allclose(normal.normal(x).reshape(-1, 3), phi.T @ (phi @ flat), rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(normal.rhs.reshape(-1, 3), phi.T @ target, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(normal.diagonal().reshape(-1), np.sum(phi ** 2, axis=0), rtol=1e-12)
    assert normal.residual2(x) == pytest.approx(np.sum((phi @ flat - target) ** 2), rel=1e-10)


def test_each_pair_of_rules_that_fire_together_has_one_block():
    pos, offsets, n_blocks = block_pattern(GRID.zones)
    centre = (pos.shape[1] - 1) // 2
    rules, codes = np.nonzero(pos >= 0)
    np.testing.assert_array_equal(pos[rules, codes], pos[rules + offsets[codes], pos.shape[1] - 1 - codes])
    assert n_blocks == len(np.unique(pos[pos >= 0])) == (np.prod(3 * np.array(GRID.zones) - 2) + GRID.n_rules) // 2
    idx, _ = firing(200, 5)  # every pair of rules firing at a sample has a block
    for row in idx:
        for a in row:
            assert all(pos[a, centre + code] >= 0 for code in
                       [int(np.dot(np.unravel_index(b, GRID.zones), 3 ** np.arange(5)[::-1])
                            - np.dot(np.unravel_index(a, GRID.zones), 3 ** np.arange(5)[::-1])) for b in row])
    assert normal_blocks_bytes(GRID.zones, 3) > 8 * 9 * n_blocks


def test_ridge_cg_reaches_the_ridge_solution_of_the_normal_equations():
    idx, mu = firing(3000, 6)
    rng = np.random.default_rng(7)
    v, y = rng.normal(size=(3000, 3)), rng.normal(size=(3000, 3))
    rows = FuzzyRows(idx, mu, v, GRID.n_rules)
    phi = dense_rows(idx, mu, v[:, None, :])
    gram = phi.T @ phi
    ridge = 1e-2
    rho = ridge * np.mean(np.diag(gram))
    exact = np.linalg.solve(gram + rho * np.eye(len(gram)), phi.T @ y)
    delta = ridge_cg(rows.normal, rows.diagonal(), rows.transpose_times(y), ridge, iterations=2000)
    # CG stops when its residual has fallen by 10⁶
    np.testing.assert_allclose(delta.reshape(-1, 3), exact, rtol=0, atol=1e-5 * np.abs(exact).max())


def test_a_grid_whose_normal_equations_would_not_fit_is_refused_naming_the_rules():
    with pytest.raises(ValueError, match="rules on a 6-D task need about .* GiB .* use fewer zones"):
        NormalBlocks((40,) * 5, np.ones(5, int), 6, 6)
