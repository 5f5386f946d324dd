"""A fixed-size ring of per-cycle signals, written by the loop, read by the web side.

One row per control cycle: the recording's columns (controller/recording.py `columns()`:
`t`, `q_right`, ..., `assist_left`), then EXTRA_SIGNALS. Rows are numbered by a sequence
number that only grows, so a reader asks for "everything after n" and learns how much
it missed if it fell more than `capacity` rows behind. The writer copies one list of
floats per cycle under a lock; readers copy out under the same lock.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

# After the recording's columns: the user's cuff torque per leg (sim only, else 0) and
# the cycle's period error.
EXTRA_SIGNALS = ("interaction_right", "interaction_left", "period_error_us")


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

    @property
    def seq(self) -> int:
        return self._seq

    def write(self, row: list[float]) -> int:
        """Append one row (len(columns) floats); returns its sequence number (1-based)."""
        with self._lock:
            self._buf[self._seq % self.capacity] = row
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
