"""`Frame`: a can.Message that is sent once and never changed afterwards.

python-can's `virtual` interface deep-copies every frame once per receiver, and that
copy costs more than the rest of a send (bench/bench_can.py prints both). A Frame is
immutable by contract — built for one send, never modified by sender or receivers —
so its deep copy is itself. On every other interface it is just a can.Message.
"""

from __future__ import annotations

import time
from typing import Any, Protocol

import can


class Frame(can.Message):
    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> Frame:
        return self


def frame(cob_id: int, data: bytes | bytearray = b"") -> Frame:
    """A standard (11-bit) data frame, to be sent once."""
    return Frame(arbitration_id=cob_id, data=data, is_extended_id=False)


class FrameBus(Protocol):
    """What the master needs of a bus: can.BusABC, or TracedBus around one."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None: ...

    def recv(self, timeout: float | None = None) -> can.Message | None: ...


class TracedBus:
    """send/recv through to `bus`; every frame also goes to a python-can writer
    (can.Logger: .blf, .asc, .log, .csv ...), for debugging on real hardware."""

    def __init__(self, bus: can.BusABC, writer: can.Listener) -> None:
        self.bus = bus
        self.writer = writer

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        msg.is_rx = False
        msg.timestamp = time.time()
        self.writer.on_message_received(msg)
        self.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.writer.on_message_received(msg)
        return msg
