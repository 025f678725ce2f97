"""`vservo emulate-cia402` in its own process driven over udp_multicast on loopback; the bus budget."""
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading

import can
import numpy as np
import pytest

from hal.cia402 import open_cia402
from vservo.bench import bus_budget
from vservo.cli import main

_ports = itertools.count()


def _multicast():
    """A group and port of this test process alone (groups on one port would hear each other)."""
    k = next(_ports)
    port = 40000 + (os.getpid() * 16 + k) % 20000
    return f"239.74.{os.getpid() % 250}.{10 + k}", port


class EmulatorProcess:
    def __init__(self, *args):
        self.proc = subprocess.Popen([sys.executable, "-m", "vservo", "emulate-cia402", *args, "--json"],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.stderr_lines: list[str] = []
        self.ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.stderr_lines.append(line)
            if line.startswith("emulate-cia402: nodes"):
                self.ready.set()

    def stop(self, sig) -> tuple[int, str, str]:
        self.proc.send_signal(sig)
        out = self.proc.stdout.read()
        rc = self.proc.wait(timeout=20)
        self._reader.join(timeout=5)
        return rc, out, "".join(self.stderr_lines)

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_driver_and_emulator_in_two_processes_over_udp_multicast(sig):
    group, port = _multicast()
    emu = EmulatorProcess("--interface", "udp_multicast", "--channel", group, "--bus-option", f"port={port}",
                          "--nodes", "4,2,3")
    try:
        assert emu.ready.wait(30), "".join(emu.stderr_lines)
        robot = open_cia402("udp_multicast", group, node_ids=[4, 2, 3], bus_options={"port": port})
        try:
            assert robot.describe()["bus"] == {"interface": "udp_multicast", "channel": group, "port": port}
            assert [n["node"] for n in robot.describe()["nodes"]] == [4, 2, 3]
            target = np.array([0.05, -0.04, 0.03])
            robot.point_move(target, speed=1.0)
            np.testing.assert_allclose(robot.joint_positions(), target, atol=1e-6)
            q = target.copy()
            for _ in range(3):
                q = q + 0.01
                robot.move_to(q, 0.1)
                robot.wait()
            np.testing.assert_allclose(robot.joint_positions(), q, atol=1e-6)
            robot.halt()
            assert all("QUICK_STOP_ACTIVE" in s.flags for s in robot.state())
        finally:
            robot.close()
        rc, out, err = emu.stop(sig)
    finally:
        emu.kill()
    assert rc == 0, err
    assert "Traceback" not in err
    result = json.loads(out)
    assert result["nodes"] == [4, 2, 3] and result["syncs"] > 5
    assert set(result["states"].values()) == {"READY_TO_SWITCH_ON"}      # closed safe, not faulted
    assert "quick stop received" in err


def test_emulate_cia402_for_a_duration(capsys):
    assert main(["emulate-cia402", "--interface", "virtual", "--channel", "cli-duration", "--nodes", "2,3",
                 "--duration", "0", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["nodes"] == [2, 3] and result["states"] == {"2": "SWITCH_ON_DISABLED", "3": "SWITCH_ON_DISABLED"}


def test_emulate_cia402_refuses_bad_nodes(capsys):
    with pytest.raises(SystemExit) as exit_info:  # argparse: the subcommand's usage and the reason
        main(["emulate-cia402", "--interface", "virtual", "--channel", "cli-bad", "--nodes", "2,0"])
    assert exit_info.value.code == 2 and "ids must be distinct, in 1..127" in capsys.readouterr().err


def test_bus_budget_counts_frames_and_bits_per_period():
    result = bus_budget.budget(periods=3)
    cia402, powercube = result["cia402"]["cycle"], result["powercube"]["cycle"]
    assert cia402["frames_per_period"] == {"RPDO": 7.0, "SYNC": 1.0, "TPDO": 7.0}
    # SYNC: 0 data bytes, 47 bits; RPDO1 and TPDO1: 7 bytes, 47 + 56 bits (stuffing ≤ 8 and ≤ 22 more)
    assert cia402["bits"] == 47 + 14 * 103 and cia402["bits_worst_stuffing"] == 55 + 14 * 125
    assert powercube["frames_per_period"] == {"answer": 7.0, "request": 7.0}
    assert powercube["bits"] == 14 * 111                           # 8-byte frames both ways
    assert math.isclose(cia402["load_pct"], 100 * cia402["bits"] / 1e6 / 0.1)
    heartbeats = result["cia402"]["with_heartbeats"]["frames_per_period"]["heartbeat"]
    assert 6 <= heartbeats <= 10                                  # 7 drives + the master, every 0.1 s


def test_servo_a_chain_in_another_process_and_leave_it_safe(capsys):
    """`servo --backend cia402` against `emulate-cia402` over udp_multicast: a short trial, then every drive in
    READY TO SWITCH ON (not faulted: no EMCY 0x8130 once the master is gone), the heartbeat consumers restored."""
    group, port = _multicast()
    bus = ["--interface", "udp_multicast", "--channel", group, "--bus-option", f"port={port}"]
    emu = EmulatorProcess(*bus)
    try:
        assert emu.ready.wait(60), "".join(emu.stderr_lines)
        status = main(["servo", "--backend", "cia402", *bus, "--yes", "--trials", "1", "--seed", "3",
                       "--max-iter", "5", "--heartbeat-timeout", "0.5", "--json"])
        run = json.loads(capsys.readouterr().out)
        with can.Bus(interface="udp_multicast", channel=group, port=port) as listener:
            beats = 0
            while beats < 4 * 0.5 / 0.1:                  # node 2's heartbeats span 4 consumer times
                msg = listener.recv(5.0)
                assert msg is not None, "the drives stopped producing heartbeats"
                beats += msg.arbitration_id == 0x702
        rc, out, err = emu.stop(signal.SIGTERM)
    finally:
        emu.kill()
    assert status in (0, 1) and "fault" not in json.dumps(run).lower()
    assert rc == 0 and "0x8130" not in err and "Traceback" not in err, err
    assert set(json.loads(out)["states"].values()) == {"READY_TO_SWITCH_ON"}
