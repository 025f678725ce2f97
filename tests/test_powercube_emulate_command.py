"""`vservo emulate-powercube` and the emulator: a received halt is logged naming the modules, each module's
final state is printed on exit, and SIGTERM ends the process (status 0) even right after SIGSTOP/SIGCONT."""
import json
import logging
import os
import random
import select
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from fakes import until
from test_powercube_process import free_udp_port

from hal.powercube import EmulatedChain
from hal.powercube import protocol as P
from hal.powercube.emulated_module import f32
from hal.powercube.protocol import AllCmd, Param
from vservo.cli import main

ROOT = Path(__file__).resolve().parent.parent


def send(bus, frame):
    bus.send(can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False))


def test_the_emulator_logs_a_received_halt_naming_the_modules(caplog):
    channel = f"emu-halt-{uuid.uuid4().hex}"
    with EmulatedChain({"interface": "virtual", "channel": channel}, [2, 3, 4]) as emu:
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            with caplog.at_level(logging.WARNING, logger="hal.powercube.emulator"):
                send(bus, P.halt(3))
                send(bus, P.broadcast(AllCmd.HALT_ALL))
                until(lambda: len(caplog.records) == 2, "both halts logged")
        finally:
            bus.shutdown()
        assert emu.halts == {3: 1}
        assert [r.getMessage() for r in caplog.records] == ["emulator: module 3: Halt received, halted",
                                                            "emulator: HaltAll received: modules 2, 3, 4 halted"]
        assert emu.final_states() == [{"module": m, "position_deg": 0.0, "flags": ["HOME_OK", "HALTED"]}
                                      for m in (2, 3, 4)]


def test_the_command_prints_each_modules_final_state(capsys):
    channel = f"emu-final-{uuid.uuid4().hex}"
    argv = ["emulate-powercube", "--interface", "virtual", "--channel", channel, "--modules", "1-3", "--duration", "0"]
    assert main(argv) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("final state:") and out[1:] == [f"  module {m}: 0.000° HOME_OK" for m in (1, 2, 3)]
    assert main([*argv, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["final"] == [{"module": m, "position_deg": 0.0, "flags": ["HOME_OK"]} for m in (1, 2, 3)]


def read_line(stream, what: str, limit: float = 60.0) -> str:
    """The next line of a child's pipe, failing the test naming `what` if none comes within `limit` s."""
    ready, _, _ = select.select([stream], [], [], limit)
    assert ready, f"no {what} from the emulator process"
    return stream.readline()


def process_state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


@pytest.mark.parametrize("run", range(3))   # the lost signal showed in one run of two or three
def test_sigterm_ends_the_emulator_after_sigstop_and_sigcont(run):
    group, port = f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}", free_udp_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    proc = subprocess.Popen([sys.executable, "-m", "vservo", "emulate-powercube", "--interface", "udp_multicast",
                             "--channel", group, "--bus-option", f"port={port}", "--bus-option", "hop_limit=0",
                             "--modules", "1-7"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT, env=env)
    try:
        assert "serving modules 1,2,3,4,5,6,7" in read_line(proc.stderr, "ready line")
        with can.Bus(interface="udp_multicast", channel=group, port=port, hop_limit=0) as bus:
            send(bus, P.broadcast(AllCmd.HALT_ALL))
        assert read_line(proc.stderr, "halt warning").strip() == (
            "vservo: emulator: HaltAll received: modules 1, 2, 3, 4, 5, 6, 7 halted")
        proc.send_signal(signal.SIGSTOP)
        until(lambda: process_state(proc.pid) == "T", "the stop", limit=60.0, poll=0.01)
        proc.send_signal(signal.SIGCONT)
        until(lambda: process_state(proc.pid) != "T", "the continue", limit=60.0, poll=0.01)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert "(stopped by SIGTERM)" in lines[0]
    assert lines[1:] == [f"  module {m}: 0.000° HOME_OK, HALTED" for m in range(1, 8)]


def test_the_command_serves_one_module_per_joint_of_the_robot_with_its_limits(capsys):
    """`--robot xarm6`: modules 1-6 at the xArm's home, its limits in the modules; 7 modules are refused."""
    from rigmodel import load_arm
    xarm = load_arm("xarm6")
    channel = f"emu-arm-{uuid.uuid4().hex}"
    argv = ["emulate-powercube", "-i", "virtual", "-c", channel, "--robot", "xarm6", "--duration", "0", "--json"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["modules"] == [1, 2, 3, 4, 5, 6]
    assert [f["position_deg"] for f in result["final"]] == [round(float(v), 3) for v in np.degrees(xarm.home)]
    with EmulatedChain({"interface": "virtual", "channel": channel}, arm=xarm) as emu:
        assert [m.params[Param.MAX_POS] for m in emu.modules.values()] == [f32(v) for v in xarm.limits.upper]
    assert main([*argv, "--modules", "1-7"]) == 2
    assert "emulator: 7 modules, the arm model 'xarm6' has 6 joints" in capsys.readouterr().err
