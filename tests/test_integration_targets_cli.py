"""`vservo servo`/`replay` with targets in the simulator: a tracked region gives today's numbers, a tag servoes
with the image law and with pbvs, the arrow turns back from 170°, clutter, a recorded tag run replays exactly."""
import json

import pytest

from vservo.cli import main


def servo_json(capsys, *argv, status=0):
    code = main(["servo", "--json", "--kinematic", *argv])
    out = capsys.readouterr().out
    assert code == status, out[-2000:]
    return json.loads(out)


def test_a_tracked_region_gives_the_default_numbers(capsys):
    default = servo_json(capsys, "--trials", "1", "--seed", "4", "--features", "paper")
    tracked = servo_json(capsys, "--trials", "1", "--seed", "4", "--features", "paper", "--target", "region", "--roi",
                         "0,0,320,240")
    assert default["target"] is None and tracked["target"] == "region:dark"
    assert tracked["per_trial"] == default["per_trial"] and default["success"] == 1


@pytest.mark.parametrize("law", ["ibvs", "pbvs"])
def test_a_tag_is_servoed_to_the_desired_pose(capsys, law, tmp_path):
    r = servo_json(capsys, "--trials", "2", "--seed", "6", "--target", "apriltag:36h11:0", "--tag-size", "0.05",
                   "--law", law, "--record", str(tmp_path / "rec"))
    assert r["success"] == 2 and r["features"] == "points" and r["law"] == law, r["per_trial"]
    assert r["max_position_error_mm"] < 1.0 and r["max_rotation_error_deg"] < 0.5
    assert main(["replay", str(tmp_path / "rec" / "trial_001"), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert replayed["matches_recorded"] is True and replayed["feature_set"] == ("pbvs" if law == "pbvs" else "points")


def test_the_exact_render_servoes_the_default_set(capsys):
    r = servo_json(capsys, "--trials", "2", "--seed", "5", "--render", "exact")
    assert r["success"] == 2 and r["max_tilt_deg"] < 0.05, r["per_trial"]


@pytest.mark.parametrize("features", ["paper", "moments"])
def test_the_arrow_turns_back_from_a_near_half_turn(capsys, features):
    """Rolled up to ±170°: both sets turn back the shorter way and end within 1 mm / 0.5° (the moment set on the
    arrow's shape moments, `ShapeMoments`, extracted to order 5)."""
    r = servo_json(capsys, "--trials", "2", "--seed", "3", "--scene-target", "arrow", "--start-roll", "170",
                   "--features", features)
    assert r["success"] == 2, r["per_trial"]


def test_clutter_is_servoed_on_the_tracked_target_and_replays(capsys, tmp_path):
    """The run records the box its desired target was taken in, so the replay takes the same one."""
    r = servo_json(capsys, "--trials", "1", "--seed", "5", "--scenario", "clutter", "--features", "paper",
                   "--record", str(tmp_path / "rec"))
    assert r["target"] == "region:dark" and r["success"] == 1, r["per_trial"]
    meta = json.loads((tmp_path / "rec" / "sequence.json").read_text())
    assert meta["servo"]["target"] == "region:dark" and len(meta["desired_roi"]) == 4
    assert main(["replay", str(tmp_path / "rec"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["matches_recorded"] is True


@pytest.mark.parametrize("argv, words", [
    (["--law", "pbvs"], "--law pbvs servoes on the target's pose: it needs a tag target"),
    (["--target", "apriltag:36h11:0", "--features", "moments"], "--features moments: s_x, s_y need"),
    (["--target", "region", "--tag-size", "0.05"], "--tag-size applies to a tag target"),
    (["--target", "region", "--roi", "1,2"], "--roi '1,2': give X,Y,W,H"),
    (["--target", "dots"], "--target 'dots': give the number of dots"),
    (["--target", "apriltag:36h11:0", "--scene-target", "arrow"], "--scene-target arrow: the scene shows the tag"),
    (["--camera", "0", "--desired", "x.png", "--scene-target", "arrow"], "--scene-target applies to simulator"),
    (["--camera", "0", "--desired", "x.png", "--render", "exact"], "--render applies to simulator"),
])
def test_refused_target_options_are_one_line_errors(capsys, argv, words):
    assert main(["servo", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1, err


def test_the_scene_targets_offered_are_the_simulators():
    from hal.sim.shapes import SHAPES
    from vservo.commands.servo import SCENE_TARGETS
    assert SCENE_TARGETS == SHAPES


def test_replay_refuses_target_options_with_a_sequence(capsys):
    assert main(["replay", "data/images/clean", "--target", "region"]) == 2
    assert "--target: a sequence brings its own" in capsys.readouterr().err


@pytest.mark.parametrize("pattern", [False, True])
def test_replay_reads_a_folder_of_images_or_a_printf_pattern(capsys, tmp_path, pattern):
    """Frames without a sequence.json (e.g. a public dataset's folder) run as a video does."""
    import shutil
    for i in range(3):
        shutil.copy(f"data/images/clean/frame_{i:04d}.png", tmp_path / f"frame_{i:04d}.png")
    source = str(tmp_path / "frame_%04d.png") if pattern else str(tmp_path)
    assert main(["replay", source, "--desired", "data/images/clean/desired.png", "--intrinsics", "250,250,160,120",
                 "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["frames"] == 3 and r["valid"] == 3 and r["feature_set"] == "moments"
