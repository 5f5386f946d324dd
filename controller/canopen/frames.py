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


def frame(cob_id: int, data: bytes | bytearray = b"") -> Frame:
    """A standard (11-bit) data frame, to be sent once. `check=False`: every frame the
    master builds is a valid classic frame by construction (COB-IDs from od.py, at most
    8 bytes), so python-can's field checks would only cost time at 1 kHz."""
    return Frame(arbitration_id=cob_id, data=data, is_extended_id=False, check=False)


class FrameBus(Protocol):
    """What the master needs of a bus: can.BusABC, or TracedBus around one."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def recv(self, timeout: float | None = None) -> can.Message | None: ...


class TracedBus:
    """send/recv through to `bus`; every frame also goes to a python-can writer
    (can.Logger: .blf, .asc, .log, .csv ...): the session's trace (hardware.can.trace).

    While a recording runs, every frame goes to its trial trace too (`trial`), and while
    `capture` is a list (bring-up, fault reset: DriveNetwork) the frames are kept in it,
    so that each trial trace can begin with the bring-up it needs to be replayed alone.

    A trace must never break the control path: a frame a writer refuses is written
    again without its channel (BLF wants a small channel number), and if that fails
    too, that writer stops and `error` (or `trial_error`) says why.
    """

    def __init__(self, bus: can.BusABC, writer: can.Listener) -> None:
        self.bus = bus
        self.writer: can.Listener | None = writer
        self.error: str | None = None
        self.trial: can.Listener | None = None
        self.trial_error: str | None = None
        self.capture: list[can.Message] | None = None
        self.capture_limit = 0  # frames kept in `capture` at most

    def _write(self, msg: can.Message) -> None:
        if self.writer is not None and (err := write_frame(self.writer, msg)) is not None:
            self.error, self.writer = err, None
        if self.trial is not None and (err := write_frame(self.trial, msg)) is not None:
            self.trial_error, self.trial = err, None
        capture = self.capture
        if capture is not None and len(capture) < self.capture_limit:
            # a copy: the virtual bus hands this very Frame to its receivers, which
            # stamp it again (timestamp, direction) after it was written here
            capture.append(copy.copy(msg))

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


def write_frame(writer: can.Listener, msg: can.Message) -> str | None:
    """Hand `msg` to a python-can writer; None, or why the writer refused it for good."""
    try:
        writer.on_message_received(msg)
    except Exception:
        try:
            plain = copy.copy(msg)
            plain.channel = None
            writer.on_message_received(plain)
        except Exception as exc:
            return f"trace stopped: {exc}"
    return None
