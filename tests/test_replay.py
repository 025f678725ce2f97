"""`vservo replay`: a sequence recorded by `vservo servo --record` replays to the same commands."""
import csv
import json

import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.camera import CameraIntrinsics
from rigmodel.kinematics import HOME
from vservo.cli import main
from vservo.commands.replay import csv_fields, replay
from vservo.loop.sequence import SequenceWriter, read_sequence
from vservo.resolution.critic import FuzzyCritic
from vservo.vision.synthetic import facing_pose, render_target


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    critic = root / "riccati.npz"
    FuzzyCritic.from_riccati(load_arm("powercube").jacobian(HOME)).save(critic)  # pose task
    assert main(["servo", "--trials", "1", "--seed", "3", "--max-iter", "14", "--scenario", "dropout",
                 "--critic", str(critic), "--record", str(root / "seq"), "--json"]) == 1  # not converged in 14
    assert (root / "seq" / "sequence.json").is_file()  # status 1 for not converged, not for an error
    return root / "seq"


def replay_json(capsys, *argv):
    assert main(["replay", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_replay_reproduces_the_recorded_commands_exactly(capsys, recorded):
    doc = json.loads((recorded / "sequence.json").read_text())
    r = replay_json(capsys, str(recorded))
    assert r["frames"] == len(doc["frames"]) == 14 and r["matches_recorded"] is True
    assert r["largest_difference"] == 0.0
    for frame, row in zip(doc["frames"], r["rows"]):
        assert row["file"] == frame["file"] and row["valid"] == frame["valid"]
        assert row["v_c"] == frame["v_c"] and row["dq"] == frame["dq"]  # bit for bit
    assert replay_json(capsys, str(recorded)) == r


def copy_sequence(source, target):
    target.mkdir(exist_ok=True)
    for f in source.iterdir():
        (target / f.name).write_bytes(f.read_bytes())
    return target


def test_a_moved_recording_replays_with_the_critic_it_carries(capsys, recorded, tmp_path):
    """The recording's own critic (from outside the folder) was copied in: the copy replays alike."""
    doc = json.loads((recorded / "sequence.json").read_text())
    assert doc["servo"]["critic"] == "recorded_critic.npz"
    r = replay_json(capsys, str(copy_sequence(recorded, tmp_path / "moved")))
    assert r["matches_recorded"] is True and r["largest_difference"] == 0.0


def test_a_critic_named_outside_the_folder_is_refused(capsys, recorded, tmp_path):
    moved = copy_sequence(recorded, tmp_path / "moved")
    doc = json.loads((moved / "sequence.json").read_text())
    doc["servo"]["critic"] = "../../../../etc/passwd"
    (moved / "sequence.json").write_text(json.dumps(doc))
    assert main(["replay", str(moved)]) == 2
    err = capsys.readouterr().err
    assert "field 'servo.critic' = '../../../../etc/passwd' does not name a file inside" in err


def test_lost_frames_are_reported_and_give_zero_velocity(capsys, recorded):
    r = replay_json(capsys, str(recorded))
    assert r["lost"] == [f"frame_{i:04d}.png" for i in range(5, 9)] and r["valid"] == 10
    for row in r["rows"][5:9]:
        assert not row["valid"] and "target lost" in row["reason"] and row["xg"] is None
        assert not any(row["v_c"]) and not any(row["dq"])
    assert all(any(row["v_c"]) for row in r["rows"][:5])


def test_tampered_sequence_no_longer_matches(recorded, tmp_path):
    doc = json.loads((recorded / "sequence.json").read_text())
    doc["frames"][3]["v_c"][0] += 1e-6
    for f in recorded.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    (tmp_path / "sequence.json").write_text(json.dumps(doc))
    result = replay(tmp_path)[0]
    assert result["matches_recorded"] is False and result["largest_difference"] == pytest.approx(1e-6, rel=1e-6)


def test_csv_and_plot(capsys, recorded, tmp_path):
    out, fig = tmp_path / "r.csv", tmp_path / "r.png"
    assert main(["replay", str(recorded), "--csv", str(out), "--plot", str(fig)]) == 0
    assert "replayed commands equal the recorded ones" in capsys.readouterr().out
    rows = list(csv.reader(out.open()))
    names = read_sequence(recorded).meta["servo"]["features"]
    assert names == "moments"
    assert tuple(rows[0]) == csv_fields(("x_n", "y_n", "a_n", "s_x", "s_y", "alpha"), 7)
    assert len(rows) == 15 and fig.stat().st_size > 10_000


def test_sequence_without_q_gives_v_c_only(capsys, tmp_path):
    intr = CameraIntrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=80, height=60)
    img = lambda x: render_target(intr, facing_pose(0.2, x=x), size=(0.06, 0.04))  # noqa: E731
    with SequenceWriter(tmp_path, intr, 0.2, desired_image=img(0.0), meta={"servo": {"resolver": "pinv"}}) as w:
        w.add(img(0.01), 0.0)
        w.add(img(0.0), 0.1)
    r = replay_json(capsys, str(tmp_path))
    assert r["frames"] == 2 and r["has_q"] is False and r["matches_recorded"] is None
    # target 1 cm right of centre at Z* = 0.2 m: L_xg,vx = −1/Z*, so v_x = K Z* e_x (camera moves towards it)
    assert "dq" not in r["rows"][0] and r["rows"][0]["v_c"][0] == pytest.approx(3.0 * 0.2 * 0.05, rel=1e-2)
    np.testing.assert_allclose(r["rows"][1]["v_c"], 0.0, atol=1e-12)


def test_bad_sequence_is_a_clean_error(capsys, recorded, tmp_path):
    for f in recorded.iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    (tmp_path / "frame_0004.png").unlink()
    assert main(["replay", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "frames[4].file" in err and "frame_0004.png is missing" in err


def test_multi_trial_record_writes_one_sequence_per_trial(tmp_path):
    assert main(["servo", "--trials", "2", "--max-iter", "3", "--kinematic", "--resolver", "pinv",
                 "--record", str(tmp_path), "--json"]) == 1  # not converged in 3 iterations
    assert [len(read_sequence(tmp_path / f"trial_{i:03d}")) for i in range(2)] == [3, 3]


SHIPPED = ("clean", "noise_blur_lighting", "target_lost")


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_sequences_replay_to_their_recorded_commands(name):
    from vservo.paths import IMAGES_DIR
    d = IMAGES_DIR / name
    assert sum(f.stat().st_size for f in d.iterdir()) < 2_000_000
    result, _ = replay(d)
    seq = read_sequence(d)
    # v_c depends on the images only; dq also on the shipped pose critic (re-record after retraining it),
    # and on the compiled kernel's summation order on this CPU (fastmath), hence a tolerance
    assert [row["v_c"] for row in result["rows"]] == [f.extra["v_c"] for f in seq.frame_info]
    np.testing.assert_allclose([row["dq"] for row in result["rows"]], [f.extra["dq"] for f in seq.frame_info],
                               rtol=1e-9, atol=1e-15)
    assert (len(result["lost"]) > 0) == (name == "target_lost")
    assert seq.meta["scenario"] == {"clean": "clean", "noise_blur_lighting": "effects", "target_lost": "dropout"}[name]


def test_replay_from_a_video_file(capsys, tmp_path):
    """A video (cv2.VideoCapture) replays like a sequence, without joint angles: features and v_c."""
    import cv2
    intr = CameraIntrinsics.from_fov(320, 240, 60.0)
    desired = render_target(intr, facing_pose(0.10, yaw=0.2))
    cv2.imwrite(str(tmp_path / "desired.png"), desired)
    path = tmp_path / "run.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (320, 240), isColor=False)
    offsets = np.linspace(0.02, 0.0, 6)
    for dx in offsets:
        writer.write(render_target(intr, facing_pose(0.10, x=dx, yaw=0.2)))
    writer.release()
    r = replay_json(capsys, str(path), "--desired", str(tmp_path / "desired.png"), "--depth", "0.1")
    assert r["frames"] == 6 and r["valid"] == 6 and r["has_q"] is False
    speeds = [np.linalg.norm(row["v_c"]) for row in r["rows"]]
    assert speeds[0] > 10 * speeds[-1] and all("dq" not in row for row in r["rows"])
    assert main(["replay", str(path)]) == 2
    assert "needs --desired" in capsys.readouterr().err
