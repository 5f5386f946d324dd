"""The session summary of the trial in progress, from its CSV as the recorder writes it.

The same summary as a finished trial's (app/summary.py: `summarize`, with the
recording's configuration and controller/measures.py's measures), made from the rows
written so far, so that the live figures and the final ones are one computation.

The recorder appends whole blocks of rows every half second. `LiveSummary` reads only
what was added since its last look (complete lines; a line being written waits for the
next look), parses it in chunks of CHUNK_LINES with the recording module's own parser
(one chunk holds the GIL for a few tens of ms, so the API's event loop, whose
heartbeat the control process watches, keeps running in between), and keeps only the
columns the summary needs. A compressed recording (.csv.gz) cannot be read in pieces:
it is read whole at each look.

When the trial stops, the same reader takes the last rows and gives the final summary
(`LiveSession.final`), the same figures as `summarize_file` on the closed file.

A background thread refreshes the summary every REFRESH_S, or less often on a long
trial: never more than a tenth of the time (the pause after a refresh is at least
nine times what it took), so that a long trial costs the web side at most a tenth of
a core.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.models import Summary
from app.summary import faults_from_sidecar, params_of, summarize
from controller.config import LEGS, Params
from controller.recording import (
    RecordingError,
    header_names,
    is_compressed,
    load_numeric,
    parse_columns,
    read_recording,
    sidecar_path,
)

log = logging.getLogger("exoassist.session")

REFRESH_S = 2.0
MAX_SHARE = 0.1  # of one core, spent on the live summary of a long trial
CHUNK_LINES = 20_000
# what summarize() and run_measures() read: everything else stays on disk
_NEEDED = ("q", "q_motor", "w", "omega", "tau", "tau_a", "tau_actual", "assist")


def _wanted(header: list[str]) -> list[str]:
    names = {"t"} | {f"{s}_{leg}" for s in _NEEDED for leg in LEGS}
    return [h for h in header if h in names]


class LiveSummary:
    """The summary of a recording that is still being written (refresh() to look again)."""

    def __init__(self, csv_path: str | Path) -> None:
        self.path = Path(csv_path)
        self._offset = 0  # bytes taken: the header and whole lines
        self._header: list[str] | None = None
        self._cols: list[str] = []
        self._blocks: list[np.ndarray] = []
        self._params: Params | None = None
        self._faults: list[Any] = []
        self._lock = threading.Lock()  # the refresh thread and the stop of the trial

    def _read_sidecar(self) -> None:
        """The configuration the trial started with, and the faults so far."""
        try:
            meta = json.loads(sidecar_path(self.path).read_text())
        except (OSError, ValueError):
            meta = {}
        if not isinstance(meta, dict):
            meta = {}
        if self._params is None:
            self._params = params_of(meta)
        self._faults = faults_from_sidecar(meta)

    def _columns(self) -> dict[str, np.ndarray]:
        if is_compressed(self.path):
            whole_file = read_recording(self.path)[0]
            return {c: whole_file[c] for c in _wanted(list(whole_file))}
        with self.path.open("rb") as f:
            f.seek(self._offset)
            new = f.read()
        if self._header is None:
            first, newline, rest = new.partition(b"\n")
            if not newline:
                return {}  # not even a header yet
            header = header_names(self.path, first)
            parse_columns(header)  # a RecordingError for a file that is no recording
            self._header, self._cols = header, _wanted(header)
            self._offset += len(first) + 1
            new = rest
        whole = new[: new.rfind(b"\n") + 1]  # a line being written waits for the next look
        self._offset += len(whole)
        lines = whole.splitlines()
        for k in range(0, len(lines), CHUNK_LINES):
            body = b"\n".join(lines[k : k + CHUNK_LINES]) + b"\n"
            part = load_numeric(self.path, body, self._header, self._cols)
            self._blocks.append(np.column_stack([part[c] for c in self._cols]))
            time.sleep(0)  # let the event loop run between chunks
        if len(self._blocks) > 1:
            self._blocks = [np.concatenate(self._blocks)]
        data = self._blocks[0] if self._blocks else np.zeros((0, len(self._cols)))
        return {c: data[:, k] for k, c in enumerate(self._cols)}

    def refresh(self, complete: bool = False) -> Summary:
        """The summary of the rows written so far (RecordingError, OSError if unreadable);
        `complete`: the recording is closed, this is its final summary."""
        with self._lock:
            self._read_sidecar()
            cols = self._columns()
            if "t" not in cols:
                cols = {"t": np.zeros(0)}
            return summarize(cols, self._faults, self._params, complete=complete)


class LiveSession:
    """A thread that keeps the live summary of one recording fresh; `summary` is the last."""

    def __init__(self, csv_path: str | Path) -> None:
        self._live = LiveSummary(csv_path)
        self.summary: Summary | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-summary", daemon=True)

    def start(self) -> LiveSession:
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop refreshing; returns at once (a refresh under way ends on its own)."""
        self._stop.set()

    def final(self) -> Summary:
        """The closed recording's summary: only the rows added since the last look are
        read, where reading the whole file again took most of the time of a stop (a
        5-minute trial: bench/bench_session.py)."""
        self.stop()
        return self._live.refresh(complete=True)

    def _run(self) -> None:
        pause = REFRESH_S
        while not self._stop.wait(pause):
            start = time.perf_counter()
            try:
                self.summary = self._live.refresh()
            except (OSError, RecordingError, ValueError) as exc:
                log.warning("live summary of %s: %s", self._live.path.name, exc)
            took = time.perf_counter() - start
            pause = max(REFRESH_S, took * (1.0 - MAX_SHARE) / MAX_SHARE)
