"""Object dictionary of a CiA 402 drive: the indices the backend uses and the built-in EDS.

Communication objects (CiA 301) and drive-profile objects (CiA 402-2) by index; the
driver and the emulator address every object by number, never by name, so any EDS that
describes these objects with the standard types serves.  `EDS_FILE` (data/cia402/) is the
built-in object dictionary of both sides: position modes PP (1), PV (3), homing (6) and
CSP (8); positions in encoder increments, velocities in increments/s, accelerations in
increments/s² (the factor group 0x608F/0x6091 gives increments per joint revolution).
"""
from __future__ import annotations

import importlib.metadata
from pathlib import Path

import canopen

_EDS_NAME = "cia402_drive.eds"


def _builtin_eds() -> Path:
    """data/cia402/ of the source tree (or an editable install), else of the installed distribution
    (where data/ is the package `vservo.data`; found without importing `vservo`)."""
    here = Path(__file__).resolve().parents[2] / "data" / "cia402" / _EDS_NAME
    if here.is_file():
        return here
    return Path(str(importlib.metadata.distribution("vservo").locate_file(f"vservo/data/cia402/{_EDS_NAME}")))


#: The built-in EDS (shipped in data/cia402/).
EDS_FILE = _builtin_eds()

# CiA 301 communication objects
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
RPDO_COMM, RPDO_MAP = 0x1400, 0x1600
TPDO_COMM, TPDO_MAP = 0x1800, 0x1A00
#: COB-ID bit 31: the PDO is not valid (disabled).
PDO_INVALID = 1 << 31

# CiA 402 drive-profile objects
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_DEMAND = 0x6062
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
FOLLOWING_ERROR_TIMEOUT = 0x6066
POSITION_WINDOW = 0x6067
VELOCITY_ACTUAL = 0x606C
TARGET_POSITION = 0x607A
HOME_OFFSET = 0x607C
SOFTWARE_POSITION_LIMIT = 0x607D      # sub 1 min, sub 2 max
MAX_PROFILE_VELOCITY = 0x607F
PROFILE_VELOCITY = 0x6081
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
POSITION_ENCODER_RESOLUTION = 0x608F  # sub 1 encoder increments, sub 2 motor revolutions
GEAR_RATIO = 0x6091                   # sub 1 motor revolutions, sub 2 shaft revolutions
HOMING_SPEEDS = 0x6099                # sub 1 search for switch
HOMING_ACCELERATION = 0x609A
INTERPOLATION_PERIOD = 0x60C2         # sub 1 value, sub 2 index: period = value · 10^index s
MAX_ACCELERATION = 0x60C5
MAX_DECELERATION = 0x60C6
FOLLOWING_ERROR_ACTUAL = 0x60F4
TARGET_VELOCITY = 0x60FF
SUPPORTED_DRIVE_MODES = 0x6502

#: Modes of operation (0x6060 values): profile position, profile velocity, homing, cyclic synchronous position.
PP, PV, HM, CSP = 1, 3, 6, 8
#: 0x6502 bit of each mode of operation (CiA 402-2): mode m ↦ bit m − 1.
MODE_BITS = {1: 0, 2: 1, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}

#: Device type 0x1000: the low 16 bits name the device profile, 402 for drives.
DRIVE_PROFILE = 402


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    """A PDO mapping entry (CiA 301): index << 16 | subindex << 8 | length in bits."""
    return index << 16 | subindex << 8 | bits


def load_od(eds: str | Path | None, node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of node `node_id` from `eds` (the built-in EDS when None)."""
    path = Path(EDS_FILE if eds is None else eds)
    if not path.is_file():
        raise ValueError(f"EDS file {str(path)!r} does not exist")
    try:
        return canopen.import_od(str(path), node_id)
    except Exception as exc:  # configparser, KeyError, ValueError: a malformed file
        raise ValueError(f"EDS file {str(path)!r}: {type(exc).__name__}: {exc}") from None
