"""Trial traces: a recording's own CAN trace, beside its CSV (REC.blf).

How a session's traffic is split per trial: the session trace (hardware.can.trace) gets
every frame from the bus's opening to its close, as before. While a recording runs,
every frame also goes to the trial's own BLF file, from the cycle of the recording's
first row to the cycle of its last; nothing is rotated, so the session trace has no
holes. A trial trace alone could not be replayed (the drive's motor, sensor and gear
values come over SDO at bring-up, the encoder alignment from the first cycles after NMT
start), so it begins with a copy of the session's bring-up: the frames DriveNetwork kept
while it ran bring_up() and every fault_reset() since (at most PREAMBLE_LIMIT frames),
with their own timestamps. Its `first_sync` (in the recording's sidecar, "trace") is the
number of the SYNC, counted from 1 in the file, whose answers are the recording's row 0;
row k answers SYNC first_sync + k. `session_first_sync` is the same for the session
trace.

The writer is opened, and the bring-up copied into it, in the caller's thread
(ControlLoop.start_recording); the control thread only attaches it between two cycles
and detaches it again, and the caller closes it. Like the session trace it is written
from a thread of its own (frames.TraceWriter).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can

from controller.canopen import od
from controller.canopen.frames import TraceWriter, close_writer, write_frame
from controller.config import ConfigError

# A bring-up of two drives is about 600 frames, a fault reset a few dozen: this bounds a
# session with thousands of enables without bounding an ordinary one.
PREAMBLE_LIMIT = 100_000


class TraceError(ConfigError):
    """A trial trace that cannot be written; the message names the file and why (one
    line, as a command reports a ConfigError)."""


@dataclass
class TrialTrace:
    path: Path
    writer: TraceWriter
    preamble_syncs: int  # SYNCs in the copied bring-up
    complete_preamble: bool  # False: the bring-up copy hit PREAMBLE_LIMIT

    @classmethod
    def open(
        cls, path: Path, preamble: list[can.Message], complete: bool, session: str | None
    ) -> TrialTrace:
        """The writer for `path` (python-can picks it from the suffix) with `preamble`
        written into it; TraceError if the file cannot be written or is the session
        trace's (`session`, which the second writer would overwrite)."""
        if session and Path(session).resolve() == Path(path).resolve():
            raise TraceError(
                f"trial trace {path} is hardware.can.trace: name the recording or the "
                "session trace differently"
            )
        try:
            writer = can.Logger(str(path))
        except (OSError, ValueError) as exc:
            raise TraceError(f"trial trace {path}: {exc}") from None
        for msg in preamble:  # here, before any frame of the trial
            if (err := write_frame(writer, msg)) is not None:
                close_writer(writer)
                raise TraceError(f"trial trace {path}: {err}")
        syncs = sum(1 for m in preamble if m.arbitration_id == od.SYNC_COB_ID and not m.is_rx)
        return cls(Path(path), TraceWriter(writer, "can-trial-trace"), syncs, complete)

    def close(self) -> str | None:
        """Write what is queued, close the file; None, or why it is incomplete."""
        return self.writer.close()
