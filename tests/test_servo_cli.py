"""`vservo servo`: one JSON object, the closed loop converging in sim and over the virtual CAN bus."""
import json

import pytest

from rigmodel import load_arm
from rigmodel.kinematics import HOME
from vservo.cli import build_parser, main
from vservo.commands.servo import _scene_look, servo_settings
from vservo.loop.pipeline import STAGES
from vservo.resolution.critic import FuzzyCritic

KEYS = {"trials", "success", "median_iterations", "final_position_error_mm", "final_rotation_error_deg",
        "iterations_per_s"}


@pytest.fixture(scope="module")
def critic(tmp_path_factory):
    """The Riccati-initialised critic (independent of the shipped, trained file)."""
    path = tmp_path_factory.mktemp("critic") / "riccati.npz"
    FuzzyCritic.from_riccati(load_arm("powercube").jacobian(HOME)).save(path)  # pose task
    return str(path)


def servo_json(capsys, *argv, status=0):
    code = main(["servo", "--json", *argv])
    assert status is None or code == status
    out = capsys.readouterr().out
    return json.loads(out)  # exactly one JSON document on stdout, or this raises


def test_sim_json_summary(capsys, critic, tmp_path):
    plot = tmp_path / "fig.png"
    r = servo_json(capsys, "--trials", "2", "--seed", "5", "--kinematic", "--critic", critic, "--render", "exact",
                   "--profile", "--plot", str(plot))
    assert KEYS <= r.keys() and r["trials"] == 2 and r["converged"] == 2
    assert r["median_iterations"] < 40 and r["iterations_per_s"] > 0
    assert set(r["profile_ms"]) == set(STAGES) and plot.stat().st_size > 10_000
    assert [t["trial"] for t in r["per_trial"]] == [0, 1]
    assert r["success"] == sum(t["converged"] and t["position_error_mm"] < 1 and t["rotation_error_deg"] < 0.5
                               for t in r["per_trial"])


def test_seeded_runs_repeat(capsys, critic):
    a = servo_json(capsys, "--trials", "1", "--seed", "2", "--kinematic", "--critic", critic, "--render", "exact")
    b = servo_json(capsys, "--trials", "1", "--seed", "2", "--kinematic", "--critic", critic, "--render", "exact")
    assert a["per_trial"] == b["per_trial"]


EXACT, FORMER_6DOF, FORMER_PAPER = {"exact_target": True, "supersample": 1}, {"supersample": 4}, {"supersample": 1}


@pytest.mark.parametrize("argv, render", [
    ([], EXACT), (["--features", "paper"], EXACT), (["--scene-target", "arrow"], EXACT),
    (["--target", "apriltag:36h11:0"], EXACT), (["--scenario", "clutter"], EXACT),
    (["--render", "supersampled"], FORMER_6DOF), (["--render", "supersampled", "--features", "paper"], FORMER_PAPER),
])
def test_every_target_is_drawn_exactly_unless_the_former_render_is_asked(argv, render):
    """The default render is exact for every target, feature set and scenario; --render supersampled is the
    former one: pybullet's, 4× supersampled for the 6-DOF set, aliased for the paper's."""
    args = build_parser().parse_args(["servo", *argv])
    look = _scene_look(args, servo_settings(args, None))
    assert {key: look[key] for key in ("exact_target", "supersample") if key in look} == render


def test_powercube_virtual_closes_the_loop_over_can(capsys, critic, tmp_path):
    log = tmp_path / "bus.asc"
    r = servo_json(capsys, "--backend", "powercube", "--interface", "virtual", "--trials", "1", "--seed", "1",
                   "--critic", critic, "--resolver", "critic", "--can-log", str(log), "--dt", "0.04", "--gain", "7.5",
                   "--features", "paper")
    assert r["backend"] == "powercube" and r["success"] == 1 and r["median_iterations"] < 60
    assert r["command_period_ms"]["median"] > 36.0   # paced: never faster than dt (a loaded machine is slower)
    import can
    frames = list(can.LogReader(str(log)))
    steps = [f for f in frames if 0x0E1 <= f.arbitration_id <= 0x0E7 and f.data[:2] == bytes([0x0B, 0x10])]
    answers = [f for f in frames if 0x0A1 <= f.arbitration_id <= 0x0A7]
    assert len(steps) >= 7 * 10 and len(answers) >= len(steps)   # FSTEP_ACK to all 7 every iteration


def test_wide_tilted_starts_servo_with_each_6dof_set(capsys):
    """The start options reach the trials (a start tilted up to 12°, rolled up to 60°) and the 6-DOF sets
    servo it away: ground truth within 1 mm and 0.5°, tilt included."""
    for features in ("moments", "points"):
        r = servo_json(capsys, "--trials", "1", "--kinematic", "--features", features, "--seed", "5",
                       "--start-offset", "0.05", "--start-roll", "60", "--start-tilt", "12")
        assert r["success"] == 1 and r["max_tilt_deg"] < 0.5, (features, r["per_trial"])


def test_settle_defaults_to_one_frame_in_the_simulator_and_three_on_a_live_camera():
    from vservo.cli import build_parser
    from vservo.commands.servo import check_arguments
    for argv, settle in ((["servo"], 1), (["servo", "--camera", "0", "--desired", "d.png"], 3),
                         (["servo", "--camera", "0", "--desired", "d.png", "--settle", "1"], 1)):
        args = build_parser().parse_args(argv)
        check_arguments(args)
        assert args.settle == settle, argv


def test_pinv_resolver_option(capsys):
    r = servo_json(capsys, "--trials", "1", "--kinematic", "--resolver", "pinv")
    assert r["resolver"] == "pinv" and r["converged"] == 1


@pytest.mark.parametrize("argv, message", [
    (["--interface", "virtual"], "only for a CAN backend"),
    (["--can-log", "bus.asc"], "only for a CAN backend"),
    (["--backend", "powercube", "--nodes", "2,3"], "use --modules"),
    (["--trials", "0"], "--trials must be in 1..10000"),
    (["--backend", "powercube", "--can-log", "bus.txt"], "use a .asc, .blf, .log file"),
    (["--camera", "0"], "needs --desired IMAGE"),
    (["--camera", "0", "--desired", "d.png", "--start-tilt", "5"], "--start-tilt applies to simulator trials"),
    (["--desired", "d.png"], "--desired is for a live camera"),
    (["--dt", "1e9"], "--dt must be a number in (0.001, 10], got 1000000000.0"),
    (["--gain", "0"], "--gain must be a number or 4 numbers in (0, 1000], got 0.0"),
    (["--settle", "0"], "--settle must be in 1..1000, got 0"),
    (["--backend", "powercube", "--interface", "virtual", "--modules", "1-6"],
     "--modules 1,2,3,4,5,6: 6 ids, the arm model has 7 joints"),
    (["--critic", "posture_critic.npz"], "a 3-D (position) critic; the pose task needs a 6-D (pose) critic"),
    (["--critic", "paper_pose_critic.npz", "--task", "position", "--features", "paper"],
     "a 6-D (pose) critic; the position task needs a 3-D (position) critic"),
    (["--start-tilt", "61"], "--start-tilt must be in [0, 60] °, got 61.0"),
    (["--start-offset", "-0.01"], "--start-offset must be in [0, 0.5] m, got -0.01"),
    (["--features", "points", "--task", "position"], "--task position is the paper's 4-DOF law"),
    (["--robot", "nosuch"], "--robot 'nosuch': arm 'nosuch' is neither a shipped arm (powercube, panda, iiwa14, xarm6)"),
    (["--robot", "panda", "--tip-link", "nolink"], "tip_link 'nolink' is not a link of the URDF"),
])
def test_bad_options_are_clean_errors(capsys, argv, message):
    assert main(["servo", *argv]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""


@pytest.mark.parametrize("argv, message", [
    (["--record", "/nonexistent/folder/run"], "folder /nonexistent/folder does not exist"),
    (["--record", "/dev/full"], "/dev/full: is a device, a pipe or a socket, not a folder"),
    (["--record", "{tmp}/a_file"], "a_file: is a file, not a folder"),
    (["--record", "/proc/rec"], "/proc/rec: folder /proc is not writable"),
    (["--seed", "-1"], "argument --seed: -1 is outside 0..4,294,967,295"),
    (["--plot", "{tmp}/p.xyz"], "the file name must end in .png, .pdf, .svg"),
    (["--plot", "/dev/full"], "/dev/full: is not a regular file"),
    (["--plot", "{tmp}"], "is a folder, not a file"),
    (["--video", "{tmp}/v.gif"], "the file name must end in .mp4, .avi"),
    (["--start-roll", "nan"], "argument --start-roll: 'nan' is not a finite number"),
])
def test_outputs_and_numbers_are_checked_while_parsing(capsys, tmp_path, argv, message):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SystemExit) as exit_:
        main(["servo", *[a.format(tmp=tmp_path) for a in argv]])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err, err


def test_an_existing_plot_is_not_overwritten_without_force(capsys, tmp_path):
    plot = tmp_path / "p.png"
    plot.write_bytes(b"old")
    assert main(["servo", "--trials", "1", "--plot", str(plot)]) == 2
    assert "--force" in capsys.readouterr().err and plot.read_bytes() == b"old"


def test_default_critic_converges(capsys):
    """The README's main job: the shipped pose critic reaches the desired pose."""
    r = servo_json(capsys, "--trials", "2", "--kinematic")
    assert r["resolver"] == "critic" and r["task"] == "pose" and r["features"] == "moments"
    assert r["converged"] == 2 and r["success"] == 2


@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_bare_shipped_critic_name_is_found_here_and_on_workers(capsys, tmp_path, monkeypatch, workers):
    """`--critic paper_pose_critic.npz` from a folder without that file: the shipped critic of that name."""
    monkeypatch.chdir(tmp_path)
    r = servo_json(capsys, "--trials", "2", "--kinematic", "--features", "paper", "--max-iter", "5",
                   "--critic", "paper_pose_critic.npz", "--workers", workers, status=None)
    assert r["trials"] == 2 and all(t["iterations"] == 5 or t["converged"] for t in r["per_trial"])


def test_record_is_not_overwritten_without_force(capsys, tmp_path):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "sequence.json").write_text("{}")
    assert main(["servo", "--trials", "1", "--kinematic", "--record", str(tmp_path / "run")]) == 2
    assert "--force" in capsys.readouterr().err


def test_gui_flag_reaches_the_scene(monkeypatch, capsys):
    """--gui asks pybullet for its GUI (no display here: the scene is recorded, not opened)."""
    import hal.sim.scene as scene_module
    seen = {}

    class Stop(Exception):
        pass

    def fake_scene(*args, **kwargs):
        seen.update(kwargs)
        raise Stop
    monkeypatch.setattr(scene_module, "SimScene", fake_scene)
    monkeypatch.setenv("DISPLAY", ":99")
    assert main(["servo", "--gui", "--trials", "1"]) != 0  # the fake scene stops the run
    assert seen["gui"] is True


def test_gui_without_a_display_is_a_clean_error(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    assert main(["servo", "--gui", "--trials", "1"]) == 2
    assert "needs a display" in capsys.readouterr().err


def test_video_of_a_sim_run_and_of_its_replay(capsys, tmp_path):
    """--video: one annotated frame per iteration, beside the third-person view in the simulator;
    replay draws the same run from its recording."""
    import cv2
    video, rec = tmp_path / "run.mp4", tmp_path / "rec"
    r = servo_json(capsys, "--trials", "1", "--kinematic", "--resolver", "pinv", "--max-iter", "12",
                   "--video", str(video), "--record", str(rec), status=None)
    cap = cv2.VideoCapture(str(video))
    frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = cap.read()
    cap.release()
    assert ok and frames == r["per_trial"][0]["iterations"] and first.shape[1] > 320  # camera + arm side by side
    assert video.stat().st_size < 20_000 * frames
    replayed = tmp_path / "replay.mp4"
    assert main(["replay", str(rec), "--video", str(replayed), "--json"]) == 0
    capsys.readouterr()
    cap = cv2.VideoCapture(str(replayed))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == frames
    cap.release()
    assert main(["servo", "--trials", "1", "--video", str(video)]) == 2  # not overwritten without --force
    assert "--force" in capsys.readouterr().err
