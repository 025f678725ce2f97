"""`vservo emulate-cia402`: what is wrong with an --eds file, the description, the final state of each drive,
a received quick stop or halt logged, the minimal drive."""
import json
import logging

import pytest
from test_cia402_driver import Rig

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
