import numpy as np
import pytest

from rigmodel.kinematics import HOME, PowerCube
from vservo.resolution.critic import FuzzyCritic, FuzzyGrid, riccati_weights

ARM = PowerCube()
J_HOME = ARM.position_jacobian(HOME)[1]


def test_riccati_weights_are_eq10_and_p_minus_q():
    Q, R = 10 * np.eye(3), np.eye(6)
    W, P = riccati_weights(J_HOME, Q, R)
    # DARE residual with A = I, B = −J
    B = -J_HOME
    res = P - (Q + P - P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P))
    assert np.abs(res).max() < 1e-9 * np.abs(P).max()
    np.testing.assert_allclose(W, np.linalg.inv(np.eye(3) + P @ B @ B.T) @ P, rtol=1e-10)
    np.testing.assert_allclose(W, P - Q, atol=1e-9)


def test_memberships_normalised_and_two_zones_prominent():
    g = FuzzyGrid()
    x = np.array([[0.2 + 0.0625, 0.0, 0.15]])  # midway between two x-zones, on a y and z centre
    mu = g.memberships(x).reshape(5, 5, 5)
    assert np.isclose(mu.sum(), 1.0)
    along_x = mu[:, 2, 2] / mu[:, 2, 2].sum()
    assert np.isclose(along_x[0], along_x[1]) and along_x[0] > 0.45 and along_x[2] < 0.02
    far = g.memberships(np.array([[50.0, -50.0, 50.0]]))
    assert np.all(np.isfinite(far)) and np.isclose(far.sum(), 1.0)


def test_kernel_matches_batched_costate():
    from vservo.resolution import kernels
    rng = np.random.default_rng(1)
    c = FuzzyCritic.from_riccati(J_HOME)
    c.weights = c.weights + rng.normal(scale=0.3, size=c.weights.shape)
    params = c.kernel_params(guard=False)
    arm = kernels.pack_arm(ARM, 10.0)
    for _ in range(5):
        q = HOME + rng.normal(scale=0.1, size=7)
        e = rng.normal(scale=0.01, size=3)
        x, J = ARM.position_jacobian(q)
        lam = c.costate_batch(q[None], x[None], e[None])[0]
        dq, violations = kernels.critic_step(q, e, arm, *params)
        assert violations == 0
        np.testing.assert_allclose(dq[:6], J.T @ lam, rtol=1e-10, atol=1e-13)


def test_save_load_round_trip(tmp_path):
    c = FuzzyCritic.from_riccati(J_HOME, FuzzyGrid(zones=(3, 4, 5)), settings={"note": "x"})
    c.save(tmp_path / "c.npz")
    d = FuzzyCritic.load(tmp_path / "c.npz")
    np.testing.assert_array_equal(d.weights, c.weights)
    assert d.grid.zones == (3, 4, 5) and d.settings == {"note": "x", "robot": "powercube"}  # files before per-arm ones


def _write(path, **overrides):
    c = FuzzyCritic.from_riccati(J_HOME)
    fields = dict(format_version=1, kind="vservo-fuzzy-critic", lower=c.grid.lower, upper=c.grid.upper,
                  zones=np.array(c.grid.zones), width=0.5, weights=c.weights, Q=c.Q, r=c.r, settings="{}")
    fields.update(overrides)
    np.savez(path, **{k: v for k, v in fields.items() if v is not None})


@pytest.mark.parametrize("overrides, message", [
    ({"format_version": 7}, "version 7"),
    ({"weights": np.zeros((124, 3, 3))}, "shape"),
    ({"weights": np.full((125, 3, 3), np.nan)}, "NaN"),
    ({"Q": None}, "lacks field"),
    ({"kind": "something-else"}, "kind"),
])
def test_bad_files_are_refused(tmp_path, overrides, message):
    path = tmp_path / "bad.npz"
    _write(path, **overrides)
    with pytest.raises(ValueError, match=message):
        FuzzyCritic.load(path)


def test_corrupt_file_is_refused(tmp_path):
    path = tmp_path / "corrupt.npz"
    path.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="corrupt.npz"):
        FuzzyCritic.load(path)
