"""The resolvers and their compiled kernels on any arm model: the PowerCube's steps as before, the
Panda's, the iiwa's and the square xArm 6's by the numpy formulas, limits and refusals for every one."""
from pathlib import Path

import numpy as np
import pytest

from rigmodel import load_arm
from vservo.resolution import kernels
from vservo.resolution.critic import (
    POSTURE_JOINTS,
    POSTURE_ZONES,
    FuzzyCritic,
    PostureGrid,
    premise_joints,
    premise_zones,
)
from vservo.resolution.resolver import (
    CriticResolver,
    DLSResolver,
    LQRResolver,
    PinvResolver,
    check_critic_fits,
    load_critic,
    make_resolver,
)

REFERENCE = Path(__file__).parent / "data" / "powercube_resolver_reference.npz"
ARMS = {name: load_arm(name) for name in ("powercube", "panda", "iiwa14", "xarm6")}
OTHERS = ("panda", "iiwa14", "xarm6")


def _inner_postures(arm, rng, n, margin=0.3):
    """Postures at least `margin` rad inside every limit (no step below clamps)."""
    lo, hi = arm.limits.lower + margin, arm.limits.upper - margin
    return rng.uniform(lo, hi, size=(n, arm.n))


def test_powercube_steps_equal_todays():
    """The reference holds HEAD's outputs (before the kernels took the model's chain) of every resolver
    on 40 seeded postures and steps: the same steps and limit counts; the 6-D baselines to 1e-12 × cond(J),
    the chain's rounding (1e-16) being amplified by an ill-conditioned 6×7 Jacobian."""
    ref = np.load(REFERENCE)
    arm = ARMS["powercube"]
    resolvers = {"pinv": PinvResolver(arm), "dls": DLSResolver(arm), "lqr": LQRResolver(arm),
                 "critic": CriticResolver.default(arm=arm), "critic_pose": CriticResolver.default_pose(arm=arm)}
    cond = np.array([np.linalg.cond(arm.jacobian(q)) for q in ref["q"]])
    checked = 0
    for key in ref.files:
        name, _, kind = key.rpartition("_")
        if kind not in ("e3", "e4", "e6") or not name:
            continue
        r = resolvers[name]
        for i, (q, e) in enumerate(zip(ref["q"], ref[kind])):
            dq = r.solve(q, e)
            tol = 1e-12 * (cond[i] if kind == "e6" and name != "critic_pose" else 1.0)
            np.testing.assert_allclose(dq, ref[key][i], rtol=0, atol=tol, err_msg=f"{key} case {i}")
            assert r.last_violations == ref[key + "_violations"][i]
            checked += 1
    assert checked == 40 * 12  # pinv, dls, lqr on 3-, 4- and 6-D steps; the critics on theirs


@pytest.mark.parametrize("name", list(ARMS))
def test_pinv_and_dls_steps_are_the_numpy_formulas(name):
    """Small steps from inner postures (no cap, clamp or backtracking acts): Δθ = J⁺e and
    Jᵀ(JJᵀ + δ²I)⁻¹e with J from the model (3×p J_v for a 3-D step, 6×n for a pose step); a 4-D step's
    last joint rolls the tool by Δφ_z − Σ (z_n·z_i) Δθ_i."""
    arm = ARMS[name]
    rng = np.random.default_rng(3)
    p = len(arm.position_joints)
    pinv, dls = PinvResolver(arm), DLSResolver(arm, damping=0.05)
    for q in _inner_postures(arm, rng, 12):
        J = arm.jacobian(q)
        for e in (rng.normal(size=3) * 1e-4, rng.normal(size=6) * 1e-4):
            jac = J if len(e) == 6 else J[:3, :p]
            want_pinv = np.zeros(arm.n)
            want_pinv[:jac.shape[1]] = np.linalg.pinv(jac) @ e
            want_dls = np.zeros(arm.n)
            want_dls[:jac.shape[1]] = jac.T @ np.linalg.solve(jac @ jac.T + 0.05 ** 2 * np.eye(len(e)), e)
            scale = np.abs(want_pinv).max()
            np.testing.assert_allclose(pinv.solve(q, e), want_pinv, rtol=0, atol=1e-9 * max(scale, 1e-3))
            np.testing.assert_allclose(dls.solve(q, e), want_dls, rtol=0, atol=1e-12)
        if p == arm.n - 1:
            e4 = np.r_[rng.normal(size=3) * 1e-4, 2e-4]
            dq = dls.solve(q, e4)
            z = J[3:]
            assert dq[-1] == pytest.approx(e4[3] - z[:, -1] @ z[:, :-1] @ dq[:-1], abs=1e-15)


def test_the_xarm6_pose_step_inverts_its_square_jacobian():
    """Six joints, a 6-D step: the 6×6 Jacobian is square, J Δθ = e for pinv, and for DLS up to its damping:
    ‖J Δθ − e‖ ≤ δ²/(σ_min² + δ²) ‖e‖."""
    arm = ARMS["xarm6"]
    rng = np.random.default_rng(5)
    pinv, dls = PinvResolver(arm), DLSResolver(arm, damping=1e-4)
    for q in _inner_postures(arm, rng, 10):
        J = arm.jacobian(q)
        if np.linalg.cond(J) > 1e3:
            continue
        e = rng.normal(size=6) * 1e-4
        np.testing.assert_allclose(J @ pinv.solve(q, e), e, rtol=0, atol=1e-12)
        sigma = np.linalg.svd(J, compute_uv=False).min()
        bound = 1e-8 / (sigma ** 2 + 1e-8) * np.linalg.norm(e)
        assert np.linalg.norm(J @ dls.solve(q, e) - e) <= bound * (1 + 1e-6) + 1e-15


@pytest.mark.parametrize("name", OTHERS)
def test_no_command_passes_a_limit_and_the_cap_holds(name):
    """Postures at, near and just past the limits (within the tolerance), steps of any size: q + Δθ lies
    within the limits exactly and no joint moves more than the cap (plus what brings it back in)."""
    arm = ARMS[name]
    rng = np.random.default_rng(7)
    lo, hi = arm.limits.lower, arm.limits.upper
    resolvers = [PinvResolver(arm, max_step=0.3), DLSResolver(arm, max_step=0.3), LQRResolver(arm, max_step=0.3)]
    for k in range(60):
        q = rng.uniform(lo, hi)
        at = rng.random(arm.n) < 0.4
        q = np.where(at, np.where(rng.random(arm.n) < 0.5, lo, hi) + rng.uniform(-0.04, 0.04, arm.n), q)
        e = rng.normal(size=(3, 4, 6)[k % 3]) * 10.0 ** rng.uniform(-3, 1)
        for r in resolvers:
            dq = r.solve(q, e)
            assert np.all(q + dq >= lo) and np.all(q + dq <= hi), (r.name, q, e)
            back = np.maximum(lo - q, 0) + np.maximum(q - hi, 0)
            assert np.all(np.abs(dq) <= 0.3 + back + 1e-15)


@pytest.mark.parametrize("name", OTHERS)
def test_refusal_codes_on_any_arm(name):
    """The kernels refuse a non-finite posture or step and a posture past a limit by more than the
    tolerance with their codes (a zero step); the resolvers raise ValueError naming the joint."""
    arm = ARMS[name]
    packed = kernels.pack_arm(arm, 0.5)
    e = np.array([0.01, 0.0, 0.01])
    bad = arm.home.copy()
    bad[2] = np.nan
    assert kernels.pinv_step(bad, e, packed)[1] == kernels.NON_FINITE_INPUT
    assert kernels.dls_step(arm.home, np.array([0.0, np.inf, 0.0]), packed, 1e-4)[1] == kernels.NON_FINITE_INPUT
    past = arm.home.copy()
    past[arm.n - 1] = arm.limits.upper[-1] + 2 * kernels.POSTURE_TOLERANCE
    dq, code = kernels.pinv_step(past, e, packed)
    assert code == kernels.OUTSIDE_LIMITS and not np.any(dq)
    r = DLSResolver(arm)
    with pytest.raises(ValueError, match="entry 2 is not finite"):
        r.solve(bad, e)
    with pytest.raises(ValueError, match=f"joint {arm.n} at .* outside its limits"):
        r.solve(past, e)
    with pytest.raises(ValueError, match=f"q must have {arm.n} entries"):
        r.solve(np.zeros(arm.n + 1), e)


def test_make_resolver_serves_any_arm_with_its_shipped_critics_and_refuses_a_critic_it_has_not_got(monkeypatch, tmp_path):
    for name in OTHERS:
        arm = ARMS[name]
        for method in ("pinv", "dls", "lqr"):
            r = make_resolver(method, arm=arm)
            assert r.arm is arm and r.solve(arm.home, np.zeros(6)).shape == (arm.n,)
        for task, m in (("position", 3), ("pose", 6)):
            r = make_resolver("critic", arm=arm, task=task)
            assert r.critic.settings["robot"] == name and r.step == "steered" and r.task_dim == m
    monkeypatch.setattr("vservo.resolution.resolver.CRITIC_DIR", tmp_path)  # an arm without shipped critics
    for name in OTHERS:
        with pytest.raises(ValueError, match=f"no position critic is shipped for arm '{name}'.*vservo train "
                                             f"--robot {name}"):
            make_resolver("critic", arm=ARMS[name])
        with pytest.raises(ValueError, match=f"no pose critic .*'{name}'.*--robot {name} --task pose"):
            make_resolver("critic", arm=ARMS[name], task="pose")


def test_a_critic_must_fit_the_arm():
    """The PowerCube's critics on the xArm 6 (5 position joints, 6 in all): refused, naming the arm; a
    critic recording another robot: refused."""
    xarm = ARMS["xarm6"]
    for task in ("position", "pose"):
        critic = load_critic(None, task)
        with pytest.raises(ValueError, match="trained for arm 'powercube', not 'xarm6'.*--robot xarm6"):
            check_critic_fits(critic, xarm)
        del critic.settings["robot"]  # an in-memory critic that names no arm: its joints are counted
        with pytest.raises(ValueError, match="arm 'xarm6' has .* joints for the .* task.*--robot xarm6"):
            check_critic_fits(critic, xarm)
    critic = load_critic(None, "position")
    critic.settings = {**critic.settings, "robot": "panda"}
    with pytest.raises(ValueError, match="trained for arm 'panda', not 'powercube'"):
        CriticResolver(critic)


def test_a_posture_critic_runs_on_the_panda():
    """A node-started posture critic of the Panda (eq. (10) at 27 rule postures, not trained): within the
    limits, the position error never grows and falls to a tenth in 20 steps from home."""
    arm = ARMS["panda"]
    grid = PostureGrid.uniform(arm.limits.lower, arm.limits.upper, (3, 3, 3), (1, 3, 5))
    r = CriticResolver(FuzzyCritic.from_riccati_nodes(arm, grid, "position", q=100.0), arm=arm)
    goal = arm.fk(arm.home)[:3, 3] + np.array([0.03, -0.02, 0.02])
    q = arm.home.copy()
    errors = [np.linalg.norm(goal - arm.fk(q)[:3, 3])]
    for _ in range(20):
        q = q + r.solve(q, goal - arm.fk(q)[:3, 3])
        assert arm.limits.contains(q)
        errors.append(np.linalg.norm(goal - arm.fk(q)[:3, 3]))
    assert np.all(np.diff(errors) <= 1e-12) and errors[-1] < 0.1 * errors[0]


@pytest.mark.parametrize("name", list(ARMS))
def test_the_premises_are_the_joints_that_shape_the_jacobian(name):
    """In the shoulder frame the task Jacobians depend on the premise joints only: turning θ1 turns them by
    R_z(θ1), and a joint that is not a premise (the tool roll) leaves them as they are.  The PowerCube's
    premises and zones are its measured defaults."""
    arm = ARMS[name]
    joints = premise_joints(arm)
    others = [j for j in range(1, arm.n) if j not in joints]
    rng = np.random.default_rng(11)
    for q in _inner_postures(arm, rng, 5, margin=0.1):
        J = arm.jacobian(q)
        moved = q.copy()
        moved[0] += 0.4
        moved[others] += 0.3
        Rz = np.array([[np.cos(0.4), -np.sin(0.4), 0], [np.sin(0.4), np.cos(0.4), 0], [0, 0, 1]])
        np.testing.assert_allclose(arm.jacobian(moved), np.vstack([Rz @ J[:3], Rz @ J[3:]]), atol=1e-12)
        for j in joints:  # and every premise does shape it
            bent = q.copy()
            bent[j] += 0.3
            assert np.abs(arm.jacobian(bent) - J).max() > 1e-3
    assert len(premise_zones(arm)) == len(premise_zones(arm, "pose")) == len(joints)
    if name == "powercube":
        assert joints == POSTURE_JOINTS and premise_zones(arm) == POSTURE_ZONES


def test_a_posture_critic_needs_the_first_joint_about_the_base_z_axis():
    arm = ARMS["powercube"]
    tilted = arm.replace(axes=np.vstack([[1.0, 0.0, 0.0], arm.axes[1:]]))
    grid = PostureGrid.uniform(arm.limits.lower, arm.limits.upper, 2, premise_joints(arm))
    with pytest.raises(ValueError, match="turns about \\[1.0, 0.0, 0.0\\].*base \\+z axis"):
        FuzzyCritic.from_riccati_nodes(tilted, grid, "position")
    with pytest.raises(ValueError, match="base \\+z axis"):
        CriticResolver(FuzzyCritic.from_riccati_nodes(arm, grid, "position"), arm=tilted)


def test_an_arm_whose_last_joint_moves_the_tip_has_no_tool_roll_step():
    """A tool 5 cm off the Panda's last axis: every joint is a position joint (3×7 J_v), and a 4-D step
    (position + tool roll by the last joint) is refused; 3-D steps are the numpy pinv's."""
    panda = ARMS["panda"]
    origins = panda.origins.copy()
    origins[-1] = origins[-1] @ np.array([[1, 0, 0, 0.05], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    arm = panda.replace(origins=origins)
    assert len(arm.position_joints) == arm.n
    r = PinvResolver(arm)
    with pytest.raises(ValueError, match="e 3 or 6"):
        r.solve(arm.home, np.zeros(4))
    e = np.array([1e-4, -2e-4, 1e-4])
    np.testing.assert_allclose(r.solve(arm.home, e), np.linalg.pinv(arm.jacobian(arm.home)[:3]) @ e, rtol=0, atol=1e-12)
