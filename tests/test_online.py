"""Bounded online SNAC updates of a posture critic (`vservo.resolution.online`)."""
import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.kinematics import HOME
from vservo.resolution.critic import FuzzyCritic, PostureGrid
from vservo.resolution.online import OnlineCritic
from vservo.resolution.resolver import CriticResolver

ARM = load_arm("powercube")
GRID = PostureGrid.uniform(ARM.limits.lower, ARM.limits.upper, 4)


def online(**kwargs):
    return OnlineCritic(CriticResolver(FuzzyCritic.from_riccati_nodes(ARM, GRID, "position", q=100.0)), **kwargs)


def transition(o, q, goal):
    e = goal - ARM.position_jacobian(q)[0]
    dq = o.solve(q, e)
    q_next = q + dq
    return q, e, dq, q_next, goal - ARM.position_jacobian(q_next)[0]


def test_updates_touch_only_the_firing_rules_stay_in_the_trust_region_and_reach_the_compiled_step():
    o = online(learning_rate=1.0, max_change=1.0, trust=0.05)
    rng = np.random.default_rng(0)
    q = np.zeros(7)
    q[list(GRID.joints)] = [k[1 + j % 2] for j, k in enumerate(GRID.knots)]  # an interior rule: W̄ ≈ dead-beat
    goal = ARM.position_jacobian(q)[0] + np.array([0.01, -0.005, 0.008])
    before = o.resolver.solve(q, goal - ARM.position_jacobian(q)[0])
    firing, updated = set(), 0
    for _ in range(30):
        start = q + rng.normal(scale=1e-3, size=7)
        firing |= set(GRID.active(start[None])[0][0].tolist())
        updated += o.adapt(*transition(o, start, goal))
    assert updated > 0 and o.updates == updated
    moved = np.flatnonzero(np.any(o.critic.weights != o.trained, axis=(1, 2)))
    assert len(moved) and set(moved.tolist()) <= firing
    drift = np.linalg.norm((o.critic.weights - o.trained).reshape(len(o.trained), -1), axis=1)
    assert np.all(drift <= 0.05 * o._norms + 1e-12)
    after = o.resolver.solve(q, goal - ARM.position_jacobian(q)[0])
    assert not np.allclose(before, after)  # the compiled step reads the adapted weights


def test_transitions_the_model_does_not_describe_are_skipped():
    o = online()
    q = HOME.copy()
    goal = ARM.position_jacobian(q)[0] + np.array([0.3, 0.2, 0.1])  # farther than max_error
    assert not o.adapt(*transition(o, q, goal)) and o.skipped == 1
    q = np.zeros(7)
    q[list(GRID.joints)] = [k[1 + j % 2] for j, k in enumerate(GRID.knots)]
    q, e, dq, q_next, e_next = transition(o, q, ARM.position_jacobian(q)[0] + 0.01)
    assert not o.adapt(q, e, 0.5 * dq, q_next, e_next)  # a step the critic did not make
    assert np.array_equal(o.critic.weights, o.trained)


def test_bad_settings_and_the_paper_critic_are_refused():
    with pytest.raises(ValueError, match="learning_rate"):
        online(learning_rate=0.0)
    with pytest.raises(ValueError, match="posture critic"):
        OnlineCritic(CriticResolver(FuzzyCritic.from_riccati(ARM.position_jacobian(HOME)[1])))
