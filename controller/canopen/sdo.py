"""CiA 301 SDO: protocol constants, abort codes, and a small synchronous client.

The client talks on a raw python-can bus (no Notifier), so the same bus can carry the
1 kHz PDO exchange afterwards. Expedited download (≤ 4 bytes) and expedited or
segmented upload; that is all the bring-up needs.
"""

from __future__ import annotations

import contextlib
import struct
import time
from collections.abc import Callable

import can
from canopen.sdo.exceptions import SdoAbortedError

from controller.canopen.frames import FrameBus, frame
from controller.canopen.od import DataType, Obj, decode, encode, sdo_rx_cob_id, sdo_tx_cob_id

# Command specifiers (byte 0, bits 5..7)
CCS_DOWNLOAD_SEGMENT = 0
CCS_INITIATE_DOWNLOAD = 1
CCS_INITIATE_UPLOAD = 2
CCS_UPLOAD_SEGMENT = 3
CS_ABORT = 4
SCS_UPLOAD_SEGMENT = 0
SCS_DOWNLOAD_SEGMENT = 1
SCS_INITIATE_UPLOAD = 2
SCS_INITIATE_DOWNLOAD = 3
# Byte 0 flags of the initiate frames
FLAG_SIZE = 0x01  # s: size indicated
FLAG_EXPEDITED = 0x02  # e
TOGGLE = 0x10  # t, segments

# The standard's abort codes and texts, as the canopen package keeps them (CiA 301)
ABORT_CODES: dict[int, str] = dict(SdoAbortedError.CODES)


def describe_abort(code: int) -> str:
    return f"0x{code:08X} {ABORT_CODES.get(code, 'unknown abort code')}"


class SdoError(Exception):
    """An SDO transfer failed; the message names node, object and reason."""

    def __init__(self, node: int, obj: str, reason: str, abort_code: int | None = None):
        self.detail = f"SDO {obj}: {reason}"  # without the node, for callers that name it
        super().__init__(f"node {node}: {self.detail}")
        self.node = node
        self.abort_code = abort_code


def expedited_data(answer: bytes | bytearray) -> bytes:
    """The data bytes of an expedited initiate-upload answer (byte 0 says how many)."""
    cmd = answer[0]
    n = 4 - ((cmd >> 2) & 0x3) if cmd & FLAG_SIZE else 4
    return bytes(answer[4 : 4 + n])


def expedited_upload(answer: bytes | bytearray) -> tuple[int, int, bytes] | None:
    """(index, subindex, data) if `answer` is an expedited initiate-upload answer (what
    a drive sends for an object of up to 4 bytes), else None."""
    if len(answer) != 8 or answer[0] >> 5 != SCS_INITIATE_UPLOAD or not answer[0] & FLAG_EXPEDITED:
        return None
    index, subindex = struct.unpack_from("<HB", answer, 1)
    return index, subindex, expedited_data(answer)


def abort_frame(index: int, subindex: int, code: int) -> bytes:
    return struct.pack("<BHBI", CS_ABORT << 5, index, subindex, code)


ABORT_TIMEOUT = 0x0504_0000  # "SDO protocol timed out" (CiA 301)
WAIT_SLICE_S = 0.01  # s: how long a wait for an answer goes without its while_waiting


def download_request(obj: Obj, value: int) -> bytes:
    """The expedited initiate-download request writing `value` to `obj` (struct.error,
    a ValueError, if the value does not fit its type)."""
    payload = encode(obj.dtype, value)
    n = len(payload)
    cmd = (CCS_INITIATE_DOWNLOAD << 5) | ((4 - n) << 2) | FLAG_EXPEDITED | FLAG_SIZE
    return struct.pack("<BHB", cmd, obj.index, obj.subindex) + payload.ljust(4, b"\x00")


def _multiplexer(answer: bytes | bytearray) -> tuple[int, int] | None:
    """(index, subindex) of an initiate or abort answer; None for a segment."""
    if answer[0] >> 5 in (SCS_INITIATE_UPLOAD, SCS_INITIATE_DOWNLOAD, CS_ABORT):
        index, subindex = struct.unpack_from("<HB", answer, 1)
        return index, subindex
    return None


class SdoClient:
    """Synchronous SDO client for one node on a raw bus.

    `service` is called after each request (the simulator's pump; None for real drives);
    when it is set, the answer is already queued when it returns, so nothing waits.
    Frames that are not this node's SDO answers are passed to `on_other_frame`.
    """

    def __init__(
        self,
        bus: FrameBus,
        node: int,
        timeout: float = 0.5,
        service: Callable[[], None] | None = None,
        on_other_frame: Callable[[can.Message], None] | None = None,
        while_waiting: Callable[[], None] | None = None,
    ) -> None:
        """`while_waiting`: called at least every WAIT_SLICE_S while an answer is awaited
        from a real drive (the host heartbeat, which the drives' 0x1016 watch times)."""
        self.bus = bus
        self.while_waiting = while_waiting
        self.node = node
        self.timeout = timeout
        self.service = service
        self.on_other_frame = on_other_frame
        self._rx_id = sdo_rx_cob_id(node)
        self._tx_id = sdo_tx_cob_id(node)

    def _request(
        self,
        data: bytes,
        what: str,
        mux: tuple[int, int] | None = None,
        transfer: tuple[int, int] | None = None,
    ) -> bytes:
        """`mux`: an initiate request's object; `transfer`: the object a segment request
        belongs to (what a timeout aborts)."""
        try:
            return self._exchange(data, what, mux, transfer or mux)
        except can.CanError as exc:
            raise SdoError(self.node, what, f"CAN bus: {exc}") from exc

    def send_download(self, obj: Obj, value: int) -> None:
        """Send an expedited write without waiting for its answer (a shutdown path: the
        answer is dropped or skipped by the next request). CAN errors pass through."""
        self.bus.send(frame(self._rx_id, download_request(obj, value)))

    def _exchange(
        self,
        data: bytes,
        what: str,
        mux: tuple[int, int] | None,
        transfer: tuple[int, int] | None,
    ) -> bytes:
        """Send `data`, return the node's answer. With `mux` (an initiate request's
        object), an initiate or abort answer for another object, or a segment, is a late
        answer to an earlier request that timed out: skipped, the wait goes on; without
        (a segment request), so is an initiate answer."""
        # Whatever is queued now cannot answer this request: hand it on or drop it.
        while (old := self.bus.recv(timeout=0.0)) is not None:
            if old.arbitration_id != self._tx_id and self.on_other_frame is not None:
                self.on_other_frame(old)
        self.bus.send(frame(self._rx_id, data))
        if self.service is not None:
            self.service()
        deadline = time.monotonic() + self.timeout
        idle = self.while_waiting if self.service is None else None
        while True:
            remaining = 0.0 if self.service is not None else deadline - time.monotonic()
            sliced = idle is not None and remaining > WAIT_SLICE_S
            if idle is not None:
                idle()
            msg = self.bus.recv(timeout=WAIT_SLICE_S if sliced else max(remaining, 0.0))
            if msg is None and sliced:
                continue  # the deadline is still ahead: wait on
            if msg is None:
                if transfer is not None:
                    # CiA 301: the client aborts a transfer it gives up on, so that the
                    # server does not answer it later into the next request
                    with contextlib.suppress(can.CanError):
                        abort = abort_frame(*transfer, ABORT_TIMEOUT)
                        self.bus.send(frame(self._rx_id, abort))
                raise SdoError(self.node, what, f"no answer within {self.timeout:.3f} s")
            if msg.arbitration_id == self._tx_id and not msg.is_extended_id:
                if len(msg.data) != 8:
                    raise SdoError(self.node, what, f"answer has {len(msg.data)} bytes, not 8")
                got = _multiplexer(msg.data)
                if mux is not None and got != mux:
                    continue  # another object's answer, or a segment: not this one's
                if mux is None and got is not None and msg.data[0] >> 5 != CS_ABORT:
                    continue  # an initiate answer while a segment is awaited
                return bytes(msg.data)
            if self.on_other_frame is not None:
                self.on_other_frame(msg)

    def _check(self, answer: bytes, index: int, subindex: int, scs: int, what: str) -> None:
        if answer[0] >> 5 == CS_ABORT:
            code = struct.unpack_from("<I", answer, 4)[0]
            raise SdoError(self.node, what, f"aborted: {describe_abort(code)}", code)
        if answer[0] >> 5 != scs:
            raise SdoError(self.node, what, f"unexpected answer 0x{answer[0]:02X}")
        got = struct.unpack_from("<HB", answer, 1)
        if got != (index, subindex):
            raise SdoError(
                self.node, what, f"answer is for 0x{got[0]:04X}:{got[1]:02X}, not this object"
            )

    def download(self, obj: Obj, value: int) -> None:
        """Write an integer object (expedited)."""
        try:
            data = download_request(obj, value)
        except struct.error:
            raise SdoError(self.node, str(obj), f"value {value} does not fit its type") from None
        mux = (obj.index, obj.subindex)
        answer = self._request(data, f"write {obj} = {value}", mux)
        self._check(answer, obj.index, obj.subindex, SCS_INITIATE_DOWNLOAD, f"write {obj}")

    def upload_bytes(self, index: int, subindex: int, what: str) -> bytes:
        data = struct.pack("<BHB4x", CCS_INITIATE_UPLOAD << 5, index, subindex)
        answer = self._request(data, f"read {what}", (index, subindex))
        self._check(answer, index, subindex, SCS_INITIATE_UPLOAD, f"read {what}")
        cmd = answer[0]
        if cmd & FLAG_EXPEDITED:
            return expedited_data(answer)
        size = struct.unpack_from("<I", answer, 4)[0] if cmd & FLAG_SIZE else None
        out = bytearray()
        toggle = 0
        while True:
            segment = bytes([(CCS_UPLOAD_SEGMENT << 5) | toggle]) + bytes(7)
            answer = self._request(segment, what, transfer=(index, subindex))
            if answer[0] >> 5 == CS_ABORT:
                self._check(answer, index, subindex, SCS_UPLOAD_SEGMENT, f"read {what}")
            if answer[0] >> 5 != SCS_UPLOAD_SEGMENT or answer[0] & TOGGLE != toggle:
                raise SdoError(self.node, f"read {what}", "segment out of sequence")
            n = 7 - ((answer[0] >> 1) & 0x7)
            out += answer[1 : 1 + n]
            if answer[0] & 0x01:  # c: no more segments
                break
            if len(out) > 4096:
                raise SdoError(self.node, f"read {what}", "segmented answer too long")
            toggle ^= TOGGLE
        if size is not None and len(out) != size:
            raise SdoError(self.node, f"read {what}", f"got {len(out)} bytes, announced {size}")
        return bytes(out)

    def upload(self, obj: Obj) -> int | str:
        """Read an object: int for the integer types, str for VISIBLE_STRING."""
        raw = self.upload_bytes(obj.index, obj.subindex, str(obj))
        if obj.dtype == DataType.VISIBLE_STRING:
            return raw.decode("ascii", errors="replace").rstrip("\x00")
        try:
            return decode(obj.dtype, raw)
        except struct.error:
            raise SdoError(
                self.node, f"read {obj}", f"answer has {len(raw)} data bytes for {obj.dtype.name}"
            ) from None

    def upload_int(self, obj: Obj) -> int:
        value = self.upload(obj)
        assert isinstance(value, int)
        return value
