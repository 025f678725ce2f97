"""Typed errors of the CiA 402 backend; each names the node and decodes its codes."""
from __future__ import annotations

from canopen.sdo.exceptions import SdoAbortedError

from hal.cia402.codes import describe_code, register_names
from hal.errors import BusError, CommunicationTimeout, ModuleError


class NodeError(ModuleError):
    """A `ModuleError` whose message says "node N" (CANopen's word) instead of "module N"."""

    def __init__(self, node: int, flags, text: str):
        super().__init__(node, flags, text)
        self.node = node
        self.args = (f"node {node}: {text} [{', '.join(self.flags) or 'no flags'}]",)


class DriveFault(NodeError):
    """A drive reports a fault: its statusword fault bit, or an EMCY message.

    `node` is the node id, `error_code` the drive's 0x603F (or None if not read),
    `emcy_code` / `emcy_register` the EMCY's error code and error register (or None)."""

    def __init__(self, node: int, flags=(), error_code: int | None = None, emcy_code: int | None = None,
                 emcy_register: int | None = None, message: str = ""):
        self.error_code = error_code
        self.emcy_code, self.emcy_register = emcy_code, emcy_register
        parts = [message or "drive fault"]
        if error_code is not None:
            parts.append(f"error code {describe_code(error_code)}")
        if emcy_code is not None:
            register = register_names(emcy_register or 0)
            parts.append(f"EMCY {describe_code(emcy_code)}" + (f" (error register: {', '.join(register)})"
                                                                if register else ""))
        super().__init__(node, flags, "; ".join(parts))


class SdoAbort(NodeError):
    """A node aborted an SDO transfer: `index`, `subindex`, `abort_code` (CiA 301 abort codes)."""

    def __init__(self, node: int, index: int, subindex: int, abort_code: int, action: str = "access"):
        self.index, self.subindex, self.abort_code = index, subindex, abort_code
        text = SdoAbortedError.CODES.get(abort_code, "unknown abort code")
        super().__init__(node, ("SDO_ABORT",),
                         f"SDO {action} of 0x{index:04X}:{subindex:02X} aborted with 0x{abort_code:08X} ({text})")


class HeartbeatLost(CommunicationTimeout):
    """No heartbeat from `node` within the consumer time `timeout` (s)."""

    def __init__(self, node: int, timeout: float, message: str = ""):
        self.node, self.timeout = node, timeout
        super().__init__(message or f"node {node}: no heartbeat within the consumer time {timeout * 1e3:.0f} ms")


class SecondMaster(BusError):
    """Another master drives our nodes: a frame only a master sends (an NMT command for our nodes, a
    SYNC, an RPDO of one of our nodes) that this master did not send.  `cob_id` names it."""

    def __init__(self, cob_id: int, what: str):
        self.cob_id = cob_id
        super().__init__(f"another master on the bus: {what} (COB-ID 0x{cob_id:03X}) that this master did not send")
