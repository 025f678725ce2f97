"""Request/answer exchange with PowerCube modules over one python-can bus.

One exchange sends every request first, then collects answers, matching each answer
to its request by the key (module, command, parameter) — no per-module round trip.
Requests still unanswered `timeout` seconds after the last send are sent again, at most
`retries` times; then `CommunicationTimeout` names what is missing.  So an exchange
takes at most (retries + 1)·timeout plus the send time.

Frames that are not answers of the modules asked (other identifiers, other devices,
extended or error frames) are skipped; an answer identifier of a module asked whose
data does not decode raises `ProtocolError`.  Answers matching no pending request
(late or duplicate) are dropped.  With a `log` listener (e.g. `can.Logger(path)`)
every frame sent and received is recorded, sent ones with is_rx=False.
"""
from __future__ import annotations

import threading
import time

import can

from hal.errors import CommunicationTimeout
from hal.powercube.protocol import ACK_BASE, Answer, Frame, decode_answer


class CanLink:
    """Sends frames on `bus` and runs matched request/answer exchanges."""

    def __init__(self, bus: can.BusABC, log: can.Listener | None = None):
        self.bus = bus
        self.log = log
        self._send_lock = threading.Lock()

    def send(self, frame: Frame) -> None:
        msg = can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False)
        if self.log is None:
            self.bus.send(msg)
            return
        with self._send_lock:
            msg.timestamp, msg.is_rx = time.time(), False
            self.bus.send(msg)
            self.log.on_message_received(msg)

    def exchange(self, requests: dict[tuple, Frame], timeout: float, retries: int,
                 required: bool = True) -> dict[tuple, Answer]:
        """Send `requests` ({answer key: frame}) and return {key: answer}.

        With `required=False` missing answers are not an error (used by discovery).
        """
        pending = dict(requests)
        modules = {key[0] for key in pending}
        answers: dict[tuple, Answer] = {}
        recv, clock, log = self.bus.recv, time.monotonic, self.log
        for _ in range(retries + 1):
            for frame in pending.values():
                self.send(frame)
            deadline = clock() + timeout
            while pending:
                remaining = deadline - clock()
                msg = recv(remaining) if remaining > 0 else None
                if msg is None:
                    break
                if log is not None:
                    with self._send_lock:
                        log.on_message_received(msg)
                if (msg.arbitration_id - ACK_BASE) not in modules or msg.is_extended_id or msg.is_error_frame:
                    continue
                answer = decode_answer(msg.arbitration_id, msg.data)
                key = (answer.module, answer.command, answer.param)
                if key in pending:
                    del pending[key]
                    answers[key] = answer
            if not pending:
                return answers
        if required:
            missing = ", ".join(f"module {k[0]} command 0x{k[1]:02X}" + ("" if k[2] is None else f"/0x{k[2]:02X}")
                                for k in sorted(pending, key=lambda k: (k[0], k[1], k[2] or 0)))
            raise CommunicationTimeout(f"no answer after {retries + 1} attempt(s) of {timeout * 1e3:.0f} ms: {missing}")
        return answers
