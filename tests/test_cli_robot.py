"""--robot NAME|FILE.urdf (--base-link, --tip-link) on replay, reach, train, evaluate, bench, capture, calibrate
hand-eye and urdf: checked by meaning before any work (one line, exit 2), the arm handed to the library and
named in the JSON; a recorded sequence replays on the arm it records (the PowerCube) as before."""
import json
from pathlib import Path

import numpy as np
import pytest

from rigmodel.robots import SHIPPED, shipped_urdf
from vservo.cli import main
from vservo.commands.calibrate import from_nominal

ROOT = Path(__file__).resolve().parent.parent
CLEAN = ROOT / "data" / "images" / "clean"
PATTERN = "chessboard:9x6:0.01"

#: Each command's arguments but --robot, enough for it to reach the arm's check ({tmp}: a fresh folder).
COMMANDS = {
    "replay": ["replay", str(CLEAN)],
    "reach": ["reach"],
    "train": ["train", "--out", "{tmp}/critic.npz"],
    "evaluate": ["evaluate", "--pairs", "1"],
    "bench": ["bench", "--only", "resolver"],
    "capture": ["capture", "--out", "{tmp}/views", "--pattern", PATTERN],
    "calibrate hand-eye": ["calibrate", "hand-eye", "--images", "{tmp}", "--pattern", PATTERN, "--intrinsics",
                           "{tmp}/camera.yaml"],
    "urdf": ["urdf", "--describe"],
}


def _argv(name, tmp_path, *robot):
    return [a.replace("{tmp}", str(tmp_path)) for a in COMMANDS[name]] + list(robot)


def one_line_error(argv, capsys) -> str:
    """The one stderr line of a refused command (exit 2, no traceback)."""
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    return err


def run_json(argv, capsys) -> dict:
    assert main([*argv, "--json"]) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def three_joint_urdf(path: Path) -> Path:
    """A URDF whose only chain has 3 revolute joints (a model needs 6)."""
    links = "".join(f'<link name="l{i}"/>' for i in range(4))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i - 1}"/><child link="l{i}"/>'
                     f'<axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/></joint>'
                     for i in range(1, 4))
    path.write_text(f'<robot name="short">{links}{joints}</robot>')
    return path


@pytest.fixture
def no_work(monkeypatch):
    """Every command's work, which the refusals must not reach."""
    def refuse(*_a, **_k):
        raise AssertionError("the work started")
    for target in ("vservo.commands.train.build_critic", "vservo.resolution.evaluation.sample_pairs",
                   "vservo.resolution.evaluation.run_to_goal", "vservo.commands.capture.open_rig",
                   "vservo.commands.calibrate.load_intrinsics", "vservo.commands.replay.replay",
                   "vservo.bench.resolver.run"):
        monkeypatch.setattr(target, refuse)


@pytest.mark.parametrize("name", COMMANDS)
def test_a_missing_urdf_file_is_one_line(name, tmp_path, capsys, no_work):
    missing = tmp_path / "nowhere" / "arm.urdf"
    err = one_line_error(_argv(name, tmp_path, "--robot", str(missing)), capsys)
    assert err.startswith(f"vservo {name.split()[0]}: error: ") and str(missing) in err


@pytest.mark.parametrize("name", COMMANDS)
def test_an_unknown_link_is_one_line(name, tmp_path, capsys, no_work):
    err = one_line_error(_argv(name, tmp_path, "--robot", "xarm6", "--tip-link", "link_nowhere"), capsys)
    assert "tip_link 'link_nowhere' is not a link of the URDF" in err and "link6" in err


@pytest.mark.parametrize("name", ["reach", "urdf", "calibrate hand-eye"])
def test_a_urdf_without_six_revolute_joints_is_one_line(name, tmp_path, capsys, no_work):
    short = three_joint_urdf(tmp_path / "short.urdf")
    err = one_line_error(_argv(name, tmp_path, "--robot", str(short)), capsys)
    assert "3 revolute joints" in err and "at least 6" in err


def test_a_branching_urdf_names_its_ends(tmp_path, capsys):
    err = one_line_error(["urdf", "--describe", "--robot", str(shipped_urdf("panda"))], capsys)
    assert "panda_leftfinger" in err and "panda_rightfinger" in err


# ---------------------------------------------------------------------------- urdf
def test_urdf_describes_a_shipped_arm_with_its_published_limits(capsys):
    d = run_json(["urdf", "--robot", "xarm6", "--describe"], capsys)
    truth = SHIPPED["xarm6"]
    assert (d["robot"], d["joints"], d["base_link"], d["tip_link"]) == ("xarm6", 6, "link_base", "link6")
    assert [j["name"] for j in d["chain"]] == list(truth.joint_names)
    np.testing.assert_allclose([j["lower"] for j in d["chain"]], truth.limits.lower)
    np.testing.assert_allclose([j["upper"] for j in d["chain"]], truth.limits.upper)
    np.testing.assert_allclose([j["max_velocity"] for j in d["chain"]], truth.limits.max_velocity)
    assert all(j["max_acceleration"] is None for j in d["chain"])  # UFactory publishes none
    np.testing.assert_allclose([j["home"] for j in d["chain"]], np.radians(truth.home_deg))


def test_urdf_describes_a_file_chain_as_pinocchio_reads_it(capsys):
    pin = pytest.importorskip("pinocchio")
    path = shipped_urdf("panda")
    d = run_json(["urdf", "--robot", str(path), "--tip-link", "panda_link8", "--describe"], capsys)
    model = pin.buildModelFromUrdf(str(path))
    names = [model.names[i] for i in range(1, model.njoints) if model.names[i].startswith("panda_joint")]
    idx = [model.getJointId(n) - 1 for n in names]
    assert d["urdf"] == str(path) and d["tip_link"] == "panda_link8" and [j["name"] for j in d["chain"]] == names
    np.testing.assert_allclose([j["lower"] for j in d["chain"]], model.lowerPositionLimit[idx])
    np.testing.assert_allclose([j["upper"] for j in d["chain"]], model.upperPositionLimit[idx])
    np.testing.assert_allclose([j["max_velocity"] for j in d["chain"]], model.velocityLimit[idx])


def test_urdf_writes_a_shipped_urdf_arm_as_installed(tmp_path, capsys):
    out = tmp_path / "p.urdf"
    d = run_json(["urdf", "--robot", "panda", "--out", str(out)], capsys)
    assert d["robot"] == "panda" and d["source"] == str(shipped_urdf("panda"))
    assert out.read_bytes() == shipped_urdf("panda").read_bytes()


def test_urdf_writes_no_copy_of_a_urdf_file(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = one_line_error(["urdf", "--robot", str(shipped_urdf("xarm6"))], capsys)
    assert "--describe" in err and not list(tmp_path.iterdir())


# ---------------------------------------------------------------------------- reach, evaluate, train, bench
def test_reach_names_the_arm(capsys):
    d = run_json(["reach", "--resolver", "pinv", "--steps", "3"], capsys)
    assert (d["robot"], d["joints"]) == ("powercube", 7) and len(d["steps"][0]["q"]) == 7


@pytest.mark.parametrize("robot, joints", [("xarm6", 6), ("panda", 7)])
def test_reach_steps_another_arm(robot, joints, capsys):
    from rigmodel import load_arm
    d = run_json(["reach", "--robot", robot, "--resolver", "pinv", "--goal", "0.4,0.1,0.3"], capsys)
    assert (d["robot"], d["joints"]) == (robot, joints) and all(len(r["q"]) == joints for r in d["steps"])
    arm = load_arm(robot)
    np.testing.assert_allclose(arm.fk(d["steps"][-1]["q"])[:3, 3], [0.4, 0.1, 0.3], atol=1e-6)  # its own tip
    np.testing.assert_allclose(arm.fk(d["steps"][0]["q"])[:3, 3], d["start"], atol=1e-6)


def test_evaluate_runs_pinv_and_dls_on_another_arm(capsys):
    d = run_json(["evaluate", "--robot", "xarm6", "--pairs", "3", "--steps", "3", "--resolvers", "pinv,dls"], capsys)
    assert (d["robot"], d["joints"]) == ("xarm6", 6) and set(d["results"]["home"]) == {"pinv", "dls"}


def test_evaluate_names_the_arm(capsys):
    d = run_json(["evaluate", "--pairs", "2", "--steps", "2", "--resolvers", "pinv"], capsys)
    assert (d["robot"], d["joints"]) == ("powercube", 7)


def test_evaluate_refuses_the_powercube_critic_for_another_arm(capsys, no_work):
    from vservo.resolution.resolver import DEFAULT_CRITIC
    err = one_line_error(["evaluate", "--pairs", "1", "--robot", "panda", "--critic", str(DEFAULT_CRITIC)], capsys)
    assert "panda" in err and "powercube" in err


def test_train_fits_a_critic_to_another_arm_and_records_it(tmp_path, capsys):
    from rigmodel import load_arm
    from vservo.resolution.critic import FuzzyCritic
    out = tmp_path / "xarm6.npz"
    d = run_json(["train", "--robot", "xarm6", "--out", str(out), "--points", "200", "--steps", "2", "--zones", "2",
                  "--fit-postures", "300", "--validation", "0"], capsys)
    arm, critic = load_arm("xarm6"), FuzzyCritic.load(out)
    assert (d["robot"], d["joints"]) == ("xarm6", 6) and critic.settings["robot"] == "xarm6"
    p = len(arm.position_joints)  # θ1 turns the shoulder frame: the premises are θ2..θp
    assert critic.grid.joints == tuple(range(1, p)) and critic.r.shape == (p,)
    run = run_json(["reach", "--robot", "xarm6", "--critic", str(out)], capsys)
    assert all(len(r["q"]) == 6 for r in run["steps"]) and run["final_error_mm"] < run["steps"][0]["error_mm"]
    assert "trained for arm 'xarm6'" in one_line_error(["reach", "--robot", "panda", "--critic", str(out)], capsys)


def test_train_zones_are_counted_on_the_arms_premises(tmp_path, capsys, no_work):
    err = one_line_error(["train", "--robot", "iiwa14", "--out", str(tmp_path / "c.npz"), "--zones", "2,2,2"], capsys)
    assert "take 1 or 5 counts (θ2..θ6)" in err


def test_bench_hands_the_arm_to_the_sections_that_take_one(capsys, monkeypatch):
    monkeypatch.setattr("vservo.bench.kinematics.run", lambda quick, arm=None: ({"joints": arm.n}, "kinematics"))
    monkeypatch.setattr("vservo.bench.resolver.run", lambda quick: ({}, "resolver"))
    d = run_json(["bench", "--only", "kinematics", "--robot", "xarm6"], capsys)
    assert d == {"robot": "xarm6", "joints": 6, "kinematics": {"joints": 6}}
    err = one_line_error(["bench", "--only", "resolver", "--robot", "xarm6"], capsys)
    assert "bench section resolver measures only the PowerCube" in err


def test_bench_leaves_out_the_sections_that_measure_only_the_powercube(capsys, monkeypatch):
    from vservo.commands.bench import SECTIONS
    for name in SECTIONS:
        monkeypatch.setattr(f"vservo.bench.{name}.run", lambda quick: 1 / 0)
    monkeypatch.setattr("vservo.bench.kinematics.run", lambda quick, arm=None: ({"joints": arm.n}, "kinematics"))
    d = run_json(["bench", "--robot", "xarm6"], capsys)
    assert d["kinematics"] == {"joints": 6} and d["skipped"] == [s for s in SECTIONS if s != "kinematics"]


# ---------------------------------------------------------------------------- replay
def test_replay_keeps_the_recorded_powercube_and_its_result(capsys):
    recorded = run_json(["replay", str(CLEAN)], capsys)
    named = run_json(["replay", str(CLEAN), "--robot", "powercube"], capsys)
    assert (recorded["robot"], recorded["joints"]) == ("powercube", 7)
    assert recorded["matches_recorded"] is True and recorded["has_q"]
    assert named == recorded


def test_replay_refuses_an_arm_of_another_joint_count(capsys):
    err = one_line_error(["replay", str(CLEAN), "--robot", "xarm6"], capsys)
    assert "6 joints" in err and "have 7" in err and "powercube" in err


def test_replay_uses_the_arm_a_sequence_records(tmp_path, capsys):
    seq, table = tmp_path / "seq", tmp_path / "r.csv"
    assert main(["servo", "--robot", "xarm6", "--resolver", "pinv", "--trials", "1", "--max-iter", "4",
                 "--record", str(seq)]) in (0, 1)
    capsys.readouterr()
    d = run_json(["replay", str(seq), "--csv", str(table)], capsys)
    assert (d["robot"], d["joints"]) == ("xarm6", 6) and d["matches_recorded"] is True
    assert all(len(r["dq"]) == 6 for r in d["rows"])
    assert table.read_text().splitlines()[0].endswith(",dq1,dq2,dq3,dq4,dq5,dq6")
    file = run_json(["replay", str(seq), "--robot", str(shipped_urdf("xarm6"))], capsys)  # the same chain
    assert file["matches_recorded"] is True and file["rows"] == d["rows"]
    assert "have 6 (recorded on xarm6)" in one_line_error(["replay", str(seq), "--robot", "panda"], capsys)


def test_replay_links_need_robot(capsys):
    err = one_line_error(["replay", str(CLEAN), "--tip-link", "flange"], capsys)
    assert "--tip-link needs --robot" in err


# ---------------------------------------------------------------------------- calibrate hand-eye
def test_hand_eye_refuses_views_captured_on_another_arm(tmp_path, capsys, no_work):
    (tmp_path / "capture.json").write_text(json.dumps({"format": "vservo-capture/1", "robot": "panda"}))
    err = one_line_error(_argv("calibrate hand-eye", tmp_path), capsys)
    assert "captured on panda" in err and "--robot panda" in err


def test_capture_and_hand_eye_on_another_arm_find_its_mount(tmp_path, capsys):
    """The Panda's views are planned by its kinematics and their poses are its fk: the hand-eye finds the
    simulator's mount, the Panda's own, and refuses the views for the default arm."""
    views, cam = tmp_path / "views", tmp_path / "camera.yaml"
    board = "chessboard:8x5:0.008"
    captured = run_json(["capture", "--robot", "panda", "--out", str(views), "--pattern", board, "--views", "10",
                         "--kinematic"], capsys)
    run_json(["calibrate", "camera", "--images", str(views), "--pattern", board, "--out", str(cam)], capsys)
    hand_eye = ["calibrate", "hand-eye", "--images", str(views), "--pattern", board, "--intrinsics", str(cam)]
    d = run_json([*hand_eye, "--robot", "panda"], capsys)
    assert captured["robot"] == d["robot"] == "panda"
    assert d["from_nominal"]["mm"] < 1.0 and d["from_nominal"]["deg"] < 0.2
    assert "captured on panda" in one_line_error(hand_eye, capsys)


def test_from_nominal_measures_the_offset_and_the_turn():
    nominal = np.eye(4)
    c, s = np.cos(np.radians(3.0)), np.sin(np.radians(3.0))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [0.0, 0.002, 0.0]
    d = from_nominal(T, nominal)
    assert d["mm"] == pytest.approx(2.0) and d["deg"] == pytest.approx(3.0)
