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
import math
import stat
from pathlib import Path

import canopen

from hal.cia402.units import counts_per_radian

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


#: Largest EDS file read (bytes): a real one is tens of kB; a bigger file is refused unread.
MAX_EDS_BYTES = 4 * 1024 * 1024

#: Optional objects (CiA 301, CiA 402-2) a minimal drive lacks: the heartbeat consumer, the quick stop
#: option, home offset and homing, software position limits, max profile velocity, profile and
#: max deceleration, max acceleration, target velocity (profile velocity mode).
OPTIONAL_OBJECTS = (CONSUMER_HEARTBEAT, QUICK_STOP_OPTION, HOME_OFFSET, 0x6098, HOMING_SPEEDS,
                    HOMING_ACCELERATION, SOFTWARE_POSITION_LIMIT, MAX_PROFILE_VELOCITY, PROFILE_DECELERATION,
                    MAX_ACCELERATION, MAX_DECELERATION, TARGET_VELOCITY)
#: 0x6502 of a minimal drive: profile position and cyclic synchronous position only.
MINIMAL_MODES = 1 << MODE_BITS[PP] | 1 << MODE_BITS[CSP]


def _check_eds_file(path: Path) -> None:
    """ValueError saying what is wrong unless `path` is a readable, non-empty regular file of at most
    `MAX_EDS_BYTES` with a [DeviceInfo] section (CiA 306: every EDS has one)."""
    where = f"EDS file {str(path)!r}"
    try:
        info = path.stat()
    except FileNotFoundError:
        raise ValueError(f"{where} does not exist") from None
    except OSError as exc:
        raise ValueError(f"{where}: {exc.strerror or exc}") from None
    if stat.S_ISDIR(info.st_mode):
        raise ValueError(f"{where} is a folder, not an EDS file")
    if not stat.S_ISREG(info.st_mode):
        kind = ("a character device" if stat.S_ISCHR(info.st_mode) else "a block device" if stat.S_ISBLK(info.st_mode)
                else "a pipe" if stat.S_ISFIFO(info.st_mode) else "a socket" if stat.S_ISSOCK(info.st_mode)
                else "not a regular file")
        raise ValueError(f"{where} is {kind}, not an EDS file")
    if info.st_size == 0:
        raise ValueError(f"{where} is empty, not an EDS file")
    if info.st_size > MAX_EDS_BYTES:
        raise ValueError(f"{where} has {info.st_size} bytes, more than an EDS file ({MAX_EDS_BYTES} at most)")
    try:
        text = path.read_bytes().decode("latin-1")
    except OSError as exc:
        raise ValueError(f"{where}: {exc.strerror or exc}") from None
    if not any(line.strip().lower() == "[deviceinfo]" for line in text.splitlines()):
        raise ValueError(f"{where} is not an EDS file: no [DeviceInfo] section")


def load_od(eds: str | Path | None, node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of node `node_id` from `eds` (the built-in EDS when None); ValueError
    saying what is wrong for a missing, special, empty, oversized or malformed file."""
    path = Path(EDS_FILE if eds is None else eds)
    _check_eds_file(path)
    try:
        return canopen.import_od(str(path), node_id)
    except Exception as exc:  # configparser, KeyError, ValueError: a malformed file
        raise ValueError(f"EDS file {str(path)!r}: {type(exc).__name__}: {exc}") from None


def minimal_od(od: canopen.ObjectDictionary) -> canopen.ObjectDictionary:
    """`od` without the `OPTIONAL_OBJECTS` and with supported drive modes `MINIMAL_MODES`: a standard
    drive with only the mandatory objects plus profile position and CSP (changed in place, returned)."""
    for index in OPTIONAL_OBJECTS:
        if index in od:
            del od[index]
    od[SUPPORTED_DRIVE_MODES].default = MINIMAL_MODES
    return od


def with_limits(od: canopen.ObjectDictionary, lower: float, upper: float, max_velocity: float,
                max_acceleration: float | None = None) -> canopen.ObjectDictionary:
    """`od` whose defaults are one joint's limits (rad, rad/s, rad/s²; None: the EDS's own acceleration),
    in increments by its factor group: the software position limits 0x607D rounded inwards, the max
    profile velocity 0x607F and max acceleration 0x60C5 rounded down, where the dictionary has them
    (changed in place, returned)."""
    group = [od[POSITION_ENCODER_RESOLUTION][1], od[POSITION_ENCODER_RESOLUTION][2], od[GEAR_RATIO][1],
             od[GEAR_RATIO][2]]
    cpr = counts_per_radian(*(int(v.default) for v in group))
    if SOFTWARE_POSITION_LIMIT in od:
        od[SOFTWARE_POSITION_LIMIT][1].default = math.ceil(lower * cpr)
        od[SOFTWARE_POSITION_LIMIT][2].default = math.floor(upper * cpr)
    for index, value in ((MAX_PROFILE_VELOCITY, max_velocity), (MAX_ACCELERATION, max_acceleration)):
        if index in od and value is not None:
            od[index].default = math.floor(value * cpr)
    return od
