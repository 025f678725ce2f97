"""`vservo servo` exit status (README table): 0 all converged, 1 not converged or a fault during the run
(with the summary so far), 2 refused before any motion, 128 + signal for a stop signal."""
import json
import math
import signal

import pytest

from hal.errors import BusError, RobotError
from vservo.cli import main
from vservo.loop.servo import Interrupted, Servo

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
    assert captured.out.startswith(f"vservo servo --backend {backend}") and "nan" not in captured.out


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_a_refusal_before_any_motion_exits_2(monkeypatch, capsys, backend):
    def refuse(robot, args):
        raise RobotError("chain refused to enable")
    monkeypatch.setattr("vservo.commands.rig.confirm", refuse)
    assert main(["servo", "--trials", "1", "--max-iter", "3", *QUICK, "--backend", backend,
                 "--interface", "virtual"]) == 2
    captured = capsys.readouterr()
    assert "error: chain refused to enable" in captured.err and captured.out == ""
@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_a_signal_before_any_motion_says_nothing_moved(monkeypatch, capsys, backend):
    def interrupted(robot, args):
        raise Interrupted(signal.SIGTERM)
    monkeypatch.setattr("vservo.commands.rig.confirm", interrupted)
    assert main(["servo", "--trials", "1", *QUICK, "--backend", backend, "--interface", "virtual"]) == 143
    err = capsys.readouterr().err
    assert "stopped by SIGTERM; nothing had moved" in err and "halted" not in err, err


def test_an_interrupt_leaves_the_incomplete_trial_out_and_says_so(monkeypatch, capsys):
    """Trial 1 (5 iterations) is complete, trial 2 is interrupted at its 2nd iteration: the medians are
    those of trial 1, never `nan`, and the text says a trial was left out."""
    fail_at(monkeypatch, 7, Interrupted(signal.SIGINT))
    assert main(["servo", "--trials", "3", "--max-iter", "5", "--kinematic", *QUICK]) == 130
    out = capsys.readouterr().out
    assert "nan" not in out.lower() and "1 trial incomplete (interrupted), not counted" in out
    assert "/1  (features converged" in out  # one trial counted


def test_an_interrupt_in_json_is_strict_and_lists_the_incomplete_run(monkeypatch, capsys):
    fail_at(monkeypatch, 7, Interrupted(signal.SIGTERM))
    assert main(["servo", "--json", "--trials", "3", "--max-iter", "5", "--kinematic", *QUICK]) == 143
    text = capsys.readouterr().out
    r = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
    assert r["trials"] == 1 and [t["trial"] for t in r["per_trial"]] == [0]
    assert r["incomplete"][0]["trial"] == 1 and r["incomplete"][0]["iterations"] == 1
    assert all(v is None or not isinstance(v, float) or math.isfinite(v) for v in r["incomplete"][0].values())


def test_json_of_a_lost_target_is_strict(capsys):
    """A start 0.5 m off loses the target in every frame: its feature errors are null, never NaN."""
    assert main(["servo", "--json", "--trials", "1", "--max-iter", "2", "--kinematic", *QUICK,
                 "--start-offset", "0.5"]) == 1
    r = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
    t = r["per_trial"][0]
    assert t["lost_frames"] == 2 and t["centroid_error_px"] is None and t["alpha_error_deg"] is None


def test_a_dry_run_over_a_bus_sees_each_trial_start(capsys):
    """Dry run, trial mode, on a chain: nothing moves, so no trial converges (exit 1), and each trial is
    judged at its own random start (not at the pose of the run before)."""
    assert main(["servo", "--json", "--dry-run", "--trials", "2", "--max-iter", "2", *QUICK,
                 "--backend", "powercube", "--interface", "virtual"]) == 1
    r = json.loads(capsys.readouterr().out)
    errors = [t["position_error_mm"] for t in r["per_trial"]]
    assert r["success"] == 0 and errors[0] != errors[1] and min(errors) > 1.0
    assert all(t["measured_joint_motion_rad"] < 1e-3 for t in r["per_trial"])


@pytest.mark.parametrize("backend", ["powercube", "cia402"])
def test_a_fault_while_moving_to_the_first_start_exits_1(monkeypatch, capsys, backend):
    """The move to the first start is motion: a bus fault there is a fault during the run (it was exit 2,
    the usage code, since no servo iteration had run yet)."""
    def fault(self, robot, q0):
        raise BusError("node 3: no heartbeat within 500 ms")
    monkeypatch.setattr("hal.sim.trials.SimTrials.place", fault)
    assert main(["servo", "--trials", "2", "--max-iter", "3", *QUICK, "--backend", backend,
                 "--interface", "virtual"]) == 1
    captured = capsys.readouterr()
    assert "stopped by BusError: node 3: no heartbeat" in captured.err and "no trial completed" in captured.out


def test_a_lost_heartbeat_in_a_dry_run_is_a_fault(monkeypatch, capsys):
    """A dry run on the CiA 402 chain sends no motion command, so a heartbeat lost in the background
    meets none: the loop sees the latched halt and stops with exit 1, as a servo would."""
    from hal.cia402.errors import HeartbeatLost
    original, calls = Servo._iteration, []

    def iteration(self, k, realtime):
        calls.append(k)
        if len(calls) == 2:
            self.robot._background_fault(HeartbeatLost(4, 0.5))
        return original(self, k, realtime)
    monkeypatch.setattr(Servo, "_iteration", iteration)
    assert main(["servo", "--dry-run", "--trials", "2", "--max-iter", "5", *QUICK, "--backend", "cia402",
                 "--interface", "virtual"]) == 1
    captured = capsys.readouterr()
    assert "stopped by RobotHalted" in captured.err and "HeartbeatLost: node 4: no heartbeat" in captured.err
    assert "1 trial incomplete" in captured.out
