"""The posture-aware critic: premises θ2..θ6, shoulder-frame consequents, Riccati fit, compiled SNAC."""
import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.kinematics import HOME, PowerCube
from vservo.resolution import kernels, snac
from vservo.resolution.critic import (
    PAPER_REGION,
    FuzzyCritic,
    PostureGrid,
    isotropic_riccati_weights,
    riccati_weights,
)
from vservo.resolution.postures import operating_region, sample_postures
from vservo.resolution.resolver import CriticResolver

ARM = PowerCube()
LOWER, UPPER = np.array(PAPER_REGION[0]), np.array(PAPER_REGION[1])
SMALL = PostureGrid.uniform(ARM.limits.lower, ARM.limits.upper, (3, 4, 3, 4, 3))


def random_postures(n, seed=0):
    return np.random.default_rng(seed).uniform(ARM.limits.lower, ARM.limits.upper, size=(n, 7))


def test_triangular_memberships_are_a_partition_of_unity_and_interpolate_linearly():
    q = random_postures(200)
    idx, mu = SMALL.active(q)
    assert idx.shape == mu.shape == (200, 32) and np.allclose(mu.sum(axis=1), 1.0) and np.all(mu >= 0)
    assert idx.max() < SMALL.n_rules and all(len(set(row)) == 32 for row in idx)
    # at a rule's own posture that rule alone fires
    centre = np.zeros(7)
    centre[list(SMALL.joints)] = SMALL.centers()[17]
    i, w = SMALL.active(centre[None])
    assert w.max() == 1.0 and i[0, np.argmax(w)] == 17
    # weights are linear in each premise joint between knots: the critic's W̄ is a multilinear blend
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position")
    a, b = random_postures(2, 1)
    b[[0, 1, 2, 3, 4]] = a[[0, 1, 2, 3, 4]]                          # differ in θ6 only...
    a[5], b[5] = SMALL.knots[4][0] + 0.1, SMALL.knots[4][0] + 0.5     # ...within one knot interval
    mid = (a + b) / 2
    W = [c.mixed_weights(*SMALL.active(p[None]))[0] for p in (a, b, mid)]
    np.testing.assert_allclose(W[2], (W[0] + W[1]) / 2, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("task", ["position", "pose"])
def test_closed_form_riccati_equals_the_dare(task):
    q = random_postures(6, 2)
    jac = ARM.position_jacobian_batch(q)[1] if task == "position" else ARM.jacobian_batch(q)
    m = jac.shape[1]
    W = isotropic_riccati_weights(jac, 1000.0, 2.0, g_floor=0.0)
    for Wn, J in zip(W, jac):
        ref, _ = riccati_weights(J, 1000.0 * np.eye(m), 2.0 * np.eye(J.shape[1]))
        np.testing.assert_allclose(Wn, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())


@pytest.mark.parametrize("task", ["position", "pose"])
def test_compiled_step_is_r_inverse_j_transpose_of_the_shoulder_frame_costate(task):
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, task, q=50.0)
    rng = np.random.default_rng(3)
    c.weights = c.weights * (1 + 0.05 * rng.normal(size=c.weights.shape))
    arm = kernels.pack_arm(ARM, 10.0)
    m = c.Q.shape[0]
    checked = 0
    for q in HOME + rng.normal(scale=0.6, size=(12, 7)):
        q = np.clip(q, ARM.limits.lower, ARM.limits.upper)
        e = rng.normal(scale=1e-4, size=m)
        x, jac = ARM.position_jacobian(q)
        J = jac if m == 3 else ARM.jacobian(q)
        ref = J.T @ c.costate_batch(q[None], x[None], e[None])[0] / c.r
        dq, violations = kernels.posture_critic_step(q, e, arm, *c.kernel_params(guard=False))
        if violations or not np.any(dq):  # clamped, or dropped as no halving descends
            continue
        ratio = dq[:J.shape[1]] @ ref / (ref @ ref)  # the tail may halve a step that does not descend
        halvings = np.round(-np.log2(ratio))
        assert abs(np.log2(ratio) + halvings) < 1e-9 and 0 <= halvings <= 12
        np.testing.assert_allclose(dq[:J.shape[1]], 2.0 ** -halvings * ref, rtol=1e-9, atol=1e-15)
        checked += 1
    assert checked >= 6


def test_one_rule_serves_every_base_rotation():
    """J(θ) = R_z(θ1) J(0, θ2, …): turning θ1 and the step e together leaves the joint step unchanged."""
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position")
    resolver = CriticResolver(c)
    q = HOME + np.array([0.3, 0.1, 0.2, -0.1, 0.3, 0.1, 0.0])
    e = np.array([0.01, -0.02, 0.005])
    turned = q.copy()
    turned[0] += 0.7
    rz = np.array([[np.cos(0.7), -np.sin(0.7), 0], [np.sin(0.7), np.cos(0.7), 0], [0, 0, 1]])
    np.testing.assert_allclose(resolver.solve(turned, rz @ e), resolver.solve(q, e), rtol=1e-9, atol=1e-13)


@pytest.mark.parametrize("robot", ["powercube", "panda"])
@pytest.mark.parametrize("plant_class", [snac.ArmPlant, snac.PosePlant])
def test_compiled_transitions_equal_the_numpy_reference(plant_class, robot):
    """The SNAC kernel walks the model's chain: the PowerCube's, and the Panda's (offset elbow, 7 joints)."""
    task = "position" if plant_class is snac.ArmPlant else "pose"
    arm, grid, box = ARM, SMALL, (LOWER, UPPER)
    if robot != "powercube":
        arm = load_arm(robot)
        grid, box = PostureGrid.uniform(arm.limits.lower, arm.limits.upper, (3, 3, 3), (1, 3, 5)), operating_region(arm)
    c = FuzzyCritic.from_riccati_nodes(arm, grid, task, q=100.0)
    plant = plant_class(arm, *box, "mixed", 200, 0.5, np.random.default_rng(0))
    state = plant.sample(np.random.default_rng(1), 60, 0.1)
    picks = [np.random.default_rng(k).choice(60, 20, replace=False) for k in range(4)]
    fast, fast_cost = snac._compiled_transitions(c, plant, state, 4, picks)
    ref, ref_cost = snac._numpy_transitions(c, plant, state, 4, picks)
    np.testing.assert_array_equal(fast[0], ref[0])
    for a, b in zip(fast[1:], ref[1:]):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9)
    assert fast_cost == pytest.approx(ref_cost, rel=1e-9)


def test_riccati_fit_lowers_the_one_step_residual_and_beats_the_node_start():
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position")
    postures = sample_postures(ARM, np.random.default_rng(4), 3000, "mixed", LOWER - 0.1, UPPER + 0.1)
    start = c.weights.copy()
    first = c.fit_riccati(ARM, postures, iterations=1)
    c.weights = start
    final = c.fit_riccati(ARM, postures, iterations=60)
    assert final < first and final < 0.5


def test_save_load_round_trip_and_refusals(tmp_path):
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "pose", settings={"note": "x"})
    c.save(tmp_path / "p.npz")
    d = FuzzyCritic.load(tmp_path / "p.npz")
    assert d.grid.premises == "posture" and d.grid.zones == SMALL.zones and d.grid.joints == SMALL.joints
    np.testing.assert_array_equal(d.weights, c.weights)
    assert d.settings["note"] == "x" and d.settings["task"] == "pose"
    data = dict(np.load(tmp_path / "p.npz"))
    data["knots"][1, :2] = data["knots"][1, 1::-1]                    # θ3's knots out of order
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(ValueError, match="increasing"):
        FuzzyCritic.load(tmp_path / "bad.npz")
    data = dict(np.load(tmp_path / "p.npz"))
    data["premises"] = np.array("elbow")
    np.savez(tmp_path / "bad2.npz", **data)
    with pytest.raises(ValueError, match="premises"):
        FuzzyCritic.load(tmp_path / "bad2.npz")


def test_safeguarded_training_never_raises_the_validation_cost():
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position", q=1000.0)
    config = snac.TrainingConfig(points=1200, steps=10, radii=(0.05, 0.2), batch=300, pool=300, fit_samples=2000,
                                 validation=100, postures="mixed", seed=5)
    plant = snac.ArmPlant(ARM, LOWER, UPPER, "mixed", config.pool, config.max_step, np.random.default_rng(0))
    zone = len(config.radii) - 1  # the last zone's validation set: what the last fits were safeguarded on
    val = plant.sample(np.random.default_rng([config.seed, zone, 2 ** 32]), config.validation, config.radii[zone])
    before = snac.transitions(c, plant, val, config.steps, np.random.default_rng(0), 0)[1]
    summary = snac.train(c, plant, config)
    assert snac.transitions(c, plant, val, config.steps, np.random.default_rng(0), 0)[1] <= before + 1e-9
    assert summary["rejected_fits"] >= 0 and np.all(np.isfinite(c.weights))


def test_training_on_two_workers_gives_the_inline_critic_bit_for_bit():
    from vservo.parallel import open_executor
    config = snac.TrainingConfig(points=600, steps=5, radii=(0.05,), batch=150, pool=200, fit_samples=500,
                                 fit_batches=2, validation=0, max_passes=1, postures="mixed", seed=7)
    plant = snac.ArmPlant(ARM, LOWER, UPPER, "mixed", config.pool, config.max_step, np.random.default_rng(0))
    inline = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position")
    pooled = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position")
    snac.train(inline, plant, config)
    with open_executor(workers=2) as executor:
        snac.train(pooled, plant, config, executor=executor)
    assert not np.array_equal(inline.weights, FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position").weights)
    np.testing.assert_array_equal(pooled.weights, inline.weights)


def test_the_residual_sweep_is_the_critic_applied_to_the_error_its_step_leaves():
    """refine: λ̂ = λ₁ + W̄(e − G λ₁), λ₁ = W̄ e — the one-step error (I − G W̄) e becomes (I − G W̄)² e."""
    grid = PostureGrid.uniform(ARM.limits.lower, ARM.limits.upper, 4)  # interior knots ±1/3 of the range
    c = FuzzyCritic.from_riccati_nodes(ARM, grid, "position")
    arm = kernels.pack_arm(ARM, 10.0)
    rng = np.random.default_rng(8)
    checked = 0
    for _ in range(12):  # at an interior rule's posture W̄ is eq. (10)'s W there, a near dead-beat step
        q = rng.uniform(-1.0, 1.0, size=7)
        q[list(grid.joints)] = [k[rng.integers(1, 3)] for k in grid.knots]
        e = rng.normal(scale=1e-5, size=3)
        x, J = ARM.position_jacobian(q)
        G = J @ J.T / c.r[0]
        lam1 = c.costate_batch(q[None], x[None], e[None])[0]
        lam = lam1 + c.costate_batch(q[None], x[None], (e - G @ lam1)[None])[0]
        dq, violations = kernels.posture_critic_step(q, e, arm, *c.kernel_params(guard=False, refine=True))
        if violations or not np.any(dq) or not np.allclose(dq[:6], J.T @ lam / c.r, rtol=1e-9, atol=1e-15):
            continue  # clamped or halved by the tail
        one_step = e - J @ (J.T @ lam1 / c.r)
        np.testing.assert_allclose(e - J @ dq[:6], (np.eye(3) - G @ c.base_weights(q[None], grid.active(q[None]))[0])
                                   @ one_step, rtol=1e-8, atol=1e-18)
        assert np.linalg.norm(e - J @ dq[:6]) < np.linalg.norm(one_step) < np.linalg.norm(e)
        checked += 1
    assert checked >= 8
    paper = FuzzyCritic.from_riccati(ARM.position_jacobian(HOME)[1], q=1000.0)  # the sweep on the paper's critic
    e = np.array([2e-5, -1e-5, 1e-5])
    x, J = ARM.position_jacobian(HOME)
    lam1 = paper.costate_batch(HOME[None], x[None], e[None])[0]
    lam = lam1 + paper.costate_batch(HOME[None], x[None], (e - J @ J.T @ lam1)[None])[0]
    dq, _ = kernels.critic_step(HOME, e, arm, *paper.kernel_params(guard=False, refine=True))
    np.testing.assert_allclose(dq[:6], J.T @ lam, rtol=1e-9)


def _limit_factor(q, dq, lower, upper, margin):
    """The steered step's brake (kernels._limit_factor), stated again: min(1, d / (|dq| + min(margin, |dq|)))."""
    d = upper - q if dq > 0 else q - lower
    return 0.0 if d <= 0 else min(1.0, d / (abs(dq) + min(margin, abs(dq))))


def test_the_steered_step_brakes_joints_near_a_limit_and_its_sweeps_never_leave_a_larger_modelled_error():
    """steered: R⁻¹ grows by the brake first, then each sweep moves λ̂ along c = W̄(e − G_b λ̂) by the
    minimal-residual length, G_b = J R_b⁻¹ Jᵀ — the kernel against that rule stated in numpy, at postures
    with joints close to their limits (where the other joints must take up the braked one's share)."""
    grid = PostureGrid.uniform(ARM.limits.lower, ARM.limits.upper, 4)
    c = FuzzyCritic.from_riccati_nodes(ARM, grid, "position")
    margin, sweeps = 0.1, 3
    arm = kernels.pack_arm(ARM, 10.0)
    lower, upper = ARM.limits.lower, ARM.limits.upper
    rng = np.random.default_rng(11)
    braked_cases = checked = 0
    for _ in range(40):
        q = rng.uniform(0.6 * lower, 0.6 * upper)
        j = rng.integers(1, 6)
        q[j] = upper[j] - rng.uniform(1e-6, 2e-4) if rng.random() < 0.5 else lower[j] + rng.uniform(1e-6, 2e-4)
        e = rng.normal(scale=2e-4, size=3)
        x, J = ARM.position_jacobian(q)
        W = c.base_weights(q[None], grid.active(q[None]))[0]
        lam = W @ e
        u = J.T @ lam / c.r
        rb = np.array([f / r for f, r in zip([_limit_factor(q[i], u[i], lower[i], upper[i], margin)
                                                for i in range(6)], c.r)])
        residuals = [np.linalg.norm(e - J @ (rb * (J.T @ lam)))]
        for _ in range(sweeps):
            res = e - J @ (rb * (J.T @ lam))
            corr = W @ res
            v = J @ (rb * (J.T @ corr))
            if not res @ v > 0:
                break
            lam = lam + (res @ v) / (v @ v) * corr
            residuals.append(np.linalg.norm(e - J @ (rb * (J.T @ lam))))
        assert all(b <= a * (1 + 1e-12) for a, b in zip(residuals, residuals[1:]))
        dq, violations = kernels.posture_critic_step(
            q, e, arm, *c.kernel_params(guard=False, limit_margin=margin, refine=sweeps, steered=True))
        want = rb * (J.T @ lam)
        want *= [_limit_factor(q[i], want[i], lower[i], upper[i], margin) for i in range(6)]
        if violations or np.abs(want).max() > 0.5 or not np.any(dq):
            continue  # clamped, capped or dropped by the tail
        halvings = [k for k in range(13) if np.allclose(dq[:6], want / 2 ** k, rtol=1e-9, atol=1e-15)]
        assert halvings, (dq[:6], want)  # the rule's step, or it halved by the shared tail's backtracking
        braked_cases += bool(np.any(rb < 1.0 / c.r))
        checked += 1
    assert checked >= 30 and braked_cases >= 10


def test_a_critic_resolver_takes_the_step_its_file_names_and_refuses_an_unknown_one():
    from vservo.resolution.online import OnlineCritic
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position")
    assert CriticResolver(c, ARM).step == "plain" and CriticResolver(c, ARM).refine == 1
    c.settings["step"] = "steered"
    steered = CriticResolver(c, ARM)
    assert steered.step == "steered" and steered.refine == 3
    with pytest.raises(ValueError, match="online SNAC: learns from a plain critic step"):
        OnlineCritic(steered)
    with pytest.raises(ValueError, match="step 'bold': choose one of plain, steered"):
        CriticResolver(c, ARM, step="bold")
    with pytest.raises(ValueError, match="refine must count 0 to 10"):
        CriticResolver(c, ARM, refine=11)


def test_a_critic_file_naming_an_unknown_step_is_refused_naming_the_file(tmp_path):
    c = FuzzyCritic.from_riccati_nodes(ARM, SMALL, "position", settings={"step": "bold"})
    c.save(tmp_path / "bold.npz")
    with pytest.raises(ValueError, match=r"bold.npz: settings 'step' is 'bold'; expected one of plain, steered"):
        FuzzyCritic.load(tmp_path / "bold.npz")
