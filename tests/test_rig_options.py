"""The rig's command-line options (`vservo.commands.rig_options`): can.Bus keywords checked by meaning,
python-can's own spellings (-i/-c/-b, --bus-kwargs), the CiA 402 options --eds and --heartbeat-timeout,
and options refused for a backend that would ignore them."""
import argparse
import inspect

import pytest

from vservo.cli import main
from vservo.commands.rig_options import add_robot_arguments, check_robot_arguments


def exit_status(argv: list[str]) -> int:
    """`vservo.cli.main(argv)`'s status, whether returned or raised by argparse."""
    try:
        return main(argv)
    except SystemExit as exc:
        return exc.code


def parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser(exit_on_error=False)
    add_robot_arguments(p)
    return p.parse_args(list(argv))


@pytest.mark.parametrize(("option", "message"), [
    ("port=abc", "port=abc: port must be an integer ≥ 0"),
    ("port=-3", "port=-3: port must be an integer ≥ 0"),
    ("port=70000", "port=70000: port must be at most 65535"),
    ("bitrate=1.5e5", "bitrate=1.5e5: bitrate must be an integer ≥ 0"),
    ("receive_own_messages=maybe", "receive_own_messages=maybe: receive_own_messages is true or false"),
    ("fd=", "fd=: fd is true or false"),
    ("poll_interval=nan", "poll_interval=nan: poll_interval must be a number ≥ 0"),
    ("=1", "expected KEY=VALUE"),
    ("port", "expected KEY=VALUE"),
])
def test_a_known_keyword_is_refused_by_meaning_naming_option_and_key(capsys, option, message):
    for flag in ("--bus-option", "--bus-kwargs"):
        assert exit_status(["servo", "--backend", "powercube", flag, option]) == 2
        err = capsys.readouterr().err
        assert f"argument {flag}: {message}" in err, err


def test_keywords_are_typed():
    args = parse("--bus-option", "port=43200", "--bus-option", "receive_own_messages=yes",
                 "--bus-kwargs", "fd=0", "poll_interval=0.01", "app_name=MyCanApp", "serial=1234", "ratio=.5",
                 "flag=True", "text=1e3x")
    assert args.bus_option == [("port", 43200), ("receive_own_messages", True), ("fd", False),
                               ("poll_interval", 0.01), ("app_name", "MyCanApp"), ("serial", 1234),
                               ("ratio", 0.5), ("flag", True), ("text", "1e3x")]
    assert all(type(v) is type(w) for (_, v), w in zip(args.bus_option, (1, True, False, 0.1, "", 1, 0.1, True, "")))


def test_python_can_short_options():
    args = parse("-i", "virtual", "-c", "bus7", "-b", "500000", "--bus-kwargs", "hop_limit=0")
    assert (args.interface, args.channel, args.bitrate, args.bus_option) == ("virtual", "bus7", 500000,
                                                                            [("hop_limit", 0)])


@pytest.mark.parametrize(("argv", "message"), [
    (["--backend", "powercube", "--bus-option", "channel=x"], "--bus-option channel: use --channel"),
    (["--backend", "cia402", "--bus-kwargs", "interface=virtual"], "--bus-option interface: use --interface"),
    (["--backend", "powercube", "--bus-option", "port=1", "--bus-kwargs", "port=2"], "--bus-option port: given 2 times"),
    (["--backend", "powercube", "--eds", "drive.eds"], "--eds is not an option of --backend powercube (only of cia402)"),
    (["--backend", "powercube", "--heartbeat-timeout", "1"],
     "--heartbeat-timeout is not an option of --backend powercube (only of cia402)"),
    (["--eds", "drive.eds"], "--eds: only for a CAN backend"),
    (["--heartbeat-timeout", "2"], "--heartbeat-timeout: only for a CAN backend"),
    (["--backend", "cia402", "--eds", "."], "--eds .: is a folder, not an EDS file"),
    (["--backend", "cia402", "--eds", "/dev/zero"], "--eds /dev/zero: not a regular file"),
    (["--backend", "cia402", "--eds", "no/such.eds"], "--eds no/such.eds: no such file"),
])
def test_refused_before_any_work(argv, message):
    with pytest.raises(ValueError, match="^" + message.replace(".", r"\.").replace("(", r"\(").replace(")", r"\)")):
        check_robot_arguments(parse(*argv))


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "x"])
def test_heartbeat_timeout_is_a_positive_number_of_seconds(value):
    with pytest.raises(argparse.ArgumentError, match=f"expected a positive number of seconds, got '{value}'"):
        parse("--backend", "cia402", f"--heartbeat-timeout={value}")


def test_cia402_options_accepted(tmp_path):
    eds = tmp_path / "drive.eds"
    eds.write_text("[FileInfo]\n")
    args = parse("--backend", "cia402", "--eds", str(eds), "--heartbeat-timeout", "1.5",
                 "--can-log", str(tmp_path / "bus.asc"))
    check_robot_arguments(args)  # --can-log is for both CAN backends
    assert (args.eds, args.heartbeat_timeout) == (str(eds), 1.5)


def test_heartbeat_timeout_help_shows_the_drivers_default():
    from hal.cia402.driver import Cia402Chain
    default = inspect.signature(Cia402Chain).parameters["heartbeat_timeout"].default
    p = argparse.ArgumentParser()
    add_robot_arguments(p)
    text = " ".join(p.format_help().split())
    assert f"(default: the driver's, {default:g} s)" in text


def test_ids_help_uses_one_form():
    p = argparse.ArgumentParser()
    add_robot_arguments(p)
    text = " ".join(p.format_help().split())
    assert "e.g. 1-7 or 1,2,3,4,5,6,7" in text and "e.g. 2-8 or 2,3,4,5,6,7,8 (default 2-8)" in text


def test_cia402_options_reach_the_driver_and_the_bus_is_logged(monkeypatch, capsys, tmp_path):
    """`servo --backend cia402 -i virtual --eds F --heartbeat-timeout S --can-log F.asc`: the driver is
    opened with them, and the log holds the run's frames (--can-log is no longer PowerCube's only)."""
    import can

    import vservo.commands.rig as rig
    from hal.cia402.od import EDS_FILE
    opened = {}
    real = rig.open_robot

    def spy(name, **kwargs):
        opened.update(kwargs)
        return real(name, **kwargs)

    monkeypatch.setattr(rig, "open_robot", spy)
    log = tmp_path / "bus.asc"
    status = main(["servo", "--backend", "cia402", "-i", "virtual", "--eds", str(EDS_FILE), "--heartbeat-timeout",
                   "3", "--can-log", str(log), "--dry-run", "--trials", "1", "--max-iter", "2", "--features", "paper"])
    assert status in (0, 1), capsys.readouterr().err  # a dry run of 2 iterations does not converge
    assert (opened["eds"], opened["heartbeat_timeout"], opened["can_log"]) == (str(EDS_FILE), 3.0, str(log))
    frames = list(can.LogReader(str(log)))
    assert any(m.arbitration_id == 0x000 for m in frames) and any(0x600 < m.arbitration_id < 0x680 for m in frames)


def test_the_id_count_is_the_arm_models_joint_count():
    from rigmodel.kinematics import HOME
    from vservo.commands.arm_option import load_robot
    from vservo.commands.rig_options import virtual_ids
    args = parse("--backend", "cia402", "--nodes", "2-8")      # no --robot here: the PowerCube's model
    assert load_robot(args).n == len(HOME) and virtual_ids("powercube", load_robot(args).n) == list(range(1, len(HOME) + 1))
    check_robot_arguments(args)
    args.robot = "xarm6"                                         # as cli_types.add_robot_arguments sets it
    with pytest.raises(ValueError, match=r"--nodes 2,3,4,5,6,7,8: 7 ids, the arm model has 6 joints \(xarm6"):
        check_robot_arguments(args)
