import re

import numpy as np
import pytest

from rigmodel.kinematics import HOME, PowerCube
from vservo.resolution.critic import FuzzyCritic, FuzzyGrid, riccati_weights
from vservo.resolution.evaluation import evaluate_pairs
from vservo.resolution.postures import sample_pairs
from vservo.resolution.resolver import CriticResolver
from vservo.resolution.snac import ArmPlant, LinearPlant, TrainingConfig, train

ARM = PowerCube()


def test_linear_plant_converges_to_eq10():
    """Constant J: SNAC's fixed point is W = (I + P J R⁻¹ Jᵀ)⁻¹ P, reached from another Riccati start."""
    _, J = ARM.position_jacobian(HOME)
    W_star, _ = riccati_weights(J, 10 * np.eye(3), np.eye(6))
    _, J_other = ARM.position_jacobian(HOME + 0.3)
    grid = FuzzyGrid(zones=(2, 2, 2))
    critic = FuzzyCritic.from_riccati(J_other, grid, q=10.0)
    start_error = np.abs(critic.weights - W_star).max() / np.abs(W_star).max()
    config = TrainingConfig(points=64 * 60, steps=5, radii=(0.1,), batch=64, max_passes=1, seed=1, validation=0)
    train(critic, LinearPlant(J, grid.lower, grid.upper), config)
    error = np.abs(critic.weights - W_star).max() / np.abs(W_star).max()
    assert start_error > 0.1
    assert error < 1e-6


def test_short_training_lowers_the_evaluation_error():
    _, J = ARM.position_jacobian(HOME)
    critic = FuzzyCritic.from_riccati(J)
    rng = np.random.default_rng(3)
    q0, goals = sample_pairs(ARM, rng, 60, "home", critic.grid.lower, critic.grid.upper)
    before = evaluate_pairs(CriticResolver(critic), q0, goals)
    config = TrainingConfig(points=2_000, steps=5, batch=500, pool=1_000, seed=0)  # median 1.73 → 0.018 mm
    plant = ArmPlant(ARM, critic.grid.lower, critic.grid.upper, "home", config.pool, config.max_step,
                     np.random.default_rng(0))
    train(critic, plant, config)
    after = evaluate_pairs(CriticResolver(critic), q0, goals)
    assert after["median_mm"] < 0.5 * before["median_mm"]
    assert after["within_0.5mm"] > before["within_0.5mm"]
    assert critic.settings["training"]["points"] == 2_000


def test_pose_plant_is_the_pose_task_to_first_order():
    """e(k+1) − e(k) = −J u + O(u², ‖e‖·u) for e = [x_d − x; log(R_d Rᵀ)] and J = [J_v; J_ω]."""
    from vservo.resolution.critic import PAPER_REGION
    from vservo.resolution.snac import PosePlant
    rng = np.random.default_rng(0)
    plant = PosePlant(ARM, *PAPER_REGION, "home", 100, 0.5, rng)
    state = plant.sample(rng, 20, 0.001)          # goals 1 mm / ≤ 0.4 rad roll away
    q, goal, rot = state
    state = (q, goal, ARM.fk_batch(q)[:, :3, :3])  # start at the goal orientation: e_rot = 0
    _, x, e, J = plant.observe(state)
    u = rng.normal(scale=1e-6, size=(20, 7))
    _, _, e1, _ = plant.observe(plant.apply(state, u)[0])
    predicted = -np.einsum("nij,nj->ni", J, u)
    assert np.abs((e1 - e) - predicted).max() < 1e-3 * np.abs(predicted).max()


def test_pose_plant_goals_roll_freely_and_barely_tilt():
    from rigmodel.kinematics import rotation_log
    from vservo.resolution.critic import PAPER_REGION
    from vservo.resolution.snac import PosePlant
    rng = np.random.default_rng(1)
    plant = PosePlant(ARM, *PAPER_REGION, "home", 200, 0.5, rng, max_roll=0.4, tilt_per_metre=0.5)
    q, goal, rot = plant.sample(rng, 500, 0.1)
    R = ARM.fk_batch(q)[:, :3, :3]
    phi = rotation_log(rot @ np.swapaxes(R, 1, 2))             # base-frame rotation start → goal
    axis = R[:, :, 2]
    roll = np.einsum("ni,ni->n", phi, axis)
    tilt = np.linalg.norm(phi - roll[:, None] * axis, axis=1)
    assert np.abs(roll).max() <= 0.4 + 1e-9 and np.abs(roll).max() > 0.3
    assert tilt.max() < 0.06
    assert np.all(np.linalg.norm(goal - ARM.fk_batch(q)[:, :3, 3], axis=1) <= 0.1 + 1e-12)


def test_progress_counts_every_pass_and_ends_at_its_total():
    """3 passes per zone: the plan starts at all of them and drops the passes a converged zone skips."""
    _, J = ARM.position_jacobian(HOME)
    _, J_other = ARM.position_jacobian(HOME + 0.3)  # a start away from the fixed point: no zone converges early
    grid = FuzzyGrid(zones=(2, 2, 2))
    calls = []
    config = TrainingConfig(points=2 * 64, steps=4, radii=(0.05, 0.1), batch=64, max_passes=3, tol=1e-12, seed=2)
    summary = train(FuzzyCritic.from_riccati(J_other, grid), LinearPlant(J, grid.lower, grid.upper), config,
                    lambda done, planned, text: calls.append((done, planned)))
    assert calls[0][1] == config.planned_transitions == 64 * 4 * 2 * 3
    assert calls[-1] == (summary["transitions"], summary["transitions"]) == (64 * 4 * 6, 64 * 4 * 6)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    calls.clear()
    loose = TrainingConfig(points=2 * 64, steps=4, radii=(0.05, 0.1), batch=64, max_passes=3, tol=1.0, seed=2)
    summary = train(FuzzyCritic.from_riccati(J_other, grid), LinearPlant(J, grid.lower, grid.upper), loose,
                    lambda done, planned, text: calls.append((done, planned)))
    assert summary["transitions"] == 64 * 4 * 2 and calls[-1] == (64 * 4 * 2, 64 * 4 * 2)  # one pass per zone


@pytest.mark.parametrize("field, value, words", [
    ("points", 0, "points must be an integer in 1..10,000,000"), ("steps", 10 ** 6, "steps must be"),
    ("learning_rate", float("nan"), "learning_rate must be a finite number in (0, 1]"),
    ("learning_rate", -0.5, "learning_rate"), ("radii", (0.1, -1.0), "radii[1] must be"), ("radii", (), "1 to 20"),
    ("postures", "sideways", "choose one of home, random"), ("max_step", 0.0, "max_step"),
    ("points", 10_000_000, "transitions, more than the 1,000,000,000 allowed"),
])
def test_config_is_checked_by_meaning(field, value, words):
    with pytest.raises(ValueError, match=re.escape(words)):
        TrainingConfig(**{field: value})


def test_too_many_zones_for_the_memory_bound_is_refused_before_training():
    from vservo.resolution.snac import check_resources
    critic = FuzzyCritic.from_riccati(ARM.jacobian(HOME), FuzzyGrid(zones=(12, 12, 12)))
    with pytest.raises(ValueError, match=r"GiB for the least-squares fit, more than the 2 GiB allowed"):
        check_resources(critic, TrainingConfig())
