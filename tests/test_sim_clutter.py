"""The simulator's clutter (`SimScene(clutter=True)`, `hal.sim.clutter`, the trials' `clutter` scenario)."""
import cv2
import numpy as np
import pytest

from hal.sim import clutter
from hal.sim.camera import SimCamera
from hal.sim.scene import SimScene
from hal.sim.shapes import parse_scene_target
from hal.sim.trials import SCENARIOS, ScenarioCamera, SimTrials, StartDistribution

THRESHOLD = 100  # between the dark target/distractors (≈ 11…30) and the textured table (≥ 150 · shading)


def _area(v):
    w = np.roll(v, -1, axis=0)
    return abs(0.5 * np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]))


def test_layout_keeps_the_size_classes_and_the_gaps():
    target = parse_scene_target("rectangle").plate
    for seed in range(3):
        placed = clutter.distractor_layout(np.random.default_rng(seed), target)
        assert len(placed) >= 5
        ratios = sorted(_area(d.outline) / _area(target) for d in placed)
        assert ratios[-1] > 1.25 and any(0.75 < r < 1.1 for r in ratios)  # some larger, some similar
        for i, d in enumerate(placed):
            assert clutter.GAP - 0.002 <= clutter.clearance(d.outline, target) <= clutter.REACH + 0.002
            assert all(clutter.clearance(d.outline, e.outline) >= clutter.SPACING - 0.002 for e in placed[:i])


@pytest.fixture(scope="module")
def scenes():
    with SimScene(clutter=True, exact_target=True, seed=5) as busy, SimScene(exact_target=True, seed=5) as clean:
        yield busy, clean


def _dark_regions(image):
    dark = (cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) < THRESHOLD).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(dark)
    return stats[1:, cv2.CC_STAT_AREA]


def test_clutter_shows_dark_regions_of_the_targets_size_and_leaves_the_target_alone(scenes):
    busy, clean = scenes
    T = busy.camera_pose_above_target(0.16, 0.5)
    image = busy.render(T)
    target_px = _area(busy.project(busy.target_outline(), T))
    areas = _dark_regions(image)
    similar = areas[(areas > 0.5 * target_px) & (areas < 2.0 * target_px)]
    assert len(similar) >= 3 and areas.max() > 1.2 * target_px  # the target among several, a larger one
    # the target's pixels and its neighbourhood: as in the clean scene, but for the table's texture
    uv = busy.project(busy.target_outline(), T).astype(np.float32)
    inner = np.zeros(image.shape[:2], np.uint8)
    cv2.fillPoly(inner, [np.round(uv).astype(np.int32)], 1)
    ring = cv2.dilate(inner, np.ones((15, 15), np.uint8)) - cv2.dilate(inner, np.ones((5, 5), np.uint8))
    inner = cv2.erode(inner, np.ones((5, 5), np.uint8))
    np.testing.assert_array_equal(image[inner > 0], clean.render(T)[inner > 0])
    assert cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)[ring > 0].min() > THRESHOLD + 20


def test_tool_hides_the_corner_and_the_texture_the_table(scenes):
    busy, clean = scenes
    T = busy.camera_pose_above_target(0.10)
    a, b = cv2.cvtColor(busy.render(T), cv2.COLOR_RGB2GRAY), cv2.cvtColor(clean.render(T), cv2.COLOR_RGB2GRAY)
    assert a[235, 315] == clutter.TOOL_GREY and busy.occluded([(315, 235)]).all() and not busy.occluded([(10, 10)]).any()
    assert b[5:40, 5:40].std() == 0 and a[5:40, 5:40].std() > 1.0  # the white table vs the noise texture


def test_clutter_scenario_needs_a_clutter_scene_and_starts_clear_of_the_tool(scenes):
    busy, clean = scenes
    with pytest.raises(ValueError, match="clutter"):
        ScenarioCamera(SimCamera(clean), SCENARIOS["clutter"])
    camera = ScenarioCamera(SimCamera(busy, grey=True), SCENARIOS["clutter"])
    trials = SimTrials(busy, camera, starts=StartDistribution(0.05, 180.0, 0.0), seed=3)
    frame = trials.desired_image()
    x, y, w, h = trials.desired_roi()
    uv = busy.project(busy.target_outline(), trials.desired_pose)
    assert (x, y) == tuple(np.floor(uv.min(axis=0)).astype(int) - 3) and x + w - 1 == int(np.ceil(uv[:, 0].max())) + 3
    assert frame.image[y + h // 2, x + w // 2] < THRESHOLD and frame.image[y + 1, x + 1] > THRESHOLD
    assert busy.effects.gradient == 0.25 and frame.image[:, :20].mean() < frame.image[:, 200:240].mean()
    for i in range(4):
        trials.begin(i)
        trials.draw_start()
        uv = busy.project(busy.target_outline())
        assert not busy.occluded(uv, 5.0).any()


def test_the_look_rebuilds_the_same_clutter(scenes):
    """A camera's render process rebuilds the scene from `look_kwargs` (`hal.sim.render_process`): same image."""
    busy, _ = scenes
    T = busy.camera_pose_above_target(0.12, 0.2)
    with SimScene(**busy.look_kwargs()) as copy:  # the effects are not in the look: compare the optics
        copy.set_configuration(busy.configuration())
        np.testing.assert_array_equal(copy.render_optics(T), busy.render_optics(T))


def test_exact_render_draws_the_table_as_pybullet_textures_it(scenes):
    """With the exact target the table patch is warped by its plane's homography instead of being textured by
    pybullet: away from the target the two images agree to 1 grey level."""
    busy, _ = scenes
    T = busy.camera_pose_above_target(0.13, -0.4)
    with SimScene(clutter=True, seed=5) as textured:
        textured.set_configuration(busy.configuration())
        a, b = busy.render_optics(T).astype(int), textured.render_optics(T).astype(int)
    near = np.zeros(a.shape[:2], np.uint8)
    cv2.fillPoly(near, [np.round(busy.project(busy.target_outline(), T)).astype(np.int32)], 1)
    away = cv2.dilate(near, np.ones((7, 7), np.uint8)) == 0
    assert np.abs(a - b)[away].max() <= 1
