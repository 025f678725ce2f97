"""`vservo emulate-powercube` in its own process over udp_multicast (kept on this host: hop_limit 0, a
port of the test's own), driven from this process by a PowerCubeChain, then stopped by a signal."""
import json
import os
import random
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hal.errors import ModuleError
from hal.powercube import open_powercube
from hal.powercube.emulated_module import f32

ROOT = Path(__file__).resolve().parent.parent
IDS = list(range(2, 9))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("signum, configured", [(signal.SIGTERM, "by options"), (signal.SIGINT, "by python-can")])
def test_emulator_process_serves_the_chain_until_a_signal(signum, configured):
    group, port = f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}", free_udp_port()
    bus = {"port": port, "hop_limit": 0}
    argv = [sys.executable, "-m", "vservo", "emulate-powercube", "--modules", "2-8", "--unreferenced",
            "--watchdog-timeout", "5", "--json"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    if configured == "by options":
        argv += ["--interface", "udp_multicast", "--channel", group, "--bus-option", f"port={port}",
                 "--bus-option", "hop_limit=0"]
    else:                                                  # no --interface: python-can's CAN_* variables
        env.update(CAN_INTERFACE="udp_multicast", CAN_CHANNEL=group, CAN_CONFIG=json.dumps(bus))
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        ready = proc.stderr.readline()                     # the one line it logs, once it serves
        assert f"serving modules 2,3,4,5,6,7,8 on udp_multicast channel {group} (unreferenced" in ready, ready
        with pytest.raises(ModuleError, match="not homed") as info:
            open_powercube("udp_multicast", group, bus_options=bus, timeout=0.2)
        assert info.value.module == 2
        with open_powercube("udp_multicast", group, bus_options=bus, home=True, timeout=0.2) as chain:
            assert chain.module_ids == IDS and chain.watchdog          # discovered; watchdog on off `virtual`
            assert chain._link.echoes is True                          # udp_multicast hands our frames back
            d = chain.describe()
            assert (d["bus"]["interface"], d["bus"]["channel"]) == ("udp_multicast", group)
            assert all("HOME_OK" in j["flags"] for j in d["joints"])
            target = np.linspace(-0.05, 0.05, 7)
            chain.move_to(target, 0.2)
            chain.keep_alive()
            assert chain.wait() and chain.halted is None
            np.testing.assert_array_equal(chain.joint_positions(), [f32(v) for v in target])
    finally:
        proc.send_signal(signum)
        out, err = proc.communicate()
    assert proc.returncode == 0, err
    assert err.strip() == "" and "Traceback" not in out        # the ready line was the only one
    result = json.loads(out)
    assert result["stopped_by"] == signal.Signals(signum).name and result["modules"] == IDS
    assert result["malformed"] == 0 and result["internal_errors"] == 0 and result["answers"] > 100


def test_the_command_takes_python_can_configuration_in_process(capsys, monkeypatch):
    """No --interface/--channel: python-can's CAN_* variables say where to serve (here `virtual`, so the
    command runs in a thread of this process for --duration s)."""
    import threading

    import can

    from hal.powercube import PowerCubeChain
    from vservo import cli

    channel = f"emu-cli-{random.getrandbits(64):x}"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    host = can.Bus(interface="virtual", channel=channel)
    codes = []
    runner = threading.Thread(target=lambda: codes.append(cli.main(
        ["emulate-powercube", "--modules", "3,5", "--duration", "1.0", "--json"])))
    runner.start()
    try:
        found = []
        while not found and runner.is_alive():
            found = PowerCubeChain.discover(host, timeout=0.05)
    finally:
        runner.join()
        host.shutdown()
    assert found == [3, 5] and codes == [0]
    out = json.loads(capsys.readouterr().out)
    assert (out["interface"], out["channel"], out["modules"], out["stopped_by"]) == ("virtual", channel, [3, 5],
                                                                                     "duration")


@pytest.mark.parametrize("argv, message", [
    (["--interface", "virtual", "--channel", "x", "--modules", "3,40"], "--modules: PowerCube module ids are 1..31"),
    (["--interface", "virtual", "--channel", "x", "--watchdog-timeout", "-1"], "--watchdog-timeout -1"),
    (["--interface", "virtual", "--channel", "x", "--bus-option", "channel=y"], "--bus-option channel: use --channel"),
    ([], "no usable CAN interface"),
])
def test_the_command_refuses_bad_options_in_one_line(capsys, monkeypatch, tmp_path, argv, message):
    from vservo import cli

    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    assert cli.main(["emulate-powercube", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
