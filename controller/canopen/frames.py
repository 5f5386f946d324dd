"""`Frame`: a can.Message that is sent once and never changed afterwards.

python-can's `virtual` interface deep-copies every frame once per receiver, and that
copy costs more than the rest of a send (bench/bench_can.py prints both). A Frame is
immutable by contract — built for one send, never modified by sender or receivers —
so its deep copy is itself. On every other interface it is just a can.Message.
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from typing import Any, Protocol

import can

from controller.canopen.od import SYNC_COB_ID

# s past a SYNC's answer window at least, for a frame read after the collection ended:
# beyond the 5 µs a replay allows for a file's time resolution (canopen/replay.py)
LATE_STAMP_S = 1e-5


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
    """send/recv through to `bus`; every frame also goes to a TraceWriter: the session's
    trace (hardware.can.trace), stamped with the master's clock: a sent frame when its
    send returned, a received one when the master read it (not the bus's receive time:
    what a replay needs is what the master saw when; a log taken from outside the
    process, candump or can.logger, has the bus's times). One exception makes the
    trace say which answers the master took for a SYNC's: a frame it read while still
    collecting them (until `answered()`) but after their deadline, `answer_window`
    after the SYNC (its thread woke late), is stamped at that deadline. So every frame
    stamped within the window after a SYNC was taken as an answer, every later one was
    read as late (replay.py relies on it).

    While a recording runs, every frame goes to its trial trace too (`trial`), and while
    `capture` is a list (bring-up, fault reset: DriveNetwork) the frames are kept in it,
    so that each trial trace can begin with the bring-up it needs to be replayed alone.
    """

    def __init__(self, bus: can.BusABC, writer: TraceWriter, answer_window: float) -> None:
        self.bus = bus
        self.writer = writer
        self.answer_window = answer_window  # s: hardware.can.tpdo_timeout_periods
        self._answer_by: float | None = None  # while the answers to a SYNC are collected
        self._late_after = -float("inf")  # the last SYNC's window, once collected
        # Stamps are time.monotonic() (never stepped, like the master's clock on real
        # drives) carried to the wall clock by one offset taken now: the file's times are
        # wall times, and a SYNC can be stamped with the master's own reading of its
        # clock at the top of that cycle (`sync_at`), the network time a replay gives it
        self._wall = time.time() - time.monotonic()
        self.sync_at: float | None = None  # time.monotonic() for the next SYNC sent
        self.trial: TraceWriter | None = None
        self.capture: list[can.Message] | None = None
        self.capture_limit = 0  # frames kept in `capture` at most

    @property
    def error(self) -> str | None:
        return self.writer.error

    def answered(self) -> None:
        """The collection of this SYNC's answers is over: what comes next is late."""
        if self._answer_by is not None:
            self._late_after = self._answer_by
        self._answer_by = None

    def _write(self, msg: can.Message, is_rx: bool, at: float | None = None) -> float:
        stamp = (time.monotonic() if at is None else at) + self._wall
        if is_rx:
            by = self._answer_by
            if by is not None:
                if stamp > by:
                    stamp = by
            elif stamp <= self._late_after + LATE_STAMP_S:
                # read after the collection ended (the next cycle's drain), yet within
                # the window of a SYNC stamped early (a cycle that began late, the next
                # on time): stamped past it, so that a replay reads it as late, as the
                # master did, not as an answer to that SYNC
                stamp = self._late_after + LATE_STAMP_S
        # Stamped on the message itself: nothing allocated per frame (a tuple would be,
        # and the garbage collector's passes it triggers cost milliseconds). Done once
        # the frame is through the bus: the virtual bus stamps the very Frame it hands
        # to its receivers during send(), and nothing changes it afterwards.
        msg.timestamp = stamp
        msg.is_rx = is_rx
        self.writer.put(msg)
        trial = self.trial
        if trial is not None:
            trial.put(msg)
        capture = self.capture
        if capture is not None and len(capture) < self.capture_limit:
            capture.append(copy.copy(msg))  # kept past the frame's life on the bus
        return stamp

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)  # a frame that did not go out is not in the trace
        # the answers to a SYNC are read right after it, before anything else is sent
        sync = msg.arbitration_id == SYNC_COB_ID and not msg.is_extended_id
        at = None
        if sync:
            at, self.sync_at = self.sync_at, None
        stamp = self._write(msg, False, at)
        self._answer_by = stamp + self.answer_window if sync else None

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self._write(msg, True)
        return msg


class TraceWriter:
    """A python-can writer (can.Logger: .blf, .asc, .log, .csv ...) fed from a thread of
    its own. The control thread only queues each frame (stamped by TracedBus):
    formatting a frame costs a few µs,
    and python-can's BLF writer compresses and writes a container every 128 KiB of
    frames, milliseconds (zlib; bench/bench_trace.py), which in the control thread would
    hold back the next SYNC. The thread writes every FLUSH_INTERVAL_S; close() writes
    the rest and closes the file (BLF: its last container and the header).

    A trace must never break the control path: a frame the writer refuses is written
    again without its channel (BLF wants a small channel number), and if that fails
    too, tracing stops and `error` says why.
    """

    FLUSH_INTERVAL_S = 0.05

    def __init__(self, writer: can.Listener, name: str = "can-trace") -> None:
        self.writer: can.Listener | None = writer
        self.error: str | None = None
        self._queue: deque[can.Message] = deque()
        self._stop = threading.Event()
        self._closed = False
        self._lock = threading.Lock()  # one writer of the file at a time
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, msg: can.Message) -> None:
        self._queue.append(msg)

    def _run(self) -> None:
        while not self._stop.wait(self.FLUSH_INTERVAL_S):
            self._flush()

    def _flush(self) -> None:
        with self._lock:
            queue = self._queue
            while queue:
                msg = queue.popleft()
                writer = self.writer
                if writer is None:
                    continue
                if (err := write_frame(writer, msg)) is not None:
                    self.error, self.writer = err, None
                    close_writer(writer)

    def close(self) -> str | None:
        """Write what is queued, close the file; None, or why the trace is incomplete.
        Safe to call twice."""
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._flush()
        with self._lock:
            writer, self.writer = self.writer, None
            if writer is not None and not self._closed:
                self._closed = True
                if (err := close_writer(writer)) is not None and self.error is None:
                    self.error = f"trace not closed: {err}"
        return self.error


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


def close_writer(writer: can.Listener) -> str | None:
    """Stop a python-can writer (flush and close its file); None, or why that failed."""
    try:
        writer.stop()
    except Exception as exc:  # a full disk: reported, not raised
        return str(exc) or type(exc).__name__
    return None
