"""`vservo servo` exit status (README table): 0 all converged, 1 not converged or a fault during the run
(with the summary so far), 2 refused before any motion, 128 + signal for a stop signal."""
import json

import pytest

from hal.errors import BusError, RobotError
from vservo.cli import main
from vservo.servo import Servo

QUICK = ["--resolver", "pinv", "--features", "paper"]


def fail_at(monkeypatch, n: int, error: BaseException) -> None:
    """The n-th iteration (counted over the whole command) raises `error`."""
    original, calls = Servo._iteration, []

    def iteration(self, k, realtime):
        calls.append(k)
        if len(calls) == n:
            raise error
        return original(self, k, realtime)
    monkeypatch.setattr(Servo, "_iteration", iteration)


def test_a_failed_simulator_trial_exits_1(capsys):
    assert main(["servo", "--json", "--trials", "1", "--max-iter", "1", "--kinematic", *QUICK]) == 1
    r = json.loads(capsys.readouterr().out)
    assert r["success"] == 0 and r["trials"] == 1


@pytest.mark.parametrize("backend", ["sim", "powercube", "cia402"])
def test_a_robot_fault_during_the_run_exits_1_with_the_summary_so_far(monkeypatch, capsys, backend):
    bus = ["--kinematic"] if backend == "sim" else ["--backend", backend, "--interface", "virtual"]
    fail_at(monkeypatch, 3, BusError("bus off"))
    assert main(["servo", "--trials", "2", "--max-iter", "5", *QUICK, *bus]) == 1
    captured = capsys.readouterr()
    assert "stopped by BusError: bus off; the arm was halted" in captured.err
    assert captured.out.startswith(f"vservo servo --backend {backend}")


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_a_refusal_before_any_motion_exits_2(monkeypatch, capsys, backend):
    def refuse(robot, args):
        raise RobotError("chain refused to enable")
    monkeypatch.setattr("vservo.commands.servo.confirm", refuse)
    assert main(["servo", "--trials", "1", "--max-iter", "3", *QUICK, "--backend", backend,
                 "--interface", "virtual"]) == 2
    captured = capsys.readouterr()
    assert "error: chain refused to enable" in captured.err and captured.out == ""
