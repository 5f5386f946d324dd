"""The one narrow interface between the control loop and the web side (docs/architecture.md).

`app/` talks to the controller only through `ControlInterface`: parameter updates that
the loop applies atomically between two cycles, commands, and snapshots/telemetry read
from a ring buffer. The implementation is controller/loop.py (a thread); if the loop
moves into its own process, a proxy with the same methods takes its place and nothing
above it changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

from controller.config import Params

Mode = Literal["running", "stopped", "fault", "estop"]


@dataclass(frozen=True)
class ParamChange:
    """One entry of the audit log: every control change, with its source."""

    t: float  # controller time, s
    wall: float  # time.time() at the change
    key: str  # "assistance.k_a", "assistance.left", "oscillators.reset", "estop", ...
    old: Any
    new: Any
    source: str  # "api", "gui", "cli", "preset:3", ...
    seq: int = -1  # its place in the loop's log: changes(since) reads from here on
    # the file name of the recording running as it was logged (whose sidecar lists it),
    # None while none runs: decided by the loop, as the sidecar is
    recording: str | None = None


class ControlInterface(Protocol):
    def params(self) -> Params: ...

    def update_params(self, patch: dict[str, Any], source: str) -> Params:
        """Validate and queue a nested patch; returns the new Params once the loop has
        applied it (within one cycle). Raises controller.config.ConfigError and changes
        nothing on bad input; TimeoutError if the loop does not take it (stalled)."""
        ...

    def set_assist(self, leg: str, enabled: bool, source: str) -> None:
        """The same as update_params({"assistance": {leg: enabled}}); ConfigError for an
        unknown leg."""
        ...

    def reset_oscillators(self, source: str) -> None: ...

    def estop(self, source: str) -> None:
        """Zero torque now, assistance off, mode 'estop' until enable()."""
        ...

    def enable(self, source: str) -> None:
        """Clear faults/e-stop and (re-)enable the drives (fault reset), after re-checking
        every fault source. Raises controller.safety.EnableRefused naming what is still
        present (a lost heartbeat, a drive that stays in fault or does not answer, the
        encoders disagreeing) and the faults stay latched. Assistance stays off until set
        again."""
        ...

    def snapshot(self) -> dict[str, Any]:
        """The GET /api/state body: t, mode, faults (the latched reasons), legs (the
        recording's column names without the leg suffix, assist a bool, plus
        `interaction`: the simulated cuff torque), loop (rate_hz, cycles, late_cycles,
        period_error_us {p50, p99, max}, ...), recording (path or None)."""
        ...

    def telemetry(self, since: int) -> tuple[list[dict[str, Any]], int]:
        """Frames newer than sequence number `since` from the ring buffer (at most the
        newest 2048; each a dict of the recording's columns, the extra signals and
        "seq"), and the sequence number to pass next time."""
        ...

    def changes(self, since: int = 0) -> list[ParamChange]:
        """The changes with `seq >= since`, oldest first. The loop keeps only the newest
        few thousand in memory (controller/mailbox.py; the database's audit table is the
        record): a reader passes the last seq it saw + 1, so a call costs what is new,
        not the log's size."""
        ...

    def start_recording(self, path: Path, meta: dict[str, Any]) -> None:
        """Record every cycle to `path` (CSV) + sidecar; `meta` goes into the sidecar
        (subject, notes, source, ...). A recording in progress is closed first."""
        ...

    def stop_recording(self) -> Path | None:
        """Close the recording; its path, or None if none was running."""
        ...
