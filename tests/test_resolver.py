import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.kinematics import HOME
from vservo.resolution.critic import FuzzyCritic
from vservo.resolution.resolver import CriticResolver, DLSResolver, LQRResolver, PinvResolver, make_resolver

ARM = load_arm("powercube")
J_HOME = ARM.position_jacobian(HOME)[1]
CRITIC = FuzzyCritic.from_riccati(J_HOME)


def _all():
    return [CriticResolver(CRITIC, guard=False, limit_margin=0.0), PinvResolver(), DLSResolver(damping=1e-4),
            LQRResolver()]


def test_small_step_matches_each_formula():
    e = np.array([0.002, -0.001, 0.0015])
    x, J = ARM.position_jacobian(HOME)
    W = CRITIC.weights[0]
    expected = {
        "critic": J.T @ (W @ e),
        "pinv": np.linalg.pinv(J) @ e,
        "dls": J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(3), e),
    }
    from scipy.linalg import solve_discrete_are
    P = solve_discrete_are(np.eye(3), -J, 10 * np.eye(3), np.eye(6))
    expected["lqr"] = np.linalg.solve(np.eye(6) + J.T @ P @ J, J.T @ P @ e)
    for r in _all():
        dq = r.solve(HOME, e)
        np.testing.assert_allclose(dq[:6], expected[r.name], rtol=1e-6, atol=1e-12, err_msg=r.name)
        assert dq[6] == 0.0


def test_lqr_first_step_equals_critic_at_its_riccati_point():
    """At the reference configuration the Riccati-initialised critic is the exact LQR step (eq. 10 ⇔ DARE)."""
    e = np.array([0.01, 0.02, -0.01])
    np.testing.assert_allclose(CriticResolver(CRITIC, guard=False, limit_margin=0.0).solve(HOME, e),
                               LQRResolver().solve(HOME, e),
                               rtol=1e-8, atol=1e-12)


def test_tool_roll_step_compensates_theta1_to_6():
    rng = np.random.default_rng(0)
    for r in _all():
        for _ in range(3):
            q = HOME + rng.normal(scale=0.2, size=7)
            e = np.r_[rng.normal(scale=0.003, size=3), 0.02]
            dq = r.solve(q, e)
            w = ARM.jacobian(q)[3:] @ dq      # first-order rotation of the flange
            z = ARM.fk(q)[:3, 2]
            # the position part is that of the 3-D step; backtracking (halving) scales both alike
            d3 = r.solve(q, e[:3])[:6]
            np.testing.assert_allclose(dq[:6], d3, atol=1e-15)
            scale = 0.5 ** np.arange(13)
            assert np.min(np.abs(z @ w - 0.02 * scale)) < 1e-12, r.name


def test_never_commands_past_a_limit_and_reports_it():
    q = ARM.limits.upper - 1e-3
    q[6] = 0.0
    for r in _all():
        dq = r.solve(q, np.array([0.3, 0.3, -0.3]))
        assert ARM.limits.contains(q + dq), r.name
    # a step that pushes joint 1 past its limit
    r = PinvResolver()
    q = HOME.copy()
    q[0] = ARM.limits.upper[0] - 1e-4
    x, J = ARM.position_jacobian(q)
    e = J[:, 0] * 0.05
    dq = r.solve(q, e)
    assert r.last_violations >= 1 and q[0] + dq[0] <= ARM.limits.upper[0] + 1e-15


def test_per_step_cap():
    r = PinvResolver(max_step=0.05)
    dq = r.solve(HOME, np.array([0.4, 0.3, 0.2]))
    assert np.abs(dq).max() <= 0.05 + 1e-15


def test_guard_never_lets_a_first_order_step_grow_the_error():
    rng = np.random.default_rng(5)
    bad = FuzzyCritic.from_riccati(J_HOME)
    bad.weights = bad.weights * 8.0          # a critic that overshoots badly
    r = CriticResolver(bad, guard=True)
    checked = 0
    for _ in range(20):
        q = HOME + rng.normal(scale=0.2, size=7)
        e = rng.normal(scale=0.01, size=3)
        x, J = ARM.position_jacobian(q)
        dq = r.solve(q, e)
        if r.last_violations == 0:   # (a clamped step is no longer along the guarded direction)
            checked += 1
            assert np.linalg.norm(e - J @ dq[:6]) <= np.linalg.norm(e) + 1e-15
    assert checked >= 15


def test_bad_inputs():
    with pytest.raises(ValueError, match="7 entries"):
        PinvResolver().solve(np.zeros(6), np.zeros(3))
    with pytest.raises(ValueError, match="unknown resolver"):
        make_resolver("magic")


def test_shipped_critic_loads_and_steps():
    r = CriticResolver.default()
    dq = r.solve(HOME, np.array([0.01, 0.0, 0.0]))
    assert dq.shape == (7,) and np.all(np.isfinite(dq))


def test_no_step_ever_grows_the_true_error_even_from_random_postures():
    from vservo.resolution.critic import PAPER_REGION
    from vservo.resolution.evaluation import evaluate_pairs
    from vservo.resolution.postures import sample_pairs
    rng = np.random.default_rng(11)
    q0, goals = sample_pairs(ARM, rng, 40, "random", *PAPER_REGION)
    wild = FuzzyCritic.from_riccati(J_HOME)
    wild.weights = wild.weights * 6.0
    for r in [CriticResolver(wild, guard=False, limit_margin=0.0), PinvResolver(), DLSResolver()]:
        assert evaluate_pairs(r, q0, goals)["diverged"] == 0, r.name


def test_limit_margin_keeps_the_critic_off_the_clamp():
    rng = np.random.default_rng(2)
    r = CriticResolver(CRITIC)
    for _ in range(30):
        q = rng.uniform(ARM.limits.lower, ARM.limits.upper)
        dq = r.solve(q, rng.normal(scale=0.2, size=3))
        assert r.last_violations == 0
        assert ARM.limits.contains(q + dq)


def test_pose_steps_with_a_large_roll_are_taken_not_dropped():
    """A 6-D step whose rotation dominates its translation still moves the arm toward the goal
    (the guard's metric and the backtracking test agree)."""
    rng = np.random.default_rng(26)
    pose = CriticResolver(FuzzyCritic.from_riccati(ARM.jacobian(HOME)))
    for _ in range(20):
        q = HOME + rng.normal(scale=0.1, size=7)
        e = np.r_[rng.normal(scale=0.004, size=3), 0.0, 0.0, rng.choice([-1, 1]) * 0.04]
        dq = pose.solve(q, e)
        v = ARM.jacobian(q) @ dq
        assert np.any(dq) and np.linalg.norm(e - v) < np.linalg.norm(e)
