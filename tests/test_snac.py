import numpy as np

from vservo.critic import FuzzyCritic, FuzzyGrid, riccati_weights
from vservo.evaluation import evaluate_pairs
from rigmodel.kinematics import HOME, PowerCube
from vservo.postures import sample_pairs
from vservo.resolver import CriticResolver
from vservo.snac import ArmPlant, LinearPlant, TrainingConfig, train

ARM = PowerCube()


def test_linear_plant_converges_to_eq10():
    """Constant J: SNAC's fixed point is W = (I + P J R⁻¹ Jᵀ)⁻¹ P, reached from another Riccati start."""
    _, J = ARM.position_jacobian(HOME)
    W_star, _ = riccati_weights(J, 10 * np.eye(3), np.eye(6))
    _, J_other = ARM.position_jacobian(HOME + 0.3)
    grid = FuzzyGrid(zones=(2, 2, 2))
    critic = FuzzyCritic.from_riccati(J_other, grid, q=10.0)
    start_error = np.abs(critic.weights - W_star).max() / np.abs(W_star).max()
    config = TrainingConfig(points=64 * 60, steps=5, radii=(0.1,), batch=64, max_passes=1, seed=1)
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
    config = TrainingConfig(points=10_000, steps=20, batch=2_000, pool=1_000, seed=0)
    plant = ArmPlant(ARM, critic.grid.lower, critic.grid.upper, "home", config.pool, config.max_step,
                     np.random.default_rng(0))
    train(critic, plant, config)
    after = evaluate_pairs(CriticResolver(critic), q0, goals)
    assert after["median_mm"] < 0.5 * before["median_mm"]
    assert after["within_0.5mm"] > before["within_0.5mm"]
    assert critic.settings["training"]["points"] == 10_000


def test_pose_plant_is_the_pose_task_to_first_order():
    """e(k+1) − e(k) = −J u + O(u², ‖e‖·u) for e = [x_d − x; log(R_d Rᵀ)] and J = [J_v; J_ω]."""
    from vservo.critic import PAPER_REGION
    from vservo.snac import PosePlant
    rng = np.random.default_rng(0)
    plant = PosePlant(ARM, *PAPER_REGION, "home", 100, 0.5, rng)
    state = plant.sample(rng, 20, 0.001)          # goals 1 mm / ≤ 0.4 rad roll away
    q, goal, rot = state
    state = (q, goal, ARM.fk_batch(q)[:, :3, :3])  # start at the goal orientation: e_rot = 0
    x, e, J = plant.observe(state)
    u = rng.normal(scale=1e-6, size=(20, 7))
    _, e1, _ = plant.observe(plant.apply(state, u))
    predicted = -np.einsum("nij,nj->ni", J, u)
    assert np.abs((e1 - e) - predicted).max() < 1e-3 * np.abs(predicted).max()


def test_pose_plant_goals_roll_freely_and_barely_tilt():
    from vservo.critic import PAPER_REGION
    from rigmodel.kinematics import rotation_log
    from vservo.snac import PosePlant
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
