"""`vservo train` says what it is doing: numba's first compilation announced, the Riccati fit's progress."""
import os
import subprocess
import sys

from rigmodel import load_arm
from vservo.cli import main
from vservo.commands.train import build_critic


def test_uncompiled_training_kernels_are_announced(tmp_path):
    # An empty numba cache folder: nothing is compiled for it yet (nothing is compiled here either).
    code = "import logging; logging.basicConfig(); from vservo.resolution.snac import announce_compile; announce_compile()"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)})
    assert "training kernels with numba: half a minute to a few minutes, once (cached afterwards)" in run.stderr


def test_train_announces_compilation_before_the_work_and_not_when_cached(capsys, tmp_path, monkeypatch):
    argv = ["train", "--out", str(tmp_path / "c.npz"), "--points", "200", "--steps", "2", "--zones", "2",
            "--premises", "position", "--validation", "0"]
    monkeypatch.setattr("vservo.resolution.snac.uncompiled_kernels", lambda: ["rigmodel.kinematics._chain"])
    monkeypatch.setattr("vservo.commands.train.build_critic", lambda *a, **k: 1 / 0)  # the work: not reached
    assert main(argv) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[0] == ("vservo: compiling 1 training kernels with numba: half a minute to a few minutes, once "
                      "(cached afterwards)")
    monkeypatch.setattr("vservo.resolution.snac.uncompiled_kernels", lambda: [])
    assert main([*argv, "--force"]) == 1
    assert "compiling" not in capsys.readouterr().err


def test_the_riccati_fit_reports_its_progress():
    calls = []
    critic, start = build_critic(load_arm("powercube"), "posture", "position", (2, 2, 2, 2, 2), 1000.0, 1.0, 300, 0,
                                 progress=lambda done, total, text: calls.append((done, total, text)))
    assert 0 < start["riccati_fit_residual"] < 1
    assert calls[0] == (0, None, "drawing 300 postures") and calls[1] == (1, None, "rule nodes")
    done = [c[0] for c in calls]
    assert done == sorted(done) and len(calls) > 10  # one call per least-squares iteration
    assert calls[-1][0] == calls[-1][1] and calls[-1][2] == "least squares"
