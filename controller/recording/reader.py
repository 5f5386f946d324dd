"""Reading a recording back: header, gzip members, numbers, sidecar, checks."""

from __future__ import annotations

import json
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.recording.schema import (
    RecordingError,
    is_compressed,
    parse_columns,
    sidecar_path,
)

# |t| beyond this is not a controller time (31 years): it also keeps t in ns, plus the
# wall clock of the start, within the 64-bit integers MCAP and numpy count time in
T_LIMIT = 1e9
MIN_ROWS = 2  # what every command that reads a recording needs (a step of t)


def read_header(path: Path, *, complete: bool = False) -> tuple[list[str], bytes]:
    """The header's names and the bytes after it (decompressed for a .gz path).

    complete: the file was closed cleanly, so a compressed one that ends in a cut or
    damaged member is an error; otherwise that member is dropped, as after a crash."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise RecordingError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a folder, not a CSV file") from None
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read: {exc.strerror}") from None
    if is_compressed(path):
        data, problem = gunzip_members(data)
        if problem and (complete or not data):
            raise RecordingError(f"{path}: {problem}")
    if not data.strip():
        raise RecordingError(f"{path}: empty file")
    first, _, rest = data.partition(b"\n")
    return header_names(path, first), rest


def header_names(path: Path, line: bytes) -> list[str]:
    """The column names of a recording's header line (without its newline)."""
    try:
        return [h.strip().strip('"').strip() for h in line.decode("utf-8-sig").split(",")]
    except UnicodeDecodeError:
        raise RecordingError(f"{path}: the header is not text") from None


def gunzip_members(raw: bytes) -> tuple[bytes, str | None]:
    """The concatenated content of the complete gzip members at the start of `raw`, and
    what is wrong with the rest (None if nothing is left). A member that is cut short
    or does not decompress contributes nothing: its rows cannot be trusted."""
    out: list[bytes] = []
    rest = raw
    while rest:
        d = zlib.decompressobj(wbits=31)  # 31: a gzip header and trailer (CRC, length)
        try:
            chunk = d.decompress(rest)
        except zlib.error as exc:
            return b"".join(out), f"not gzip or damaged after {len(raw) - len(rest)} bytes: {exc}"
        if not d.eof:
            return b"".join(out), f"the last gzip member is cut short ({len(rest)} bytes)"
        out.append(chunk)
        rest = d.unused_data
    return b"".join(out), None


def load_numeric(
    path: str | Path,
    body: bytes,
    header: Sequence[str],
    usecols: Sequence[str],
    *,
    drop_partial_last: bool = False,
) -> dict[str, np.ndarray]:
    """Parse the CSV body (after the header) into float arrays for `usecols`.

    RecordingError on a non-numeric or missing cell, naming the line and column."""
    if drop_partial_last and body and not body.endswith(b"\n"):
        body = body[: body.rfind(b"\n") + 1]
    lines = body.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    idx = [list(header).index(c) for c in usecols]
    if not lines:
        return {c: np.zeros(0) for c in usecols}
    try:
        data = np.loadtxt(lines, delimiter=",", usecols=idx, ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise RecordingError(f"{path}: {_loadtxt_message(exc, header, lines, idx)}") from None
    return {c: data[:, k] for k, c in enumerate(usecols)}


def _loadtxt_message(
    exc: ValueError, header: Sequence[str], lines: list[bytes], idx: Sequence[int]
) -> str:
    """numpy's message, with the file's line number and column name where possible
    (only the columns in use, `idx`, have to be numbers)."""
    text = str(exc)
    ncol = len(header)
    for k, line in enumerate(lines):
        cells = line.split(b",")
        if len(cells) != ncol:
            return f"line {k + 2}: {len(cells)} cells, the header has {ncol}"
        for j in idx:
            name, cell = header[j], cells[j]
            try:
                float(cell)
            except ValueError:
                shown = cell.decode(errors="replace").strip()
                what = "an empty cell" if not shown else f"{shown!r} is not a number"
                return f"line {k + 2}, column {name}: {what}"
    return text


def cut_partial_last(path: str | Path, body: bytes, *, complete: bool) -> bytes:
    """`body` without a last line cut short (no newline after it). A recording that was
    not closed may end so after a crash: the line is dropped, as its last cell may be a
    number cut in the middle. A closed one was written in whole lines: an error."""
    if not body or body.endswith(b"\n"):
        return body
    start = body.rfind(b"\n") + 1
    if not body[start:].strip():
        return body[:start]
    if complete:
        line = body.count(b"\n") + 2  # the header is line 1
        raise RecordingError(
            f"{path}: line {line} is cut short (no end of line), "
            "but the sidecar says the recording was closed"
        )
    return body[:start]


def require_rows(path: str | Path, t: np.ndarray, minimum: int = MIN_ROWS) -> None:
    """RecordingError unless the recording has at least `minimum` data rows: the one
    message every command gives for a header-only (or one-row) file."""
    rows = len(t)
    if rows >= minimum:
        return
    what = "no data rows, only the header" if rows == 0 else f"{rows} data row"
    raise RecordingError(f"{path}: {what}; at least {minimum} are needed")


def check_time(path: str | Path, t: np.ndarray) -> None:
    """RecordingError, naming the line, for a `t` that is not a finite time within
    ±T_LIMIT s (NaN, inf, 1e300: nothing could be drawn or exported at such a time)."""
    bad = np.nonzero(~(np.abs(t) <= T_LIMIT))[0]  # NaN compares false: caught too
    if len(bad):
        k = int(bad[0])
        raise RecordingError(
            f"{path}: line {k + 2}, column t: {float(t[k])!r} is not a time "
            f"(finite, within ±{T_LIMIT:g} s)"
        )


def check_layout(path: str | Path, meta: Mapping[str, Any], n: int, legs: list[str]) -> None:
    """RecordingError if the sidecar's `n` or `legs` disagree with the header's: the
    header (the columns there are) is what the data is read by."""
    mp = sidecar_path(path)
    if "n" in meta and (type(meta["n"]) is not int or meta["n"] != n):
        raise RecordingError(
            f"{mp}: the sidecar's n {meta['n']!r} does not match the header's {n} "
            f"(alpha0 … alpha{n})"
        )
    if "legs" in meta and meta["legs"] != legs:
        raise RecordingError(
            f"{mp}: the sidecar's legs {meta['legs']!r} do not match the header's {legs}"
        )


def read_meta(csv_path: str | Path) -> dict[str, Any]:
    """The sidecar of a recording ({} if there is none); RecordingError if unreadable."""
    mp = sidecar_path(csv_path)
    if not mp.exists():
        return {}
    try:
        meta = json.loads(mp.read_text())
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{mp}: unreadable sidecar: {exc}") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{mp}: the sidecar must be a JSON object")
    return meta


def read_recording(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Columns of a recording by name (float arrays; `assist` as 0/1) and its sidecar.

    Validates the header against `columns()`, every cell (numbers only), `t` finite
    (check_time) and strictly increasing, and the sidecar's columns, n and legs if it
    has them (the returned meta's `n` and `legs` are the header's). A recording that was
    not closed (the sidecar says incomplete, or there is none) may end in a partial line
    after a crash: that line is dropped; in a closed one it is an error.
    """
    path = Path(path)
    meta = read_meta(path)
    header, body = read_header(path, complete=bool(meta.get("complete")))
    try:
        n, legs = parse_columns(header)
    except RecordingError as exc:
        raise RecordingError(f"{path}: {exc}") from None
    if meta.get("columns") not in (None, header):
        raise RecordingError(f"{path}: the header does not match the sidecar's columns")
    check_layout(path, meta, n, legs)
    body = cut_partial_last(path, body, complete=bool(meta.get("complete")))
    data = load_numeric(path, body, header, header)
    for leg in legs:  # a format-1 recording: the drive's torque was not recorded
        data.setdefault(f"tau_actual_{leg}", np.full(len(data["t"]), np.nan))
    t = data["t"]
    check_time(path, t)
    if len(t) > 1:
        dt = np.diff(t)
        bad = np.nonzero(~(dt > 0))[0]
        if len(bad):
            raise RecordingError(
                f"{path}: t is not strictly increasing at line {bad[0] + 3} "
                f"({float(t[bad[0]])!r} then {float(t[bad[0] + 1])!r})"
            )
    for leg in legs:
        a = data[f"assist_{leg}"]
        if len(a) and not np.isin(a, (0.0, 1.0)).all():
            raise RecordingError(f"{path}: assist_{leg} must be 0 or 1")
    # the header's layout (check_layout: the sidecar's, if it has one, is the same)
    meta = {**meta, "n": n, "legs": legs}
    return data, meta


def leg_view(data: Mapping[str, np.ndarray], leg: str) -> dict[str, np.ndarray]:
    """The columns of one leg without the suffix (q, qhat, …, alpha: 2-D array, …)."""
    suffix = f"_{leg}"
    out = {k[: -len(suffix)]: v for k, v in data.items() if k.endswith(suffix)}
    alphas = sorted(
        (k for k in out if k.startswith("alpha") and k[5:].isdigit()), key=lambda k: int(k[5:])
    )
    out["alpha"] = np.column_stack([out[k] for k in alphas]) if alphas else np.zeros((0, 0))
    return out
