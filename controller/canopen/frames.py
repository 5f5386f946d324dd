"""`Frame`: a can.Message that is sent once and never changed afterwards.

python-can's `virtual` interface deep-copies every frame once per receiver, and that
copy costs more than the rest of a send (bench/bench_can.py prints both). A Frame is
immutable by contract — built for one send, never modified by sender or receivers —
so its deep copy is itself. On every other interface it is just a can.Message.
"""

from __future__ import annotations

import copy
import time
from typing import Any, Protocol

import can


class Frame(can.Message):
    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> Frame:
        return self


# can.Message's fields as python-can 4.x defines them; frame() fills them in directly
# (twice as fast as can.Message.__init__ with keywords: it runs for every frame of a
# 1 kHz cycle, 7 of them with two joints), or falls back to the constructor if a
# python-can version has other fields.
_FIELDS = frozenset({
    "arbitration_id", "bitrate_switch", "channel", "data", "dlc", "error_state_indicator",
    "is_error_frame", "is_extended_id", "is_fd", "is_remote_frame", "is_rx", "timestamp",
})  # fmt: skip
_DIRECT = set(can.Message.__slots__) - {"__weakref__"} == _FIELDS
_new = object.__new__


def frame(cob_id: int, data: bytes | bytearray = b"") -> Frame:
    """A standard (11-bit) data frame, to be sent once: the same fields as
    `Frame(arbitration_id=cob_id, data=data, is_extended_id=False)`."""
    if not _DIRECT:
        return Frame(arbitration_id=cob_id, data=data, is_extended_id=False)
    f = _new(Frame)
    f.timestamp = 0.0
    f.arbitration_id = cob_id
    f.is_extended_id = False
    f.is_remote_frame = False
    f.is_error_frame = False
    f.channel = None
    f.is_fd = False
    f.is_rx = True
    f.bitrate_switch = False
    f.error_state_indicator = False
    # as can.Message does: a bytearray is taken as it is, anything else copied into one
    payload = data if isinstance(data, bytearray) else bytearray(data or b"")
    f.data = payload
    f.dlc = len(payload)
    return f


class FrameBus(Protocol):
    """What the master needs of a bus: can.BusABC, or TracedBus around one."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def recv(self, timeout: float | None = None) -> can.Message | None: ...


class TracedBus:
    """send/recv through to `bus`; every frame also goes to a python-can writer
    (can.Logger: .blf, .asc, .log, .csv ...), for debugging on real hardware.

    A trace must never break the control path: a frame the writer refuses is written
    again without its channel (BLF wants a small channel number), and if that fails
    too, tracing stops and `error` says why.
    """

    def __init__(self, bus: can.BusABC, writer: can.Listener) -> None:
        self.bus = bus
        self.writer: can.Listener | None = writer
        self.error: str | None = None

    def _write(self, msg: can.Message) -> None:
        if self.writer is None:
            return
        try:
            self.writer.on_message_received(msg)
        except Exception:
            try:
                plain = copy.copy(msg)
                plain.channel = None
                self.writer.on_message_received(plain)
            except Exception as exc:
                self.error = f"trace stopped: {exc}"
                self.writer = None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        msg.is_rx = False
        msg.timestamp = time.time()
        self._write(msg)
        self.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self._write(msg)
        return msg
