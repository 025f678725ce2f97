"""`vservo emulate-cia402`: what is wrong with an --eds file, the description, the final state of each drive,
a received quick stop or halt logged, the minimal drive, the drives of another arm (--robot)."""
import json
import logging
import math

import numpy as np
import pytest
from test_cia402_driver import Rig

from hal.cia402 import EmulatedCia402Chain
from hal.cia402 import od as O
from vservo.cli import main


@pytest.mark.parametrize("name, text, message", [
    ("/dev/zero", None, "is a character device, not an EDS file"),
    (".", None, "is a folder, not an EDS file"),
    ("empty.eds", "", "is empty, not an EDS file"),
    ("text.eds", "hello\n", "is not an EDS file: no [DeviceInfo] section"),
    ("nope.eds", None, "does not exist"),
])
def test_a_bad_eds_says_what_is_wrong(capsys, tmp_path, name, text, message):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    assert main(["emulate-cia402", "--interface", "virtual", "--channel", "cli-eds", "--eds", str(path),
                 "--duration", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err


def test_help_has_a_description(capsys):
    with pytest.raises(SystemExit) as info:
        main(["emulate-cia402", "--help"])
    assert info.value.code == 0
    assert "Serve emulated CiA 402 servo drives" in capsys.readouterr().out


def test_final_state_of_each_drive_is_printed_on_exit(capsys):
    assert main(["emulate-cia402", "--interface", "virtual", "--channel", "cli-final", "--nodes", "2,3",
                 "--minimal", "--duration", "0", "--json"]) == 0
    out, err = capsys.readouterr()
    result = json.loads(out)
    assert result["states"] == {"2": "SWITCH_ON_DISABLED", "3": "SWITCH_ON_DISABLED"}
    assert result["positions_deg"] == {"2": 0.0, "3": 0.0}
    assert "node 2: SWITCH_ON_DISABLED, position 0.000°" in err and "node 3: SWITCH_ON_DISABLED" in err


def test_a_received_halt_and_quick_stop_are_logged_with_the_node(caplog):
    with Rig() as rig, caplog.at_level(logging.WARNING, logger="hal.cia402.emulated_drive"):
        rig.robot._sdo(1, O.CONTROLWORD, value=0x010F)        # enable operation + halt (bit 8), node 3
        assert "node 3: halt received (controlword 0x010F) in OPERATION_ENABLED" in caplog.text
        rig.robot.halt()
    assert [r.getMessage() for r in caplog.records if "quick stop received" in r.getMessage()][:3] == [
        f"node {n}: quick stop received (controlword 0x0002): braking" for n in (2, 3, 4)]


def test_the_drives_are_one_per_joint_of_the_robot_with_its_limits(capsys):
    """`--robot panda`: nodes 2-8 at the Panda's home, each with its joint's limits in 0x607D/0x607F/0x60C5;
    `--nodes 2-7` (6 of them) is refused."""
    from rigmodel import load_arm
    panda = load_arm("panda")
    argv = ["emulate-cia402", "-i", "virtual", "-c", "cli-arm", "--robot", "panda", "--duration", "0", "--json"]
    assert main(argv) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["nodes"] == [2, 3, 4, 5, 6, 7, 8]
    np.testing.assert_allclose(list(result["positions_deg"].values()), np.degrees(panda.home), atol=1e-3)
    with EmulatedCia402Chain({"interface": "virtual", "channel": "cli-arm"}, arm=panda) as emu:
        for j, drive in enumerate(emu.drives.values()):
            od, cpr = drive.node.sdo, drive.counts_per_radian
            lo, hi = od[O.SOFTWARE_POSITION_LIMIT][1].raw / cpr, od[O.SOFTWARE_POSITION_LIMIT][2].raw / cpr
            assert panda.limits.lower[j] <= lo < panda.limits.lower[j] + 1 / cpr
            assert panda.limits.upper[j] - 1 / cpr < hi <= panda.limits.upper[j]
            assert od[O.MAX_PROFILE_VELOCITY].raw == math.floor(panda.limits.max_velocity[j] * cpr)
            assert od[O.MAX_ACCELERATION].raw == math.floor(panda.limits.max_acceleration[j] * cpr)
    assert main([*argv, "--nodes", "2-7"]) == 2
    assert "emulator: 6 nodes, the arm model 'panda' has 7 joints" in capsys.readouterr().err
