"""The recording's layout: its columns, file names, format version and errors."""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from pathlib import Path

from controller.config import LEGS

FORMAT = "exoassist-recording"
FORMAT_VERSION = 2  # 2: tau_actual (the drive's 0x6077) after tau
SIGNALS_HEAD = ("q", "q_motor", "qhat", "qpred", "p", "w", "omega")
SIGNALS_TAIL = ("tau_t", "tau_a", "tau", "tau_actual", "assist")
# format 1 had no tau_actual: still read, with tau_actual as NaN (not measured)
_SIGNALS_TAIL_V1 = ("tau_t", "tau_a", "tau", "assist")
FLAG_SIGNALS = frozenset({"assist"})
DECIMALS = 9
FILE_MODE = 0o644  # mkstemp's 0600 would hide recordings from the other lab accounts
_BLOCK_ROWS = 2048  # rows formatted per numpy pass (keeps the temporaries in cache)
_YIELD_ROWS = 64  # background flush: rows converted between two GIL hand-overs
# gzip's own default: zlib releases the GIL while it compresses, so the background
# flush's extra work does not reach the control thread (figures in bench/RESULTS.md)
GZIP_LEVEL = 6


class RecordingError(ValueError):
    """A recording file that cannot be read as one; the message says where and why."""


def software_version() -> str:
    try:
        return importlib.metadata.version("exoassist")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def leg_signals(n: int, tail: Sequence[str] = SIGNALS_TAIL) -> list[str]:
    """Signal names of one leg for N oscillators: q, …, alpha0 … alphaN, …, assist."""
    if n < 0:
        raise ValueError("the number of oscillators must be >= 0")
    return [*SIGNALS_HEAD, *(f"alpha{i}" for i in range(n + 1)), *tail]


def columns(n: int, legs: Sequence[str] = LEGS, tail: Sequence[str] = SIGNALS_TAIL) -> list[str]:
    """The CSV header for N oscillators and the given legs (in the product's leg order)."""
    for leg in legs:
        if leg not in LEGS:
            raise ValueError(f"unknown leg {leg!r}; legs are {', '.join(LEGS)}")
    if len(set(legs)) != len(legs):
        raise ValueError("each leg may appear once")
    ordered = [leg for leg in LEGS if leg in legs]
    return ["t", *(f"{s}_{leg}" for leg in ordered for s in leg_signals(n, tail))]


def parse_columns(header: Sequence[str]) -> tuple[int, list[str]]:
    """(n, legs) of a recording header; RecordingError unless it is exactly `columns()`."""
    header = list(header)
    if not header or header[0] != "t":
        raise RecordingError("not a recording header: the first column must be 't'")
    legs = [leg for leg in LEGS if f"q_{leg}" in header]
    if not legs:
        raise RecordingError("not a recording header: it needs q_right and/or q_left columns")
    n = sum(1 for h in header if h.startswith("alpha") and h.endswith(f"_{legs[0]}")) - 1
    if n < 0:
        raise RecordingError(f"not a recording header: no alpha0_{legs[0]} column")
    expected = columns(n, legs)
    if header == columns(n, legs, _SIGNALS_TAIL_V1):
        return n, legs  # format 1: read_recording adds tau_actual as NaN
    if header != expected:
        missing = [c for c in expected if c not in header]
        extra = [c for c in header if c not in expected]
        detail = []
        if missing:
            detail.append("missing " + ", ".join(missing))
        if extra:
            detail.append("unexpected " + ", ".join(extra))
        if not detail:
            detail.append("columns out of order")
        raise RecordingError(f"not a recording header (N={n}): {'; '.join(detail)}")
    return n, legs


def is_compressed(path: str | Path) -> bool:
    """A recording whose name ends in .gz is written and read as gzip."""
    return Path(path).suffix.lower() == ".gz"


def sidecar_path(csv_path: str | Path) -> Path:
    """REC.csv (or REC.csv.gz) -> REC.meta.json (kept apart from a metrics REC.json)."""
    p = Path(csv_path)
    if is_compressed(p):
        p = p.with_suffix("")
    return p.with_name(p.stem + ".meta.json")


def trace_path(csv_path: str | Path) -> Path:
    """REC.csv (or REC.csv.gz) -> REC.blf: the recording's CAN trace, when the master
    traces (controller/canopen/trace.py)."""
    p = Path(csv_path)
    if is_compressed(p):
        p = p.with_suffix("")
    return p.with_name(p.stem + ".blf")
