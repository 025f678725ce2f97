"""The critic's trained costates of the secondary objectives (`vservo.resolution.costate`): the Riccati start
against scipy's DARE in null-space coordinates, the compiled SNAC targets against numpy, the control path (task
step kept within the critic's leak bound, the start moving as the gradient law), SNAC's safeguarded training,
the file round trip and its refusals, and the CLI."""
import contextlib
import json

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from vservo.cli import main
from vservo.commands.train import COSTATE_OBJECTIVES as PARSER_OBJECTIVES
from vservo.commands.train import COSTATE_POINTS, operating_box
from vservo.resolution import costate, kernels, secondary
from vservo.resolution.arms import default_arm
from vservo.resolution.critic import COSTATE_OBJECTIVES, FuzzyCritic
from vservo.resolution.resolver import CriticResolver, load_critic
from vservo.resolution.snac import PosePlant, TrainingConfig

ARM = default_arm()
OBJECTIVES = ("limits", "manipulability", "posture")


@pytest.fixture(scope="module")
def pose_critic():
    return load_critic(None, "pose", ARM)


def _with_start(critic, objective):
    critic = FuzzyCritic(critic.grid, critic.weights, critic.Q, critic.r, dict(critic.settings))
    critic.costates[objective] = costate.riccati_costate(critic, ARM, objective)
    return critic


def test_the_copies_for_the_parser_agree():
    assert PARSER_OBJECTIVES == COSTATE_OBJECTIVES == OBJECTIVES
    assert COSTATE_POINTS == costate.COSTATE_TRAINING["points"]


# ---------------------------------------------------------------------------- the Riccati start
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_the_riccati_start_is_the_null_space_dare_of_scipy(pose_critic, objective):
    """At sampled rules: V = R Z R_z⁻¹ W_y Zᵀ with P = scipy's DARE(A = I, B = I, Q = c I, R_z = ZᵀRZ) on an
    orthonormal null-space basis Z, W_y = R_z (R_z + P)⁻¹ P; and R⁻¹V = k N, k the gradient law's gain."""
    V = costate.riccati_costate(pose_critic, ARM, objective)
    c, r = costate.cost_weight(objective, pose_critic.r), pose_critic.r[0]
    grid = pose_critic.grid
    for rule in np.random.default_rng(0).choice(grid.n_rules, size=5, replace=False):
        q = np.zeros(ARM.n)
        q[list(grid.joints)] = grid.centers()[rule]
        J = ARM.jacobian(q)
        _, s, vt = np.linalg.svd(J)
        Z = vt[int(np.sum(s > 1e-10)):].T
        Rz = Z.T @ (r * np.eye(ARM.n)) @ Z
        P = solve_discrete_are(np.eye(len(Rz)), np.eye(len(Rz)), c * np.eye(len(Rz)), Rz)
        Wy = Rz @ np.linalg.solve(Rz + P, P)
        expected = r * Z @ np.linalg.solve(Rz, Wy) @ Z.T
        np.testing.assert_allclose(V[rule], expected, atol=1e-10)
        N = np.eye(ARM.n) - np.linalg.pinv(J) @ J
        np.testing.assert_allclose(V[rule] / r, secondary.GAINS[objective] * N, atol=1e-10)


def test_the_start_is_the_fixed_point_of_the_costate_equation_in_the_linear_case():
    """For a constant J and h = ½‖θ‖²: θ(k+1) = (I − R⁻¹V) θ and the target (c N + V) θ(k+1) equals V θ."""
    J = ARM.jacobian(ARM.home)
    N = np.eye(ARM.n) - np.linalg.pinv(J) @ J
    for objective in OBJECTIVES:
        c, k = costate.cost_weight(objective, np.ones(ARM.n)), secondary.GAINS[objective]
        V = k * N
        np.testing.assert_allclose((c * N + V) @ (np.eye(ARM.n) - V), V, atol=1e-12)


def test_the_paper_grid_and_an_anisotropic_r_are_refused(pose_critic):
    paper = FuzzyCritic.from_riccati(ARM.position_jacobian(ARM.home)[1])
    with pytest.raises(ValueError, match="a posture critic only"):
        costate.riccati_costate(paper, ARM, "posture")
    anisotropic = FuzzyCritic(pose_critic.grid, pose_critic.weights, pose_critic.Q, np.linspace(1, 2, ARM.n))
    with pytest.raises(ValueError, match="R = r·I"):
        costate.riccati_costate(anisotropic, ARM, "posture")


# ---------------------------------------------------------------------------- the compiled targets
@pytest.mark.parametrize("objective", ["posture", "limits"])
def test_the_compiled_targets_are_the_costate_equation_in_numpy(pose_critic, objective):
    """One step from 20 pairs: λ̃ = (c N(θ1) ∇h(θ1) + V̄(θ1) ∇h(θ1))/‖∇h(θ0)‖ with θ1 = θ0 + the critic's step
    (its kernel, the run-time caps off), N = I − J⁺J from numpy's pinv, V̄ mixed by `PostureGrid.active`."""
    critic = _with_start(pose_critic, objective)
    rng = np.random.default_rng(4)
    plant = PosePlant(ARM, *operating_box(ARM, "envelope"), "envelope", 200, 0.5, rng)
    q0, goal, rot = plant.sample(rng, 20, 0.05)
    if objective == "limits":  # θ3 into its band, where ∇h ≠ 0
        q0[:, 2] = ARM.limits.lower[2] + 0.05
    (idx, mu, g, lam), _ = costate.costate_run(critic, ARM, objective, (q0, goal, rot), 1, [np.arange(20)], 0.5)
    resolver = CriticResolver(critic, ARM, secondary=objective)
    head, weights, packed, trained = resolver._params
    packed = packed.copy()
    packed[[2, 5]] = 0.5, np.inf
    c, row = costate.cost_weight(objective, critic.r), 0
    assert len(g) > 10
    for i in range(20):
        e = plant.observe((q0[i:i + 1], goal[i:i + 1], rot[i:i + 1]))[2][0]
        grad0 = _gradient(objective, q0[i], ARM.jacobian(q0[i]))
        if np.linalg.norm(grad0) <= 1e-12:
            continue
        dq, code = kernels.posture_critic_secondary_step(q0[i], e, resolver._arm, head, weights, packed, trained)
        q1 = q0[i] + dq
        J1 = ARM.jacobian(q1)
        grad1 = _gradient(objective, q1, J1)
        active = critic.grid.active(q1[None])
        vbar = np.einsum("k,kij->ij", active[1][0], critic.costates[objective][active[0][0]])
        expected = (c * (np.eye(ARM.n) - np.linalg.pinv(J1) @ J1) @ grad1 + vbar @ grad1) / np.linalg.norm(grad0)
        np.testing.assert_allclose(lam[row], expected, atol=1e-8)
        np.testing.assert_allclose(g[row], grad0 / np.linalg.norm(grad0), atol=1e-12)
        row += 1
    assert row == len(g)


def _gradient(objective, q, J):
    """∇h in numpy: q − q_home (posture) or ±δ into the limits band (limits)."""
    if objective == "posture":
        return q - ARM.home
    lo, hi = ARM.limits.lower, ARM.limits.upper
    band = secondary.BAND * (hi - lo)
    return -np.maximum(0.0, lo + band - q) + np.maximum(0.0, q - hi + band)


# ---------------------------------------------------------------------------- the control path
@pytest.mark.parametrize("objective", OBJECTIVES)
def test_the_trained_costate_keeps_the_task_step_and_starts_as_the_gradient_law(pose_critic, objective):
    """Near home (θ1 in its band for limits): the costate's null motion leaks at most `CRITIC_LEAK` into the task,
    it moves the joints, and at its Riccati start along the gradient law's motion (cosine > 0.9: V̄ ∝ N projects ∇h
    before N_c does, so it leaks less and is less scaled down by the leak bound)."""
    q = ARM.home + np.array([0.1, 0.1, -0.2, -0.1, 0.2, -0.1, 0.1])
    if objective == "limits":  # θ1 in its band: the pose task's null motion has room to take it out
        q[0] = ARM.limits.lower[0] + 0.05 * (ARM.limits.upper[0] - ARM.limits.lower[0])
    e = np.array([2e-3, -1e-3, 1.5e-3, 4e-3, -2e-3, 3e-3])
    critic = _with_start(pose_critic, objective)
    none = CriticResolver(critic, ARM).solve(q, e)
    trained = CriticResolver(critic, ARM, secondary=objective)
    gradient = CriticResolver(critic, ARM, secondary=objective, costate=False)
    assert trained.costate and not gradient.costate
    moved, law = trained.solve(q, e), gradient.solve(q, e)
    J = ARM.jacobian(q)
    assert np.linalg.norm(J @ (moved - none)) <= secondary.CRITIC_LEAK * (1 + 1e-9)
    assert np.abs(moved - none).max() > 1e-4
    a, b = moved - none, law - none
    assert a @ b > 0.9 * np.linalg.norm(a) * np.linalg.norm(b)


def test_a_critic_without_the_objectives_costate_uses_the_gradient_law(pose_critic):
    critic = _with_start(pose_critic, "posture")
    assert not CriticResolver(critic, ARM, secondary="limits").costate
    assert CriticResolver(critic, ARM, secondary="posture").costate


# ---------------------------------------------------------------------------- training
def test_snac_training_of_a_costate_never_raises_its_validation_cost(pose_critic):
    """A small seeded run (posture objective): the validation cost of the trained V is at most the start's, the
    summary records every pass, and the settings record the cost weight and the training."""
    critic = FuzzyCritic(pose_critic.grid, pose_critic.weights, pose_critic.Q, pose_critic.r, {})
    config = TrainingConfig(**{**costate.COSTATE_TRAINING, "points": 400, "batch": 200, "steps": 15,
                               "validation": 100, "postures": "envelope", "pool": 400})
    plant = PosePlant(ARM, *operating_box(ARM, "envelope"), "envelope", 400, 0.5, np.random.default_rng(1))
    summary = costate.train_costate(critic, plant, "posture", config)
    start = costate.riccati_costate(critic, ARM, "posture")
    validation = plant.sample(np.random.default_rng([config.seed, 0, 2 ** 32]), config.validation, 0.1)

    def cost(V):
        critic.costates["posture"] = V
        return costate.costate_run(critic, ARM, "posture", validation, config.steps,
                                   [np.zeros(0, np.int64)] * config.steps, config.max_step)[1]
    trained = critic.costates["posture"]
    assert cost(trained) <= cost(start) * (1 + 1e-12)
    assert [h["pass"] for h in summary["history"]] == list(range(1, len(summary["history"]) + 1))
    assert summary["transitions"] >= config.per_zone * config.steps
    recorded = critic.settings["costates"]["posture"]
    assert recorded["cost_weight"] == pytest.approx(costate.cost_weight("posture", critic.r))
    assert recorded["training"]["points"] == 400


def test_training_starts_at_riccati_whatever_costate_the_critic_holds(pose_critic):
    """A critic that already holds a costate of the objective trains to the same V as one without: the start is
    always the Riccati solution (so `train --start` on a shipped file reproduces it)."""
    config = TrainingConfig(**{**costate.COSTATE_TRAINING, "points": 100, "batch": 100, "steps": 5, "max_passes": 1,
                               "validation": 0, "postures": "envelope", "pool": 100})
    plant = PosePlant(ARM, *operating_box(ARM, "envelope"), "envelope", 100, 0.5, np.random.default_rng(2))
    fresh = FuzzyCritic(pose_critic.grid, pose_critic.weights, pose_critic.Q, pose_critic.r, {})
    held = _with_start(pose_critic, "limits")
    held.costates["limits"] *= 3.0
    for critic in (fresh, held):
        costate.train_costate(critic, plant, "limits", config)
    np.testing.assert_array_equal(held.costates["limits"], fresh.costates["limits"])


def test_an_unknown_objective_is_refused(pose_critic):
    with pytest.raises(ValueError, match="objective 'reach'"):
        costate.train_costate(pose_critic, None, "reach", TrainingConfig())


# ---------------------------------------------------------------------------- files
def test_costates_round_trip_through_the_file(pose_critic, tmp_path):
    critic = _with_start(pose_critic, "manipulability")
    critic.save(tmp_path / "c.npz")
    back = FuzzyCritic.load(tmp_path / "c.npz")
    assert list(back.costates) == ["manipulability"]
    np.testing.assert_array_equal(back.costates["manipulability"], critic.costates["manipulability"])


@pytest.mark.parametrize("name, value, message", [
    ("costate_reach", None, "costate 'reach'"),
    ("costate_posture", "shape", "costate 'posture' has shape"),
    ("costate_posture", "nan", "NaN or infinite"),
])
def test_a_bad_costate_field_is_refused_naming_it(pose_critic, tmp_path, name, value, message):
    critic = _with_start(pose_critic, "posture")
    critic.save(tmp_path / "c.npz")
    data = dict(np.load(tmp_path / "c.npz"))
    good = data["costate_posture"]
    data[name] = good[:-1] if value == "shape" else np.where(np.arange(good.size).reshape(good.shape) == 7, np.nan,
                                                            good) if value == "nan" else good
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(ValueError, match=message) as info:
        FuzzyCritic.load(tmp_path / "bad.npz")
    assert "bad.npz" in str(info.value)


def test_the_paper_grid_holds_no_costate():
    paper = FuzzyCritic.from_riccati(ARM.position_jacobian(ARM.home)[1])
    with pytest.raises(ValueError, match="only a posture critic"):
        FuzzyCritic(paper.grid, paper.weights, paper.Q, paper.r, {}, {"posture": np.zeros((paper.grid.n_rules, 6, 6))})


# ---------------------------------------------------------------------------- CLI
def test_train_adds_a_costate_to_an_existing_critic(capsys, tmp_path):
    out = tmp_path / "c.npz"
    assert main(["train", "--start", "pose_critic.npz", "--secondary", "posture", "--costate-points", "200",
                 "--out", str(out), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert [c["objective"] for c in result["costates"]] == ["posture"]
    critic = FuzzyCritic.load(out)
    np.testing.assert_array_equal(critic.weights, load_critic(None, "pose", ARM).weights)
    assert "posture" in critic.costates and "posture" in critic.settings["costates"]


@pytest.mark.parametrize("argv, message", [
    (["--start", "pose_critic.npz"], "--start: name the costates"),
    (["--premises", "position", "--secondary", "posture"], "only a posture critic"),
    (["--secondary", "posture,reach"], "unknown name 'reach'"),
])
def test_train_refuses_a_costate_it_cannot_train_before_any_work(capsys, tmp_path, argv, message):
    with pytest.raises(SystemExit) if "reach" in message else contextlib.nullcontext():
        code = main(["train", *argv, "--out", str(tmp_path / "c.npz")])
        assert code != 0
    assert message in capsys.readouterr().err
    assert not (tmp_path / "c.npz").exists()


# ---------------------------------------------------------------------------- the critic's step in the servo
def test_the_servo_takes_the_critics_step_and_records_it(capsys, tmp_path):
    """--critic-step steered is in the summary and the recording's settings (tests/test_pipeline.py: it reaches the
    resolver)."""
    from vservo.settings import DEFAULTS, ServoSettings
    assert ServoSettings.from_dict(ServoSettings(critic_step="steered").to_dict()).critic_step == "steered"
    assert DEFAULTS.critic_step is None and ServoSettings.from_recording({}).critic_step is None
    assert main(["servo", "--json", "--kinematic", "--trials", "1", "--critic-step", "steered", "--start-offset",
                 "0.002", "--start-roll", "1", "--record", str(tmp_path / "rec")]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["critic_step"] == "steered" and r["success"] == 1
    meta = json.loads((tmp_path / "rec" / "sequence.json").read_text())
    assert meta["servo"]["critic_step"] == "steered"
