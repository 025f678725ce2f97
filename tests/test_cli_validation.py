"""Every CLI input is checked by meaning before any work; every failure is one line with a status."""
import logging
import os
import signal
import sys

import numpy as np
import pytest

from rigmodel import load_arm
from rigmodel.kinematics import HOME
from vservo import cli
from vservo.cli import main
from vservo.resolution.critic import FuzzyCritic

BAD_ARGUMENTS = [  # (argv, words the one-line error must contain)
    (["train", "--out", "{tmp}/c.npz", "--steps", "0"], "--steps: 0 is outside 1..1,000"),
    (["train", "--out", "{tmp}/c.npz", "--points", "0"], "--points: 0 is outside 1..10,000,000"),
    (["train", "--out", "{tmp}/c.npz", "--points", "1e12"], "--points: 1e12 is outside 1..10,000,000"),
    (["train", "--out", "{tmp}/c.npz", "--points", "2.5"], "--points: '2.5' is not an integer"),
    (["train", "--out", "{tmp}/c.npz", "--zones", "1000"], "--zones: 1000 is outside 2..40"),
    (["train", "--out", "{tmp}/c.npz", "--learning-rate", "nan"], "--learning-rate: 'nan' is not a finite number"),
    (["train", "--out", "{tmp}/c.npz", "--learning-rate", "-0.5"], "--learning-rate: -0.5 is outside (0, 1]"),
    (["train", "--out", "{tmp}/c.npz", "--learning-rate", "1.5"], "--learning-rate: 1.5 is outside (0, 1]"),
    (["train", "--out", "{tmp}/c.npz", "--q", "-10"], "--q: -10 is outside (0, 1e+06]"),
    (["train", "--out", "{tmp}/c.npz", "--r", "inf"], "--r: 'inf' is not a finite number"),
    (["train", "--out", "{tmp}/c.npz", "--radii", "0.1,-0.2"], "--radii: -0.2 is outside [0.0001, 5] m"),
    (["train", "--out", "{tmp}/c.npz", "--radii", ","], "--radii: ',': expected 1 to 20 comma-separated numbers"),
    (["train", "--out", "{tmp}/c.npz", "--seed", "-1"], "--seed: -1 is outside 0..4,294,967,295"),
    (["train", "--out", "{tmp}/missing/c.npz"], "--out: {tmp}/missing/c.npz: folder {tmp}/missing does not exist"),
    (["train", "--out", "{tmp}/c"], "--out: {tmp}/c: the file name must end in .npz"),
    (["train", "--out", "{tmp}"], "is a folder, not a file"),
    (["evaluate", "--pairs", "1e10"], "--pairs: 1e10 is outside 1..100,000"),
    (["evaluate", "--pairs", "0"], "--pairs: 0 is outside 1..100,000"),
    (["evaluate", "--steps", "0"], "--steps: 0 is outside 1..1,000"),
    (["evaluate", "--resolvers", "critic,magic"], "--resolvers: 'critic,magic': unknown name 'magic'"),
    (["reach", "--goal", "1e308,0,0"], "--goal: point '1e308,0,0': each coordinate must lie within ±5 m"),
    (["reach", "--goal", "nan,0,0"], "--goal: point 'nan,0,0': expected three finite numbers"),
    (["reach", "--start", "0.3,0.1"], "--start: point '0.3,0.1': expected three finite numbers"),
    (["reach", "--steps", "0"], "--steps: 0 is outside 1..10,000"),
    (["reach", "--plot", "{tmp}/p.xyz"], "--plot: {tmp}/p.xyz: the file name must end in .png, .pdf, .svg"),
    (["features", "{tmp}/img.png", "--max-image-pixels", "0"], "--max-image-pixels: 0 is outside"),
    (["features", "{tmp}/img.png", "--plot", "{tmp}/none/p.png"], "folder {tmp}/none does not exist"),
    (["urdf", "--out", "{tmp}/none/x.urdf"], "folder {tmp}/none does not exist"),
    (["bench", "--only", "everything"], "--only: invalid choice"),
]

BAD_VALUES = [  # parsed fine, refused by meaning before any work: (argv, words)
    (["features", "{tmp}/img.png", "--intrinsics", "1e308,1e308,0,0"], "fx = 1e+308 px"),
    (["features", "{tmp}/img.png", "--intrinsics", "100,100,5000,20"], "lies outside the 80×60 image"),
    (["features", "{tmp}/img.png", "--intrinsics", "100,100,x,20"], "expected four numbers"),
    (["features", "{tmp}/nothing.png"], "{tmp}/nothing.png: image is missing"),
    (["features", "{tmp}/text.png"], "{tmp}/text.png: not a PNG or JPEG"),
    (["features", "{tmp}/huge.png"], "{tmp}/huge.png: image is 30000×30000 px, beyond the limit"),
    (["reach", "--critic", "{tmp}/text.png"], "not a vservo critic file"),
    (["reach", "--critic", "{tmp}/negative_q.npz"], "Q must be symmetric positive definite"),
    (["evaluate", "--critic", "{tmp}/negative_q.npz"], "Q must be symmetric positive definite"),
    (["reach", "--start", "4,4,4"], "is not reachable from the home posture"),
    (["reach", "--plot", "{tmp}/exists.png"], "--plot {tmp}/exists.png: the file exists (--force overwrites it)"),
    (["train", "--out", "{tmp}/exists.npz"], "--out {tmp}/exists.npz: the file exists (--force overwrites it)"),
]


@pytest.fixture
def tmp(tmp_path):
    import cv2
    from test_safe_io import png_header

    from rigmodel.camera import CameraIntrinsics
    from vservo.vision.synthetic import facing_pose, render_target
    intr = CameraIntrinsics(fx=100.0, fy=100.0, cx=39.5, cy=29.5, width=80, height=60)
    cv2.imwrite(str(tmp_path / "img.png"), render_target(intr, facing_pose(0.2), size=(0.06, 0.04)))
    (tmp_path / "text.png").write_text("hello")
    (tmp_path / "huge.png").write_bytes(png_header(30_000, 30_000, bytes(100)))
    (tmp_path / "exists.png").write_bytes(b"keep me")
    (tmp_path / "exists.npz").write_bytes(b"keep me")
    c = FuzzyCritic.from_riccati(load_arm("powercube").position_jacobian(HOME)[1])
    np.savez(tmp_path / "negative_q.npz", format_version=1, kind="vservo-fuzzy-critic", lower=c.grid.lower,
             upper=c.grid.upper, zones=np.array(c.grid.zones), width=0.5, weights=c.weights, Q=-10 * np.eye(3),
             r=c.r, settings="{}")
    return tmp_path


def fill(argv, tmp):
    return [a.replace("{tmp}", str(tmp)) for a in argv]


def one_line_error(capsys, command):
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith(f"vservo {command}: error: "), err
    assert not any("Traceback" in line for line in err)
    return err


@pytest.mark.parametrize("argv, words", BAD_ARGUMENTS, ids=[" ".join(a[:3]) for a, _ in BAD_ARGUMENTS])
def test_bad_arguments_are_refused_with_the_command_usage(capsys, tmp, argv, words):
    with pytest.raises(SystemExit) as exit_:
        main(fill(argv, tmp))
    assert exit_.value.code == 2
    err = one_line_error(capsys, argv[0])
    assert err[0].startswith(f"usage: vservo {argv[0]} ")  # the sub-command's usage, not the top level's
    assert fill([words], tmp)[0] in err[-1]


@pytest.mark.parametrize("argv, words", BAD_VALUES, ids=[" ".join(a[:3]) for a, _ in BAD_VALUES])
def test_bad_values_are_one_line_errors(capsys, tmp, argv, words):
    assert main(fill(argv, tmp)) == 2
    err = one_line_error(capsys, argv[0])
    assert len(err) == 1 and fill([words], tmp)[0] in err[0]
    assert (tmp / "exists.png").read_bytes() == b"keep me" and (tmp / "exists.npz").read_bytes() == b"keep me"


def test_mistyped_flag_reports_the_subcommand_usage(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", "--pears", "3"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.startswith("usage: vservo evaluate ")
    assert "vservo evaluate: error: unrecognized arguments: --pears 3" in err


def test_force_overwrites(capsys, tmp):
    assert main(["reach", "--steps", "2", "--plot", str(tmp / "exists.png"), "--force", "--json"]) == 0
    assert (tmp / "exists.png").stat().st_size > 10_000


def test_unexpected_errors_are_one_line_and_debug_shows_the_traceback(capsys, monkeypatch):
    def broken(*a, **k):
        raise ZeroDivisionError("float division by zero")
    monkeypatch.setattr("vservo.resolution.evaluation.run_to_goal", broken)
    assert main(["reach"]) == 1
    err = one_line_error(capsys, "reach")
    assert err == ["vservo reach: error: ZeroDivisionError: float division by zero (--debug shows the traceback)"]
    assert main(["--debug", "reach"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and err.strip().endswith("float division by zero")
    assert main(["reach", "--debug"]) == 1  # also after the command
    assert "Traceback" in capsys.readouterr().err


@pytest.mark.parametrize("command, patch", [(["evaluate", "--pairs", "2"], "vservo.resolution.evaluation.evaluate_job"),
                                            (["train", "--out", "{tmp}/t.npz"], "vservo.commands.train.build_critic"),
                                            (["bench", "--only", "resolver"], "vservo.bench.resolver.compare")])
def test_ctrl_c_is_one_line_and_status_130(capsys, monkeypatch, tmp, command, patch):
    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(patch, interrupted)
    assert main(fill(command, tmp)) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"vservo {command[0]}: interrupted"
    assert not (tmp / "t.npz").exists()


@pytest.mark.parametrize("signum, status, word", [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")])
def test_a_stop_that_an_import_turns_into_another_error_is_still_the_stop(capsys, monkeypatch, signum, status, word):
    """A signal during an extension module's initialisation can come out as its ImportError (numpy's C-API
    import does this): once a stop signal has arrived, whatever error ends the run is reported as the stop."""
    def imports_numpy_when_the_signal_lands(*a, **k):
        try:
            os.kill(os.getpid(), signum)
            signal.pause()  # the handler raises Stopped at once
        except KeyboardInterrupt as exc:
            raise ImportError("numpy.core.multiarray failed to import") from exc
    monkeypatch.setattr("vservo.resolution.evaluation.run_to_goal", imports_numpy_when_the_signal_lands)
    assert main(["reach"]) == status
    assert capsys.readouterr().err.strip().splitlines()[-1] == f"vservo reach: {word}"


def test_a_stop_that_lands_in_a_finalizer_still_ends_the_run(capsys, monkeypatch):
    """A signal handled while a finalizer runs (the collector's, e.g. during an import) raises where Python
    swallows the exception ("Exception ignored in …"): it is delivered again and ends the command."""
    class Dropped:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # the handler runs here: its Stopped cannot leave __del__
                pass

    went_on = []

    def a_finalizer_takes_the_signal(*a, **k):
        Dropped()
        for _ in range(10 ** 7):  # the command goes on: the stop delivered again must end it here
            pass
        went_on.append(True)
        raise RuntimeError("the stop was swallowed")
    monkeypatch.setattr("vservo.resolution.evaluation.run_to_goal", a_finalizer_takes_the_signal)
    assert main(["reach"]) == 130 and not went_on
    assert capsys.readouterr().err.strip().splitlines()[-1] == "vservo reach: interrupted"


def test_a_closed_pipe_ends_quietly(capsys, monkeypatch):
    class ClosedPipe:
        def write(self, text):
            raise BrokenPipeError(32, "Broken pipe")

        def flush(self):
            pass
    monkeypatch.setattr(sys, "stdout", ClosedPipe())
    assert main(["reach", "--steps", "1"]) == cli.EXIT_BROKEN_PIPE
    assert capsys.readouterr().err == ""


@pytest.fixture
def restore_logging():
    root = logging.getLogger()
    level, handlers = root.level, list(root.handlers)
    yield
    root.setLevel(level)
    root.handlers[:] = handlers


@pytest.mark.parametrize("flags, level", [([], logging.WARNING), (["-v"], logging.INFO), (["-vv"], logging.DEBUG),
                                          (["--verbose", "--verbose"], logging.DEBUG)])
def test_verbosity_configures_logging(capsys, restore_logging, flags, level):
    assert main([*flags, "reach", "--steps", "1", "--json"]) == 0
    assert logging.getLogger().level == level
    assert capsys.readouterr().out.startswith("{")  # stdout holds the JSON only


def test_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    assert "(default: 500000)" in out and "(default: 0.5)" in out and "(default: 80000)" in out


def test_features_says_when_the_polarity_is_probably_wrong(capsys, tmp):
    assert main(["features", str(tmp / "img.png"), "--light"]) == 0  # a dark target on a light background
    out = capsys.readouterr().out
    assert "touches the image border" in out and "with --dark a target is found: the polarity is probably wrong" in out
    assert main(["features", str(tmp / "img.png"), "--json"]) == 0
    assert '"valid": true' in capsys.readouterr().out


def test_outputs_are_write_tested_not_just_permission_checked(capsys):
    with pytest.raises(SystemExit):  # root passes os.access checks; /proc takes no new files
        main(["train", "--out", "/proc/c.npz"])
    assert "--out: /proc/c.npz: folder /proc is not writable" in capsys.readouterr().err
