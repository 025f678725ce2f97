"""ServoPipeline with a Target: the region target gives today's numbers on a clean scene, and keeps servoing
on the target it acquired when look-alikes enter the view."""
import numpy as np

from rigmodel.camera import CameraIntrinsics
from vservo.loop.pipeline import ServoPipeline, build_pipeline
from vservo.vision.synthetic import facing_pose, render_target
from vservo.vision.targets import RegionTarget

INTR = CameraIntrinsics.from_fov(320, 240, 60.0)


def _pipelines(target):
    desired = render_target(INTR, facing_pose(0.10, yaw=0.3))
    plain = build_pipeline({"resolver": "pinv"}, INTR, 0.10, desired_image=desired)
    other = build_pipeline({"resolver": "pinv"}, INTR, 0.10, desired_image=desired)
    tracked = ServoPipeline(other.law, INTR, other.resolver, dt=other.dt, hand_eye=other.hand_eye, task=other.task,
                            target=target)
    return plain, tracked


def test_region_target_gives_the_default_numbers_on_a_clean_scene():
    plain, tracked = _pipelines(RegionTarget())
    q = np.radians([5, 30, 0, 60, 0, 40, 0])
    for i in range(4):
        frame = render_target(INTR, facing_pose(0.11 - 0.003 * i, x=0.004 - 0.001 * i, yaw=0.5 - 0.05 * i))
        a, b = plain.step(frame, q), tracked.step(frame, q)
        assert a.valid and b.valid
        np.testing.assert_array_equal(a.error, b.error)
        np.testing.assert_array_equal(a.v_c, b.v_c)
        np.testing.assert_array_equal(a.dq, b.dq)


def test_the_acquired_target_is_kept_when_a_look_alike_appears():
    """A second target of the same size enters the view: the default extraction loses it (ambiguous), the
    tracked pipeline keeps commanding from its own target."""
    target = RegionTarget()
    plain, tracked = _pipelines(target)
    pose = facing_pose(0.2, x=-0.04, yaw=0.45)
    first = render_target(INTR, pose)
    assert tracked.step(first).valid
    twin = np.minimum(first, render_target(INTR, facing_pose(0.2, x=0.04, y=0.02, yaw=-0.3)))
    assert not plain.step(twin).valid and "ambiguous" in plain.step(twin).reason
    rec = tracked.step(twin)
    assert rec.valid
    alone = tracked.step(first)
    np.testing.assert_allclose(rec.v_c, alone.v_c, atol=1e-12)
    tracked.reset()  # a new run acquires again: with two look-alikes and no ROI there is no choice
    assert target.track is None and "ambiguous" in tracked.step(twin).reason
