"""`vservo features` with --target/--roi/--tag-size/--reference: full-turn rotation from a reference image,
a tracked target among clutter, every tag in view, and every option checked by meaning."""
import json

import cv2
import numpy as np
import pytest
from test_alpha_full_turn import ARROW, RECTANGLE, draw
from test_targets import CLUTTER, L_SHAPE, _truth, place, scene

from vservo.cli import main


def _write(tmp_path, name, image):
    path = tmp_path / name
    cv2.imwrite(str(path), image)
    return str(path)


def _json(capsys, argv):
    assert main([*argv, "--json"]) == 0
    out = capsys.readouterr().out
    assert "NaN" not in out
    return json.loads(out)


@pytest.mark.parametrize("turn, expected", [(225.0, -135.0), (90.0, 90.0), (-170.0, -170.0), (180.0, 180.0)])
def test_reference_gives_the_rotation_over_the_whole_turn(tmp_path, capsys, turn, expected):
    ref = _write(tmp_path, "ref.png", draw(ARROW, 30.0, 28.0))
    img = _write(tmp_path, "img.png", draw(ARROW, 30.0 + turn, 28.0, centre=(150.0, 125.0)))
    out = _json(capsys, ["features", img, "--reference", ref])
    f = out["features"]
    assert f["valid"] and f["symmetric"] is False and out["alpha_turn"] == "full"
    assert abs((f["alpha_deg"] - expected + 180) % 360 - 180) < 0.5
    assert out["reference"]["features"]["valid"]


def test_reference_of_a_symmetric_target_is_modulo_180(tmp_path, capsys):
    ref = _write(tmp_path, "ref.png", draw(RECTANGLE, 10.0, 20.0))
    img = _write(tmp_path, "img.png", draw(RECTANGLE, 10.0 + 225.0, 20.0))
    out = _json(capsys, ["features", img, "--reference", ref])
    assert out["features"]["symmetric"] is True and out["alpha_turn"] == "half"
    assert out["features"]["alpha_deg"] == pytest.approx(45.0, abs=0.5)


def test_light_target_with_reference(tmp_path, capsys):
    ref = _write(tmp_path, "ref.png", 255 - draw(ARROW, 0.0, 28.0))
    img = _write(tmp_path, "img.png", 255 - draw(ARROW, 200.0, 28.0))
    out = _json(capsys, ["features", img, "--reference", ref, "--light"])
    assert out["polarity"] == "light" and abs(out["features"]["alpha_deg"] + 160.0) < 0.5


def test_target_with_roi_among_clutter(tmp_path, capsys):
    pts = place(L_SHAPE, (150, 110), 15)
    img = _write(tmp_path, "clutter.png", scene([pts, *CLUTTER]))
    assert main(["features", img, "--json"]) == 0
    assert "ambiguous" in json.loads(capsys.readouterr().out)["features"]["reason"]
    out = _json(capsys, ["features", img, "--target", "region", "--roi", "120,85,60,50"])
    assert out["target"] == "region:dark" and out["features"]["valid"]
    assert np.linalg.norm(np.array(out["features"]["centroid_px"]) - _truth(pts)) < 0.5


def test_reference_matches_the_target_in_clutter(tmp_path, capsys):
    ref = _write(tmp_path, "ref.png", scene([place(L_SHAPE, (160, 120), 0)]))
    pts = place(L_SHAPE, (170, 115), 200)
    img = _write(tmp_path, "img.png", scene([pts, *CLUTTER]))
    out = _json(capsys, ["features", img, "--target", "region", "--reference", ref])
    assert np.linalg.norm(np.array(out["features"]["centroid_px"]) - _truth(pts)) < 0.5
    assert abs((out["features"]["alpha_deg"] - 200 + 180) % 360 - 180) < 0.5


def test_every_tag_in_view_with_its_pose(tmp_path, capsys):
    markers = pytest.importorskip("vservo.vision.markers")
    image = np.full((240, 320), 170, np.uint8)
    for tag_id, (x, y), side in [(3, (30, 30), 80), (11, (190, 110), 64)]:
        tile = markers.render_tag("apriltag", "36h11", tag_id, side)
        image[y:y + tile.shape[0], x:x + tile.shape[1]] = tile
    img = _write(tmp_path, "tags.png", image)
    argv = ["features", img, "--target", "apriltag:36h11", "--tag-size", "0.053", "--intrinsics", "300,300,159.5,119.5"]
    out = _json(capsys, argv)
    assert [t["id"] for t in out["targets"]] == [3, 11]
    for t, side in zip(out["targets"], (80, 64)):
        assert np.shape(t["corners_px"]) == (4, 2) and np.shape(t["T_camera_tag"]) == (4, 4)
        assert t["T_camera_tag"][2][3] == pytest.approx(300 * 0.053 / side, rel=0.01)
    assert not out["features"]["valid"] and "ids 3, 11" in out["features"]["reason"]
    out = _json(capsys, [*argv[:3], "apriltag:36h11:11", *argv[4:]])
    assert out["features"]["valid"] and out["features"]["tag_id"] == 11 and out["target"] == "apriltag:36h11:11"
    assert main(argv) == 0 and "2 apriltag tag(s) in view" in capsys.readouterr().out


@pytest.mark.parametrize("extra, message", [
    (["--roi", "300,200,40,50"], "--roi: ROI 300,200,40,50 is not inside the 320×240 image"),
    (["--roi", "1,2,3"], "--roi: ROI '1,2,3': give X,Y,W,H"),
    (["--target", "blob"], "--target: target 'blob': unknown kind"),
    (["--target", "dots:1"], "3 ≤ N"),
    (["--target", "apriltag:36h11", "--dark"], "polarity"),
    (["--target", "region:light", "--dark"], "polarity given is dark"),
    (["--tag-size", "0.05"], "--tag-size applies to a tag target"),
    (["--target", "apriltag:36h11", "--tag-size", "0.05"], "needs the camera's --intrinsics"),
    (["--target", "region", "--tag-size", "0.05", "--intrinsics", "300,300,160,120"], "tag size applies"),
])
def test_options_are_checked_by_meaning(tmp_path, capsys, extra, message):
    img = _write(tmp_path, "img.png", draw(ARROW, 0.0, 28.0))
    assert main(["features", img, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


@pytest.mark.parametrize("value", ["0", "-0.05", "nan", "20"])
def test_tag_size_must_be_a_plausible_length(tmp_path, capsys, value):
    img = _write(tmp_path, "img.png", draw(ARROW, 0.0, 28.0))
    with pytest.raises(SystemExit) as exit_:
        main(["features", img, "--target", "apriltag:36h11", "--tag-size", value])
    assert exit_.value.code == 2 and "--tag-size" in capsys.readouterr().err


def test_reference_must_match_the_image(tmp_path, capsys):
    img = _write(tmp_path, "img.png", draw(ARROW, 0.0, 28.0))
    small = _write(tmp_path, "small.png", cv2.resize(draw(ARROW, 0.0, 28.0), (160, 120)))
    blank = _write(tmp_path, "blank.png", np.full((240, 320), 200, np.uint8))
    assert main(["features", img, "--reference", small]) == 2
    assert "is 160×120 but" in capsys.readouterr().err
    assert main(["features", img, "--reference", blank]) == 2
    assert "no usable target (uniform image" in capsys.readouterr().err
    assert main(["features", img, "--reference", str(tmp_path / "none.png")]) == 2
