"""A fixed-size ring of per-cycle signals, written by the loop, read by the web side.

One row per control cycle: the recording's columns (controller/recording/schema.py `columns()`:
`t`, `q_right`, ..., `assist_left`), then EXTRA_SIGNALS. Rows are numbered by a sequence
number that only grows, so a reader asks for "everything after n" and learns how much
it missed if it fell more than `capacity` rows behind. The writer copies one list of
floats per cycle under a lock; readers copy out under the same lock. SharedTelemetryRing
is the same ring in shared memory, for a control loop in its own process.

Shared segments are named `exoassist_<owner pid>_<random>`: multiprocessing's resource
tracker removes an owner's segment when the owner dies, but a kill of the whole process
group (the tracker included) leaves it in /dev/shm; `remove_stale_segments()` (run when
the next ControlProcess starts) removes those whose owner is gone.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import secrets
import struct
import threading
from pathlib import Path
from typing import Any

import numpy as np

from controller.recording import remove_orphans

# After the recording's columns: the user's cuff torque per leg (sim only, else 0) and
# the cycle's period error.
EXTRA_SIGNALS = ("interaction_right", "interaction_left", "period_error_us")
SHM_PREFIX = "exoassist_"
SHM_DIR = Path("/dev/shm")  # where Linux keeps POSIX shared memory
_SHM_NAME = re.compile(rf"{SHM_PREFIX}(\d+)_[0-9a-f]+")

log = logging.getLogger("exoassist.telemetry")


def remove_stale_segments(directory: Path = SHM_DIR) -> list[str]:
    """Remove the shared telemetry segments whose owner process is gone (killed with its
    whole process group); returns their names. Segments of live owners stay, whoever
    they are. Nothing to do where there is no such directory (not Linux)."""
    removed = [path.name for path in remove_orphans(directory, _SHM_NAME)]
    if removed:
        log.info("removed %d stale shared memory segment(s): %s", len(removed), removed)
    return removed


class TelemetryRing:
    """capacity x len(columns) float64 ring with sequence numbers."""

    def __init__(self, columns: list[str], capacity: int = 8192) -> None:
        if capacity < 2:
            raise ValueError("telemetry ring: capacity must be at least 2")
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.capacity = capacity
        self._buf = np.full((capacity, len(self.columns)), np.nan)
        self._seq = 0  # number of rows ever written; row n lives at n % capacity
        self._lock = threading.Lock()
        # write() packs the row's floats straight into the buffer's bytes: the same
        # float64 values as `buf[i] = row`, without numpy's list conversion (about 0.9
        # -> 0.5 us per row)
        row_format = struct.Struct(f"={len(self.columns)}d")
        self._pack_row = row_format.pack_into
        self._row_bytes = row_format.size
        self._buf_bytes = self._buf.data.cast("B")

    @property
    def seq(self) -> int:
        return self._seq

    def write(self, row: list[float]) -> int:
        """Append one row (len(columns) floats); returns its sequence number (1-based)."""
        with self._lock:
            self._pack_row(self._buf_bytes, self._seq % self.capacity * self._row_bytes, *row)
            self._seq += 1
            return self._seq

    def latest(self) -> dict[str, float] | None:
        with self._lock:
            if self._seq == 0:
                return None
            row = self._buf[(self._seq - 1) % self.capacity].tolist()
        return dict(zip(self.columns, row, strict=True))

    def since(self, seq: int, limit: int | None = None) -> tuple[np.ndarray, int, int]:
        """Rows with sequence numbers > seq (oldest first, at most `limit`, the newest
        kept), the sequence number of the last one, and how many were lost to overwrite."""
        with self._lock:
            end = self._seq
            start = max(seq, end - self.capacity, 0)
            if limit is not None:
                start = max(start, end - limit)
            lost = max(0, end - self.capacity - seq) if seq < end else 0
            idx = np.arange(start, end) % self.capacity
            rows = self._buf[idx].copy()
        return rows, end, lost

    def frames(self, seq: int, limit: int | None = None) -> tuple[list[dict[str, Any]], int]:
        """Like since(), as one dict per row plus its "seq"."""
        rows, end, _ = self.since(seq, limit)
        first = end - len(rows) + 1
        cols = self.columns
        out = []
        for k, r in enumerate(rows.tolist()):
            frame: dict[str, Any] = dict(zip(cols, r, strict=True))
            frame["seq"] = first + k
            out.append(frame)
        return out, end


class SharedTelemetryRing(TelemetryRing):
    """The same ring in shared memory: one writer process, readers in others.

    No lock crosses the processes: the writer stores the row, then the sequence number
    (in the segment's header); a reader copies the rows it wants and then re-reads the
    sequence number, dropping the rows the writer may have overwritten meanwhile
    (a seqlock). `create()` in the owner, `attach()` in the other process.
    """

    def __init__(self, columns: list[str], capacity: int, shm: Any, owner: bool) -> None:
        self.columns = list(columns)
        self.index = {c: i for i, c in enumerate(self.columns)}
        self.capacity = capacity
        self.shm = shm
        self.owner = owner
        self._header = np.ndarray((1,), dtype=np.int64, buffer=shm.buf, offset=0)
        self._buf = np.ndarray(
            (capacity, len(self.columns)), dtype=np.float64, buffer=shm.buf, offset=8
        )

    @classmethod
    def create(cls, columns: list[str], capacity: int = 8192) -> SharedTelemetryRing:
        from multiprocessing import shared_memory

        if capacity < 2:
            raise ValueError("telemetry ring: capacity must be at least 2")
        size = 8 + 8 * capacity * len(columns)
        # the owner's pid in the name: remove_stale_segments() can tell whose it was
        name = f"{SHM_PREFIX}{os.getpid()}_{secrets.token_hex(6)}"
        shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        ring = cls(columns, capacity, shm, True)
        ring._header[0] = 0
        ring._buf[:] = np.nan
        return ring

    @classmethod
    def attach(
        cls, name: str, columns: list[str], capacity: int, *, tracked: bool = True
    ) -> SharedTelemetryRing:
        """Attach to the owner's ring. A child started by multiprocessing shares the
        owner's resource tracker, where this registers the name a second time (a set):
        nothing to undo, and the owner's unlink() unregisters it. Any other process
        passes tracked=False, or its own tracker would remove the segment when it exits."""
        from multiprocessing import resource_tracker, shared_memory

        shm = shared_memory.SharedMemory(name=name)
        if not tracked:
            # the tracker knows it by its POSIX name, which starts with "/"
            resource_tracker.unregister("/" + shm.name, "shared_memory")
        return cls(columns, capacity, shm, False)

    @property
    def name(self) -> str:
        return self.shm.name

    @property
    def seq(self) -> int:
        return int(self._header[0])

    def write(self, row: list[float]) -> int:
        seq = int(self._header[0])
        self._buf[seq % self.capacity] = row
        self._header[0] = seq + 1
        return seq + 1

    def latest(self) -> dict[str, float] | None:
        rows, _, _ = self.since(self.seq - 1)
        if not len(rows):
            return None
        return dict(zip(self.columns, rows[-1].tolist(), strict=True))

    def since(self, seq: int, limit: int | None = None) -> tuple[np.ndarray, int, int]:
        end = int(self._header[0])
        start = max(seq, end - self.capacity, 0)
        if limit is not None:
            start = max(start, end - limit)
        idx = np.arange(start, end) % self.capacity
        rows = self._buf[idx].copy()
        after = int(self._header[0])
        # row n lives in slot (n - 1) % capacity; the next write (row after + 1) may be
        # under way: rows up to after + 1 - capacity may have been overwritten
        first_safe = after + 2 - self.capacity  # the oldest row surely intact
        drop = max(0, first_safe - (start + 1))
        if drop:
            rows = rows[drop:]
        lost = max(0, max(end - self.capacity, first_safe - 1) - seq) if seq < end else 0
        return rows, end, lost

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.shm.close()
        if self.owner:
            with contextlib.suppress(Exception):
                self.shm.unlink()
