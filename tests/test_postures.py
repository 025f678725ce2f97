"""Start-posture families: the pose envelope (home-reached poses with small and large rotations)."""
import numpy as np

from rigmodel import load_arm
from rigmodel.kinematics import HOME, rotation_exp, rotation_log
from vservo.resolution.postures import (
    ENVELOPE_ROLL,
    ENVELOPE_TILT,
    envelope_box,
    envelope_goals,
    reach_pose_from,
    sample_postures,
)

ARM = load_arm("powercube")


def test_pose_reach_lands_on_the_goal_poses_by_forward_kinematics():
    goals = envelope_goals(ARM, np.random.default_rng(0), 200, *envelope_box(ARM))
    q, ok = reach_pose_from(ARM, goals)
    assert ok.mean() > 0.6   # rolls past the wrist's ±160° need the other joints, not always in reach
    T = ARM.fk_batch(q[ok])
    np.testing.assert_allclose(T[:, :3, 3], goals[ok, :3, 3], atol=1e-6)
    assert np.abs(rotation_log(goals[ok, :3, :3] @ np.swapaxes(T[:, :3, :3], 1, 2))).max() < 1e-6
    # the batched reach is the one-at-a-time inverse kinematics, seeded at home alike
    i = int(np.flatnonzero(ok)[0])
    np.testing.assert_allclose(q[i], ARM.inverse_kinematics(goals[i], HOME, tol=1e-10), atol=1e-4)


def test_envelope_goals_roll_about_the_tool_axis_and_tilt_within_the_bound():
    lower, upper = envelope_box(ARM)
    goals = envelope_goals(ARM, np.random.default_rng(1), 4000, lower, upper)
    R_home = ARM.fk(HOME)[:3, :3]
    tilt = np.arccos(np.clip(goals[:, :3, 2] @ R_home[:, 2], -1, 1))
    assert tilt.max() <= ENVELOPE_TILT + 1e-12 and np.quantile(tilt, 0.9) > 0.8 * ENVELOPE_TILT
    # the tilt is the shortest swing taking home's tool axis to the goal's; what is left is a roll about it
    axis = np.cross(R_home[:, 2], goals[:, :3, 2])
    swing = rotation_exp(axis / np.linalg.norm(axis, axis=1, keepdims=True) * tilt[:, None])
    roll = rotation_log(np.swapaxes(swing, 1, 2) @ goals[:, :3, :3] @ R_home.T)
    np.testing.assert_allclose(np.cross(roll, R_home[:, 2]), 0.0, atol=1e-9)
    psi = roll @ R_home[:, 2]
    assert np.abs(psi).max() <= ENVELOPE_ROLL + 1e-9 and np.quantile(np.abs(psi), 0.9) > 0.8 * ENVELOPE_ROLL
    assert np.all((goals[:, :3, 3] >= lower) & (goals[:, :3, 3] <= upper))


def test_envelope_postures_lie_within_the_limits_with_the_flange_in_the_box():
    lower, upper = envelope_box(ARM)
    q = sample_postures(ARM, np.random.default_rng(2), 300, "envelope", lower, upper)
    assert q.shape == (300, 7)
    assert np.all((q >= ARM.limits.lower) & (q <= ARM.limits.upper))
    x = ARM.fk_batch(q)[:, :3, 3]
    assert np.all((x >= lower - 1e-6) & (x <= upper + 1e-6))
    assert np.ptp(q[:, 6]) > 4.0   # the wrist rolls far: large rotations are in the family
