"""Error codes of EMCY messages and of 0x603F (CiA 301 Table 21, CiA 402-2 error codes).

A code is 16 bits: the high byte names a class (0x2xxx current, 0x3xxx voltage,
0x4xxx temperature, 0x81xx communication, 0x86xx positioning controller, …), the low
bytes refine it.  `describe_code` gives the most specific text known: the code itself,
else its xxx0, xx00 and x000 ancestors.  The error register 0x1001 (sent in every EMCY)
has one bit per error class.
"""
from __future__ import annotations

#: Common codes of CiA 301 (communication, generic classes) and CiA 402-2 (drives).
CODES: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2000: "current",
    0x2100: "current, device input side",
    0x2200: "current inside the device",
    0x2300: "current, device output side",
    0x2310: "continuous over-current",
    0x2320: "short circuit or earth leakage",
    0x3000: "voltage",
    0x3100: "mains voltage",
    0x3110: "mains over-voltage",
    0x3120: "mains under-voltage",
    0x3200: "voltage inside the device",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3300: "output voltage",
    0x4000: "temperature",
    0x4100: "ambient temperature",
    0x4200: "device temperature",
    0x4210: "excess temperature, device",
    0x4300: "drive temperature",
    0x4310: "excess temperature, drive",
    0x5000: "device hardware",
    0x6000: "device software",
    0x6100: "internal software",
    0x6200: "user software",
    0x6300: "data set",
    0x6320: "parameter error",
    0x7000: "additional modules",
    0x7100: "power",
    0x7120: "motor",
    0x7121: "motor blocked",
    0x7300: "sensor",
    0x7305: "incremental sensor 1 fault",
    0x8000: "monitoring",
    0x8100: "communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8400: "velocity speed controller",
    0x8500: "position controller",
    0x8600: "positioning controller",
    0x8611: "following error",
    0x8612: "reference limit",
    0x9000: "external error",
    0xF000: "additional functions",
    0xFF00: "device specific",
}

#: Error register 0x1001 bits (CiA 301).
REGISTER_BITS = ((0, "generic"), (1, "current"), (2, "voltage"), (3, "temperature"), (4, "communication"),
                 (5, "device profile"), (7, "manufacturer"))


def describe_code(code: int) -> str:
    """'0x8611 following error': the code in hex and the most specific known text."""
    for mask in (0xFFFF, 0xFFF0, 0xFF00, 0xF000):
        if (code & mask) in CODES:
            return f"0x{code:04X} {CODES[code & mask]}"
    return f"0x{code:04X} unknown error code"


def register_names(register: int) -> tuple[str, ...]:
    """Names of the set bits of an error register value."""
    return tuple(name for bit, name in REGISTER_BITS if register >> bit & 1)


def register_for(code: int) -> int:
    """The error register an emitter sets for `code`: generic, plus its class bit."""
    if code & 0xFF00 == 0:
        return 0
    cls = {0x2: 1, 0x3: 2, 0x4: 3}.get(code >> 12)
    if code & 0xFF00 == 0x8100:
        cls = 4
    elif code >> 12 == 0x8:
        cls = 5
    elif code >> 8 == 0xFF:
        cls = 7
    return 1 | (1 << cls if cls is not None else 0)
