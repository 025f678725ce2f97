"""Request/answer exchanges with PowerCube modules over one python-can bus, and what else the bus carries.

Exchange: every request is sent first, then the answers are collected, each matched to its
request by the key (module, command, parameter) — no per-module round trip.  Requests
still unanswered `timeout` s after the last send are sent again, at most `retries` times;
then `CommunicationTimeout` names what is missing.  Before anything is sent the frames
already queued are read (`drain`), so a leftover answer is never taken for a new one.

Pairing (the protocol has no sequence numbers; a module answers in the order it is asked):
- every request sent is remembered per module, in send order, until answered or `memory` s
  old; an answer is attributed to the oldest remembered request of its module with its key,
  and the requests of that module remembered before it (other keys) are then known lost;
- an exchange takes only answers attributed to its own requests: an answer to an earlier
  request (a late one, or the second answer after a retry) is dropped;
- when a module still has a remembered request with a key about to be sent again, which
  answer is whose would be ambiguous, so the exchange first sends that module a sync
  request (GetExtended of a read-only parameter it does not use): in module order its
  answer settles every earlier request before the new ones are answered;
- an answer that matches no remembered request (a duplicate, or one nobody here asked for)
  means the pairing is lost: `ProtocolError`.

Other frames: error frames, remote (RTR) frames, extended identifiers and frames of other
devices are skipped.  A request frame (put 0x0E0+id, get 0x0C0+id) to one of `modules`, or a
broadcast (0x100), that this link did not send comes from another master: `BusConflict`
naming the module (the answer its request will get is then expected, and dropped).  Some
interfaces hand a sender its own frames back (udp_multicast does; socketcan with
receive_own_messages).  A request's echo comes before its answer, so the first answer tells
(`echoes`): on a bus that echoes, a frame equal to one of the last `echo_frames` (1024) frames sent
and not yet echoed is taken for that echo — matched by content in a window counted in frames, not in
seconds, so an echo read late (a loaded host, a loop that paused) is still known as ours; another
master's frame identical to one of ours still in flight goes unnoticed, its first different one
does not.  On a bus that does not echo, every such frame is another master's.

Bus failures: `bus.send` / `bus.recv` raising (can.CanError, OSError: bus-off, a full
transmit buffer, the interface gone) become `BusError` naming the frame or the operation.

Threads: a link is not thread-safe; its owner serialises every call (`PowerCubeChain`'s lock).

Log: with `log` (a python-can writer, e.g. `can.Logger(path)`) every frame sent and received
is recorded on one channel, sent ones with is_rx=False; the file is flushed after every
exchange and every single send, so it stays readable with `can.LogReader` after an abrupt stop.
"""
from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import time

import can

from hal.errors import BusError, CommunicationTimeout, ProtocolError
from hal.powercube.protocol import (
    ACK_BASE,
    ALL_ID,
    GET_BASE,
    MAX_MODULE,
    PUT_BASE,
    Answer,
    Cmd,
    Frame,
    Param,
    Request,
    decode_answer,
    decode_request,
    describe_frame,
    get_extended,
    key_name,
)

logger = logging.getLogger(__name__)

#: Read-only parameters a sync request asks for (the first one the exchange does not use).
SYNC_PARAMS = (Param.DEF_ADDRESS, Param.DEF_CUBE_SERIAL, Param.DEF_PULSES_PER_TURN, Param.DEF_CONFIG)


class BusConflict(ProtocolError):
    """Another master sends requests to this chain's modules; `module` is the one addressed (None: a broadcast)."""

    def __init__(self, module: int | None, message: str):
        self.module = module
        super().__init__(message)


class _Asked:
    """A request sent and not yet answered: its key, its exchange, when it was sent, its frame and send number."""

    __slots__ = ("key", "xid", "t", "ident", "seq")

    def __init__(self, key: tuple, xid: int, t: float, ident: tuple | None = None, seq: int = -1):
        self.key, self.xid, self.t, self.ident, self.seq = key, xid, t, ident, seq


class CanLink:
    """Sends frames on `bus` and runs paired request/answer exchanges (module doc).

    `modules`: the ids whose put/get frames only this link may send (set by the chain)."""

    def __init__(self, bus: can.BusABC, log: can.Listener | None = None, *, echo_frames: int = 1024,
                 memory: float = 5.0):
        self.bus = bus
        self.log = log
        self.modules: frozenset[int] = frozenset()
        self.echo_frames, self.memory = int(echo_frames), float(memory)
        self._asked: dict[int, collections.deque[_Asked]] = {}
        self._echoes: dict[tuple[int, bytes], collections.deque[int]] = {}
        self._sent: collections.deque[tuple[int, tuple[int, bytes]]] = collections.deque()
        #: Whether the bus hands this link its own frames back: None until the first answer tells.
        self.echoes: bool | None = None
        self._seq = itertools.count()
        self._xids = itertools.count(1)

    # ------------------------------------------------------------ sending
    def send(self, frame: Frame) -> None:
        """Send one frame that no answer is awaited for (a broadcast)."""
        self._send(frame)
        self.flush_log()

    def _send(self, frame: Frame, key: tuple | None = None, xid: int = 0) -> None:
        msg = can.Message(arbitration_id=frame.id, data=frame.data, is_extended_id=False)
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise BusError(f"sending {describe_frame(frame.id, frame.data)} failed: "
                           f"{type(exc).__name__}: {exc}") from exc
        seq = next(self._seq)
        ident = frame  # (id, data): a Frame is the tuple an echo is compared with
        if self.echoes is not False:
            sent = self._sent
            sent.append((seq, ident))
            self._echoes.setdefault(ident, collections.deque()).append(seq)
            while len(sent) > self.echo_frames:
                self._forget_sent(*sent.popleft())
        if key is not None:
            queue = self._asked.get(key[0])
            if queue is None:
                queue = self._asked[key[0]] = collections.deque()
            queue.append(_Asked(key, xid, time.monotonic(), ident, seq))
        if self.log is not None:
            msg.timestamp, msg.is_rx = time.time(), False
            self.log.on_message_received(msg)

    # ------------------------------------------------------------ receiving
    def _recv(self, timeout: float) -> can.Message | None:
        try:
            msg = self.bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise BusError(f"receiving from the bus failed: {type(exc).__name__}: {exc}") from exc
        if msg is not None and self.log is not None:
            msg.channel = None  # sent frames carry none: one channel for both in the log
            self.log.on_message_received(msg)
        return msg

    def _take(self, msg: can.Message, lenient: bool = False) -> tuple[Answer, _Asked | None] | None:
        """One received frame: (answer, the request it answers) for an answer of a module asked or
        of `modules`; None for a frame to skip.  Raises BusConflict / ProtocolError (module doc)."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return None
        fid = msg.arbitration_id
        if ACK_BASE < fid <= ACK_BASE + MAX_MODULE:
            module = fid - ACK_BASE
            queue = self._asked.get(module)
            if not queue and module not in self.modules:
                return None  # another device's answer
            answer = decode_answer(fid, msg.data)
            return answer, self._attribute(answer, queue, lenient)
        if (fid == ALL_ID or GET_BASE < fid <= GET_BASE + MAX_MODULE or PUT_BASE < fid <= PUT_BASE + MAX_MODULE) and (
                not self._own_echo(msg)):
            module = None if fid == ALL_ID else fid - (PUT_BASE if fid > PUT_BASE else GET_BASE)
            if self.modules and (module is None or module in self.modules):
                self._conflict(msg, module)
        return None

    def _attribute(self, answer: Answer, queue, lenient: bool) -> _Asked | None:
        key = answer[:3]  # (module, command, param): `answer.key`, without the property call
        if queue and queue[0].key == key and self.echoes is not None:  # the usual case: the oldest asked
            return queue.popleft()
        for i, asked in enumerate(queue or ()):
            if asked.key == key:
                for _ in range(i + 1):  # the ones before it were asked earlier and will not be answered
                    queue.popleft()
                if self.echoes is None and asked.ident is not None:
                    self._learn_echoes(asked)
                return asked
        problem = (f"{key_name(key)}: an answer no request of this driver waits for (a duplicate, or one to "
                   f"another master); the request/answer pairing is lost")
        if lenient:
            logger.warning("dropped: %s", problem)
            return None
        raise ProtocolError(problem)

    def _own_echo(self, msg: can.Message) -> bool:
        """Whether `msg` is the echo of a frame this link sent (consumed: one echo per frame)."""
        ident = (msg.arbitration_id, bytes(msg.data))
        seqs = self._echoes.get(ident)
        if not seqs:
            return False
        seqs.popleft()
        if not seqs:
            del self._echoes[ident]
        self.echoes = True
        return True

    def _conflict(self, msg: can.Message, module: int | None) -> None:
        ident = (msg.arbitration_id, bytes(msg.data))
        with contextlib.suppress(ProtocolError):
            req = decode_request(*ident)
            if isinstance(req, Request):  # its answer will come: remembered, so that it is dropped as not ours
                self._asked.setdefault(module, collections.deque()).append(_Asked(req.key, 0, time.monotonic()))
        raise BusConflict(module, f"another master on the bus: {describe_frame(*ident)} to "
                                  f"{'every module' if module is None else f'module {module}'} was not sent by "
                                  "this driver (a chain takes commands from one master only)")

    def _learn_echoes(self, asked: _Asked) -> None:
        """A request's echo comes before its answer (the module answers what was on the bus): an answer
        whose request was not echoed shows that this bus hands back nothing, and echo matching stops."""
        if asked.seq in self._echoes.get(asked.ident, ()):
            self.echoes = False
            self._echoes.clear()
            self._sent.clear()

    def _forget_sent(self, seq: int, ident: tuple[int, bytes]) -> None:
        """A frame leaves the echo window: its echo, if still to come, would now be another master's."""
        seqs = self._echoes.get(ident)
        if seqs and seqs[0] == seq:
            seqs.popleft()
            if not seqs:
                del self._echoes[ident]

    def _expire(self, now: float) -> None:
        """Forget requests remembered longer than `memory` s (a module's queue stays, empty: one per id)."""
        horizon = now - self.memory
        for queue in self._asked.values():
            while queue and queue[0].t < horizon:
                queue.popleft()

    def drain(self, lenient: bool = False) -> None:
        """Read every frame already queued: echoes and late answers are dropped, another master raises
        `BusConflict`, an unpairable answer `ProtocolError` (with `lenient`, logged and dropped)."""
        self._expire(time.monotonic())
        received = False
        try:
            while (msg := self._recv(0)) is not None:
                received = True
                self._take(msg, lenient)
        finally:
            if received:
                self.flush_log()

    # ------------------------------------------------------------ exchanges
    def _syncs(self, requests: dict[tuple, Frame]) -> dict[tuple, Frame]:
        """The sync requests to send before `requests` (module doc: pairing), usually none."""
        syncs, remembered = {}, self._asked
        for module in {key[0] for key in requests if remembered.get(key[0])}:
            asked = {a.key for a in remembered[module]}
            if asked.isdisjoint(requests):
                continue
            used = asked | requests.keys()
            key = next((k for k in ((module, Cmd.GET_EXTENDED, p) for p in SYNC_PARAMS) if k not in used), None)
            if key is not None:
                syncs[key] = get_extended(module, key[2])
        return syncs

    def exchange(self, requests: dict[tuple, Frame], timeout: float, retries: int,
                 required: bool = True) -> dict[tuple, Answer]:
        """Send `requests` ({answer key: frame}) and return {key: answer}.

        With `required=False` missing answers are not an error (used by discovery)."""
        self.drain()
        xid = next(self._xids)
        syncs = self._syncs(requests)
        pending = {**syncs, **requests} if syncs else dict(requests)
        answers: dict[tuple, Answer] = {}
        clock, recv, take, send = time.monotonic, self._recv, self._take, self._send
        try:
            for _ in range(retries + 1):
                for key, frame in pending.items():
                    send(frame, key, xid)
                deadline = clock() + timeout
                while pending:
                    remaining = deadline - clock()
                    msg = recv(remaining) if remaining > 0 else None
                    if msg is None:
                        break
                    got = take(msg)
                    if got is not None:
                        asked = got[1]
                        if asked is not None and asked.xid == xid:
                            key = asked.key  # the answer's own key (attributed by it)
                            if key in pending:
                                answers[key] = got[0]
                                del pending[key]
                if not pending:
                    break
        finally:
            if self.log is not None:
                self.flush_log()
        for key in syncs:
            if key[2] == Param.DEF_ADDRESS and key in answers and answers[key].value != key[0]:
                raise ProtocolError(f"module {key[0]} reports bus address {answers[key].value}")
        if pending and required:
            missing = ", ".join(key_name(k) for k in sorted(pending, key=lambda k: (k[0], k[1], k[2] or 0)))
            raise CommunicationTimeout(f"no answer after {retries + 1} attempt(s) of {timeout * 1e3:.0f} ms: {missing}")
        return {k: a for k, a in answers.items() if k not in syncs} if syncs else answers

    # ------------------------------------------------------------ log
    def flush_log(self) -> None:
        """Write what the log holds to its file (BLF: close the open container first)."""
        log = self.log
        if log is None:
            return
        close_container = getattr(log, "_flush", None)  # can.BLFWriter's own container flush (as its stop() does)
        if close_container is not None:
            close_container()
        file = getattr(log, "file", None)
        if file is not None and not file.closed:
            file.flush()

    def close(self) -> None:
        """Stop the log (its file complete); the bus is the owner's to shut down."""
        if self.log is not None:
            self.log.stop()
            self.log = None
