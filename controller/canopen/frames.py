"""`Frame`: a can.Message that copies cheaply.

python-can's `virtual` interface deep-copies every frame once per receiver, and the
generic deepcopy of the data bytearray costs more than the rest of a send (measured in
bench/bench_can.py). A Frame copies itself with one constructor call instead; on every
other interface it is just a can.Message.
"""

from __future__ import annotations

from typing import Any

import can


class Frame(can.Message):
    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        return can.Message(
            timestamp=self.timestamp,
            arbitration_id=self.arbitration_id,
            is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame,
            is_error_frame=self.is_error_frame,
            channel=self.channel,
            dlc=self.dlc,
            data=bytearray(self.data),
            is_fd=self.is_fd,
            is_rx=self.is_rx,
            bitrate_switch=self.bitrate_switch,
            error_state_indicator=self.error_state_indicator,
        )


def frame(cob_id: int, data: bytes | bytearray = b"") -> Frame:
    """A standard (11-bit) data frame."""
    return Frame(arbitration_id=cob_id, data=data, is_extended_id=False)
