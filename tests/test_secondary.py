"""Secondary objectives in the null space (`vservo.resolution.secondary`): the task step unchanged (exactly for
pinv/DLS/LQR, within the critic's leak bound), each gradient against central differences of its h written out
here in numpy, long circular tasks where the objective really keeps a larger margin or manipulability, the CLI."""
import json

import numpy as np
import pytest

from vservo.cli import main
from vservo.parallel import open_executor
from vservo.resolution import kernels, null_space, secondary
from vservo.resolution.arms import default_arm
from vservo.resolution.evaluation import build_job, evaluate_job
from vservo.resolution.resolver import DEFAULT_CRITIC, make_resolver

ARM = default_arm()
P = len(ARM.position_joints)
#: Postures inside the limits, away from home and every singularity: θ3 in the limits band, or no joint in it
#: (where the null-space motion is free: it never takes a joint further into the band).
Q_BAND = ARM.home + np.array([0.3, 0.2, -2.45, -0.2, 0.5, -0.2, 0.3])
Q_MID = ARM.home + np.array([0.3, 0.2, -0.4, -0.2, 0.5, -0.2, 0.3])


def _posture(name: str) -> np.ndarray:
    """Where objective `name` acts: θ3 in its band for limits, no joint in a band for the others."""
    return Q_BAND if name == "limits" else Q_MID
E3 = np.array([2e-3, -1e-3, 1.5e-3])
E6 = np.r_[E3, 4e-3, -2e-3, 3e-3]


def _w(J: np.ndarray) -> float:
    """√det(J Jᵀ), numpy."""
    return float(np.sqrt(np.linalg.det(J @ J.T)))


def _h_limits(q: np.ndarray, rho: float = secondary.BAND) -> float:
    """½ Σ δ_i², δ_i the depth of q_i into the band ρ·range inside each limit (the module's formula)."""
    lo, hi = ARM.limits.lower[:len(q)], ARM.limits.upper[:len(q)]
    band = rho * (hi - lo)
    depth = np.maximum(0.0, lo + band - q) + np.maximum(0.0, q - hi + band)
    return 0.5 * float(depth @ depth)


def _central(f, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    return np.array([(f(q + h * d) - f(q - h * d)) / (2 * h) for d in np.eye(len(q))])


def _packed(name: str) -> np.ndarray:
    return secondary.pack_secondary(name, ARM, 0.5)


# ---------------------------------------------------------------------------- the task step unchanged
@pytest.mark.parametrize("name", ["limits", "manipulability", "posture"])
@pytest.mark.parametrize("task", ["position", "pose"])
def test_the_exact_projection_leaves_the_task_step_unchanged_before_the_tail(name, task):
    """pinv's Δθ_task = J⁺e, then + (I − J⁺J) z: J Δθ equal with and without to 1e-12, and the term moves."""
    m, q = (3 if task == "position" else 6), _posture(name)
    e = E3 if m == 3 else E6
    J = ARM.jacobian(q)
    J = J[:, :P] if m == 3 else J
    jac = J[:m].copy()
    dq = np.linalg.pinv(jac) @ e
    with_term = dq.copy()
    null_space.exact_null_step(q, jac, J, kernels.pack_arm(ARM, 0.5), _packed(name), with_term)
    assert np.abs(jac @ with_term - jac @ dq).max() < 1e-12
    assert np.abs(with_term - dq).max() > 1e-4


@pytest.mark.parametrize("resolver", ["pinv", "dls", "lqr"])
@pytest.mark.parametrize("name", ["limits", "manipulability", "posture"])
@pytest.mark.parametrize("task", ["position", "pose"])
def test_the_exact_resolvers_steps_differ_by_a_null_space_motion(resolver, name, task):
    """Through solve (the tail does not act on these short steps): J (Δθ − Δθ_none) = 0 to 1e-12, the difference
    within the null cap and nonzero."""
    e, k, q = *((E3, P) if task == "position" else (E6, ARM.n)), _posture(name)
    none = make_resolver(resolver, task=task).solve(q, e)
    other = make_resolver(resolver, task=task, secondary=name)
    moved = other.solve(q, e)
    J = ARM.jacobian(q)[:len(e), :k]
    assert other.last_violations == 0 and other.secondary == name
    assert np.abs(J @ (moved[:k] - none[:k])).max() < 1e-12
    assert 1e-4 < np.abs(moved - none).max() <= secondary.NULL_FRACTION * 0.5 + 1e-15


@pytest.mark.parametrize("resolver", ["pinv", "critic"])
def test_a_tool_roll_step_keeps_its_roll_and_position_with_an_objective(resolver):
    """The 4-D step [Δx; Δφ_z]: the last joint's roll is formed after the null-space motion (the shared tail), so the
    tool still turns Δφ_z about its axis and the flange's J_v Δθ is the step's (exactly for pinv)."""
    q, e = Q_MID, np.r_[E3, 0.02]
    J = ARM.jacobian(q)
    for sec in ("none", "posture"):
        dq = make_resolver(resolver, secondary=sec).solve(q, e)
        assert J[3:, -1] @ (J[3:] @ dq) == pytest.approx(e[3], abs=1e-12)
        if resolver == "pinv":
            np.testing.assert_allclose(J[:3] @ dq, E3, atol=1e-12)
    assert np.abs(make_resolver(resolver, secondary="posture").solve(q, e) - make_resolver(resolver).solve(q, e)).max() > 1e-4


@pytest.mark.parametrize("name", ["limits", "manipulability", "posture"])
@pytest.mark.parametrize("task", ["position", "pose"])
def test_the_critics_null_space_motion_leaks_at_most_its_bound_into_the_task(name, task):
    """The critic's N_c: its task-space leak ‖J (Δθ − Δθ_none)‖ within `CRITIC_LEAK`, while it moves the joints
    (near home, where the shipped critics were trained)."""
    q = ARM.home + np.array([0.1, 0.1, -0.2, -0.1, 0.2, -0.1, 0.1])
    e, k = (E3, P) if task == "position" else (E6, ARM.n)
    none = make_resolver("critic", task=task).solve(q, e)
    moved = make_resolver("critic", task=task, secondary=name).solve(q, e)
    J = ARM.jacobian(q)[:len(e), :k]
    leak = np.linalg.norm(J @ (moved[:k] - none[:k]))
    assert leak <= secondary.CRITIC_LEAK * (1 + 1e-9)
    assert np.abs(moved - none).max() > 1e-4 or name == "limits"  # no joint is in the band at q


def test_the_critics_projector_is_its_one_step_error_and_its_sweeps_shrink_it():
    """J N_c z = (I − G Λ) J z: with 3 sweeps (the term's) the leak is a few per cent of J z at most, far less than
    with none, on the pose critic near home (‖ε‖ ≈ 0.6 without a sweep)."""
    q = ARM.home + np.array([0.1, 0.1, -0.2, -0.1, 0.2, -0.1, 0.1])
    resolver = make_resolver("critic", task="pose")
    J = ARM.jacobian(q)
    leaks = []
    for sweeps in (0, 3):
        packed = _packed("posture")
        packed[4], packed[5], packed[2] = sweeps, np.inf, np.inf  # no leak bound, no cap: N_c z as it is
        packed[3] = 0.0  # no band
        head, weights = resolver._params
        none = kernels.posture_critic_step(q, E6, resolver._arm, head, weights)[0]
        moved = kernels.posture_critic_secondary_step(q, E6, resolver._arm, head, weights, packed,
                                                      np.zeros((0, ARM.n * ARM.n)))[0]
        z = -packed[1] * (q - ARM.home)
        leaks.append(np.linalg.norm(J @ (moved - none)) / np.linalg.norm(J @ z))
    assert leaks[1] < 0.05 and leaks[1] < leaks[0] / 5


def test_none_is_the_kernels_path_without_the_term():
    """secondary="none" packs nothing: the kernels' plain entry points are called as before."""
    assert secondary.pack_secondary("none", ARM, 0.5) is None
    for name in ("pinv", "dls", "critic", "lqr"):
        r = make_resolver(name)
        assert r.secondary == "none" and r._secondary is None
        assert not any("secondary" in k.__name__ for k in r._kernels)
        np.testing.assert_array_equal(r.solve(Q_BAND, E3), make_resolver(name, secondary="none").solve(Q_BAND, E3))


def test_an_unknown_objective_is_refused_naming_the_choices():
    with pytest.raises(ValueError, match="choose one of none, limits, manipulability, posture"):
        make_resolver("pinv", secondary="elbow-up")


# ---------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("m", [3, 6])
def test_the_jacobian_derivative_is_that_of_the_model(m):
    q = Q_BAND
    n_t = P if m == 3 else ARM.n
    J = ARM.jacobian(q)[:, :n_t]
    out = np.empty((m, n_t))
    for k in range(n_t):
        null_space.jacobian_derivative(J, k, m, out)
        d = np.eye(ARM.n)[k] * 1e-6
        fd = (ARM.jacobian(q + d) - ARM.jacobian(q - d))[:m, :n_t] / 2e-6
        np.testing.assert_allclose(out, fd, atol=1e-8)


@pytest.mark.parametrize("m", [3, 6])
def test_the_manipulability_gradient_is_the_central_difference_of_w(m):
    n_t = P if m == 3 else ARM.n
    for q in (ARM.home, Q_BAND):
        J = ARM.jacobian(q)[:, :n_t]
        u, s, vt = np.linalg.svd(J[:m], full_matrices=False)
        grad = np.empty(n_t)
        w = null_space.manipulability_gradient(np.ascontiguousarray(J), m, u, s, vt, grad)
        assert w == pytest.approx(_w(J[:m]), rel=1e-12)
        fd = _central(lambda x, rest=q[n_t:]: _w(ARM.jacobian(np.r_[x, rest])[:m, :n_t]), q[:n_t])
        np.testing.assert_allclose(grad, fd, atol=1e-8 * np.abs(fd).max())
        z = np.empty(n_t)
        null_space.manipulability_step(np.ascontiguousarray(J), m, u, s, vt, secondary.GAINS["manipulability"], z)
        np.testing.assert_allclose(z, secondary.GAINS["manipulability"] * fd / w, atol=1e-8 * np.abs(fd / w).max())


@pytest.mark.parametrize("name,h", [("limits", _h_limits),
                                    ("posture", lambda q: 0.5 * float((q - ARM.home[:len(q)]) @ (q - ARM.home[:len(q)])))])
def test_the_joint_objectives_steps_are_minus_k_times_the_central_difference_of_h(name, h):
    arm = kernels.pack_arm(ARM, 0.5)
    for q in (Q_BAND, ARM.home, np.r_[ARM.limits.upper[:3] - 0.05, ARM.limits.lower[3:] + 0.1]):
        for n_t in (P, ARM.n):
            z = np.empty(n_t)
            null_space.joint_objective_step(q, arm, _packed(name), z)
            np.testing.assert_allclose(z, -secondary.GAINS[name] * _central(h, q[:n_t]), atol=1e-8)
    z = np.empty(ARM.n)
    null_space.joint_objective_step(ARM.home, arm, _packed("limits"), z)
    assert not z.any()  # home is out of every band: no push


def test_the_null_motion_never_carries_a_joint_into_the_limits_band():
    """cap_null_motion: one factor on the whole step (direction kept), none toward a limit inside the band."""
    arm, packed = kernels.pack_arm(ARM, 0.5), _packed("posture")
    lo, hi = ARM.limits.lower, ARM.limits.upper
    edge = lo + secondary.BAND * (hi - lo)
    q = ARM.home.copy()
    q[2] = edge[2] + 0.004                      # 4 mrad outside the lower band
    nz = np.zeros(ARM.n)
    nz[2], nz[0] = -0.008, 0.002
    null_space.cap_null_motion(nz, q, arm, packed)
    np.testing.assert_allclose(nz, np.array([0.001, 0, -0.004, 0, 0, 0, 0]), rtol=1e-6)
    q[2] = edge[2] - 0.01                       # inside it: no motion further in
    nz = np.zeros(ARM.n)
    nz[2], nz[0] = -0.001, 0.002
    null_space.cap_null_motion(nz, q, arm, packed)
    assert np.abs(nz).max() <= 2 * secondary.BAND_CREEP and nz[2] >= -secondary.BAND_CREEP
    nz = np.full(ARM.n, 0.05)
    null_space.cap_null_motion(nz, ARM.home, arm, packed)
    np.testing.assert_allclose(nz, np.full(ARM.n, secondary.NULL_FRACTION * 0.5))


# ---------------------------------------------------------------------------- long loops
def _circle(resolver_name: str, sec: str, q0: np.ndarray, steps: int = 300, radius: float = 0.03):
    """`steps` steps of two laps of a horizontal circle through the start's flange position (position task,
    kinematic plant q ← q + Δθ): (min joint margin, min √det(JJᵀ) of the 6×n J) over steps 100.., the clamps and
    the largest tracking error then (m)."""
    r = make_resolver(resolver_name, secondary=sec)
    q = q0.copy()
    centre = ARM.fk(q)[:3, 3] - [radius, 0, 0]
    margin, w, worst, clamps = np.inf, np.inf, 0.0, 0
    for k in range(steps):
        a = 4 * np.pi * (k + 1) / steps
        goal = centre + radius * np.array([np.cos(a), np.sin(a), 0.0])
        q = q + r.solve(q, goal - ARM.fk(q)[:3, 3])
        clamps += r.last_violations
        if k >= 100:
            margin = min(margin, float(np.min(np.minimum(q - ARM.limits.lower, ARM.limits.upper - q))))
            w = min(w, _w(ARM.jacobian(q)))
            worst = max(worst, float(np.linalg.norm(goal - ARM.fk(q)[:3, 3])))
    return margin, w, clamps, worst


@pytest.mark.parametrize("resolver", ["pinv", "dls"])
def test_limits_and_manipulability_keep_the_arm_away_on_a_long_circle(resolver):
    """From θ3 in its band, limits keeps a margin larger by > 0.15 rad; from home, manipulability a √det(JJᵀ)
    larger by > 10 %; the task tracked within 0.05 mm and nothing clamped, with and without."""
    start = ARM.home + np.array([0.0, 0.0, -2.45, 0.0, 0.0, 0.0, 0.0])
    none, limits = _circle(resolver, "none", start), _circle(resolver, "limits", start)
    assert limits[0] > none[0] + 0.15
    none, manip = _circle(resolver, "none", ARM.home), _circle(resolver, "manipulability", ARM.home)
    assert manip[1] > 1.1 * none[1]
    for run in (none, limits, manip):
        assert run[2] == 0 and run[3] < 5e-5


def test_the_critics_objectives_act_on_a_long_circle_near_home():
    """The critic's own N_c from home: limits a larger margin, manipulability a larger √det(JJᵀ), the task still
    tracked within 0.2 mm, nothing clamped."""
    none, limits, manip = (_circle("critic", sec, ARM.home) for sec in ("none", "limits", "manipulability"))
    assert limits[0] > none[0] + 0.02 and manip[1] > 1.03 * none[1]
    for run in (none, limits, manip):
        assert run[2] == 0 and run[3] < 2e-4


def test_positioning_accuracy_with_an_objective_loses_at_most_a_point_to_none():
    """evaluate's 10-step accuracy (100 pairs per family, seed 3): no objective loses more than 1 point to none
    (it acts in the null space only; limits gains some: fewer clamps from random starts near a limit), and every
    home-family pair still ends within 0.5 mm."""
    def within(sec):
        job, _ = build_job(DEFAULT_CRITIC, "both", 100, 10, 3, ("pinv", "critic"), secondary=sec)
        with open_executor(1, None) as executor:
            return evaluate_job(job, executor)
    base = within("none")
    for sec in ("limits", "manipulability", "posture"):
        other = within(sec)
        for family, block in base.items():
            for name, stats in block.items():
                assert other[family][name]["within_0.5mm"] >= stats["within_0.5mm"] - 0.01, (sec, family, name)
        assert all(stats["within_0.5mm"] == 1.0 for stats in other["home"].values())


# ---------------------------------------------------------------------------- CLI
def test_the_parsers_choices_are_the_objectives():
    from vservo.cli_types import SECONDARY_NAMES
    from vservo.settings import SECONDARIES
    assert SECONDARY_NAMES == SECONDARIES == secondary.NAMES == tuple(secondary.OBJECTIVES)


@pytest.mark.parametrize("command", [["reach"], ["evaluate", "--pairs", "2"], ["servo"]])
def test_a_bad_objective_names_the_choices(capsys, command):
    with pytest.raises(SystemExit) as exit_:
        main([*command, "--secondary", "elbow"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and "invalid choice: 'elbow'" in err
    assert "'none', 'limits', 'manipulability', 'posture'" in err


def test_reach_and_evaluate_record_the_objective(capsys):
    assert main(["reach", "--resolver", "pinv", "--secondary", "posture", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["secondary"] == "posture" and r["final_error_mm"] < 0.05
    assert main(["evaluate", "--pairs", "3", "--resolvers", "pinv,dls", "--secondary", "limits", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["secondary"] == "limits" and set(r["results"]["home"]) == {"pinv", "dls"}
    assert main(["reach", "--resolver", "pinv", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["secondary"] == "none"


def test_servo_records_the_objective_in_its_summary_and_settings(capsys, tmp_path):
    assert main(["servo", "--json", "--scenario", "moving", "--duration", "1", "--kinematic", "--resolver", "pinv",
                 "--secondary", "limits", "--start-offset", "0.002", "--start-roll", "1",
                 "--record", str(tmp_path / "rec")]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["secondary"] == "limits" and r["success"] == 1 and r["joints_clamped"] == 0
    meta = json.loads((tmp_path / "rec" / "sequence.json").read_text())
    assert meta["servo"]["secondary"] == "limits"


def test_the_servo_settings_take_the_objective():
    from vservo.settings import DEFAULTS, ServoSettings, SettingsError
    assert DEFAULTS.secondary == "none" and ServoSettings.from_recording({}).secondary == "none"
    assert ServoSettings.from_dict(ServoSettings(secondary="posture").to_dict()).secondary == "posture"
    with pytest.raises(SettingsError, match="secondary must be one of none, limits, manipulability, posture"):
        ServoSettings(secondary="elbow")
