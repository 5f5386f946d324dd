"""Export a recording (CSV or CSV.gz + sidecar) as MCAP for Foxglove and PlotJuggler.

Layout of the file (profile "", JSON messages described by JSON Schema):

- `/leg/right`, `/leg/left` (schema `exoassist.LegCycle`): one message per control
  cycle with `timestamp` {sec, nsec} (wall clock), `t` (the CSV's controller time) and the
  recording's signals without the leg suffix: `q`, `q_motor`, `qhat`, `qpred`, `p`, `w`,
  `omega`, `alpha` (array alpha0 … alphaN), `tau_t`, `tau_a`, `tau`, `tau_actual`,
  `assist` (bool).
  Non-finite values (a NaN from lost feedback) are written as null.
- `/events` (schema `exoassist.Event`): parameter changes (`kind` "change", `key`,
  `old`, `new`, `source`) and faults (`kind` "fault", `fault` = the fault kind,
  `message`) from the sidecar, at their controller time.
- `/log` (schema `foxglove.Log`, Foxglove's own): the same events as one line of text
  each (`message`), faults at level ERROR (4), changes at INFO (2), `name` "exoassist",
  so that Foxglove's Log panel lists them without any set-up.
- metadata records `recording` (subject, start time, software version, format,
  complete, source CSV) and `config` (one entry per section, JSON text).

Log and publish times (ns) are the recording's start (sidecar `start_wall`, else the
CSV's modification time minus its duration) plus `t - t_first`, t_first being the first
row's t; events use the same clock. Chunks are zstd-compressed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from controller.recording import (
    FILE_MODE,
    RecordingError,
    leg_signals,
    read_recording,
    sidecar_path,
    software_version,
    temp_prefix,
)
from controller.recording.files import check_output_paths
from controller.recording.reader import T_LIMIT, require_rows

LEG_TOPIC = "/leg/{leg}"
EVENTS_TOPIC = "/events"
LOG_TOPIC = "/log"
LOG_INFO, LOG_ERROR = 2, 4  # foxglove.LogLevel
PROGRESS_ROWS = 2000  # rows between two calls of export_mcap's `progress`


def _number(description: str) -> dict[str, Any]:
    return {"type": ["number", "null"], "description": description}


def leg_schema(n: int) -> dict[str, Any]:
    """JSON Schema of one leg's message for N oscillators."""
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "exoassist.LegCycle",
        "type": "object",
        "properties": {
            "timestamp": {
                "type": "object",
                "title": "time",
                "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
            },
            "t": _number("controller time, s (the CSV's t)"),
            "q": _number("hip angle, gear output (absolute encoder), rad"),
            "q_motor": _number("motor angle / gear ratio, rad"),
            "qhat": _number("oscillator estimate of q, rad"),
            "qpred": _number("estimate one horizon ahead, rad"),
            "p": _number("q - qhat, rad"),
            "w": _number("assistance weight w_A, 0..1"),
            "omega": _number("learned fundamental frequency, rad/s"),
            "alpha": {
                "type": "array",
                "items": {"type": ["number", "null"]},
                "minItems": n + 1,
                "maxItems": n + 1,
                "description": "alpha0 (offset) … alphaN (harmonic amplitudes), rad",
            },
            "tau_t": _number("transparency torque, Nm motor side"),
            "tau_a": _number("assistance torque K_A (qpred - qhat), Nm motor side"),
            "tau": _number("commanded torque (saturated), Nm motor side"),
            "tau_actual": _number("torque the drive reported (0x6077), Nm motor side"),
            "assist": {"type": "boolean", "description": "assistance toggle of the leg"},
        },
    }


EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "exoassist.Event",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "t": {"type": "number", "description": "controller time, s"},
        "kind": {"type": "string", "enum": ["change", "fault"]},
        "key": {"type": "string", "description": "changed parameter or command"},
        "old": {"description": "value before the change"},
        "new": {"description": "value after the change"},
        "source": {"type": "string", "description": "api, gui, cli, preset:<id>, …"},
        "fault": {"type": "string", "description": "fault kind"},
        "message": {"type": "string"},
    },
}


# Foxglove's well-known log message: the name and fields are what its Log panel looks for
LOG_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.Log",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
        },
        "level": {
            "title": "foxglove.LogLevel",
            "oneOf": [
                {"title": title, "const": k}
                for k, title in enumerate(["UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"])
            ],
        },
        "message": {"type": "string"},
        "name": {"type": "string", "description": "the component that logged it"},
        "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0},
    },
}


def log_line(ev: dict[str, Any]) -> tuple[int, str]:
    """An event of /events as a foxglove.Log level and message."""
    if ev["kind"] == "fault":
        return LOG_ERROR, f"fault {ev['fault']}: {ev['message']}"
    return LOG_INFO, f"{ev['key']}: {ev['old']!r} -> {ev['new']!r} (by {ev['source']})"


def _message_template(n: int) -> str:
    """printf template of one leg message: the hot path writes ~10^5 of them."""
    scalars = ["q", "q_motor", "qhat", "qpred", "p", "w", "omega"]
    tail = ["tau_t", "tau_a", "tau", "tau_actual"]
    body = ",".join(f'"{k}":%r' for k in scalars)
    alpha = ",".join(["%r"] * (n + 1))
    body2 = ",".join(f'"{k}":%r' for k in tail)
    return (
        '{"timestamp":{"sec":%d,"nsec":%d},"t":%r,'
        + body
        + ',"alpha":['
        + alpha
        + "],"
        + body2
        + ',"assist":%s}'
    )


def _clean(x: float) -> float | None:
    return x if math.isfinite(x) else None


# start_wall beyond this (the year 2096) is no start of a session; it also keeps the log
# times (start + up to 2 T_LIMIT of t, in ns) within numpy's int64
MAX_START_WALL = 4e9


def _start_ns(csv_path: Path, meta: dict[str, Any], t: np.ndarray) -> int:
    start = meta.get("start_wall")
    if isinstance(start, (int, float)) and not isinstance(start, bool):
        if not (0 < start <= MAX_START_WALL):  # NaN fails too
            raise RecordingError(
                f"{sidecar_path(csv_path)}: start_wall {start!r} is not a Unix time "
                f"(0 to {MAX_START_WALL:g} s)"
            )
        return round(start * 1e9)
    duration = float(t[-1] - t[0]) if len(t) else 0.0
    # MCAP's times are unsigned: a duration longer than the file's age starts at 0
    return max(0, round((csv_path.stat().st_mtime - duration) * 1e9))


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def export_mcap(
    csv_path: str | Path,
    out_path: str | Path,
    progress: Callable[[int], None] | None = None,
    on_read: Callable[[int], None] | None = None,
) -> Path:
    """Write `out_path` (.mcap) from the recording at `csv_path`; atomic (temp + rename).

    on_read(rows) is called once the recording is read, progress(rows) as rows are
    written (every PROGRESS_ROWS): a caller's progress bar. Raises RecordingError (a
    ValueError) for an unreadable recording, ValueError for an unusable output path."""
    csv_path, out_path = Path(csv_path), Path(out_path)
    if out_path.suffix.lower() != ".mcap":
        raise ValueError(f"{out_path}: an MCAP file must end in .mcap")
    check_output_paths([out_path], [csv_path])  # an OutputPathError is a ValueError
    data, meta = read_recording(csv_path)
    require_rows(csv_path, data["t"])
    if on_read is not None:
        on_read(len(data["t"]))
    # the header's layout: read_recording checked that the sidecar's agrees
    n = int(meta["n"])
    legs = list(meta["legs"])
    t = data["t"]
    t_first = float(t[0]) if len(t) else 0.0
    # wall clock of the first row minus t_first: wall(t) = origin + t, in integer ns
    origin_ns = _start_ns(csv_path, meta, t) - round(t_first * 1e9)
    rel_ns = np.rint(t * 1e9).astype(np.int64)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(out_path), suffix=".tmp", dir=out_path.parent)
    try:
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            _write(f, data, meta, csv_path, n, legs, origin_ns, rel_ns, progress)
        os.replace(tmp, out_path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return out_path


def _write(
    f: Any,
    data: dict[str, np.ndarray],
    meta: dict[str, Any],
    csv_path: Path,
    n: int,
    legs: list[str],
    t0_ns: int,
    rel_ns: np.ndarray,
    progress: Callable[[int], None] | None = None,
) -> None:
    w = Writer(f, compression=CompressionType.ZSTD)
    w.start(profile="", library=f"exoassist {software_version()}")
    leg_sid = w.register_schema(
        "exoassist.LegCycle", "jsonschema", json.dumps(leg_schema(n)).encode()
    )
    ev_sid = w.register_schema("exoassist.Event", "jsonschema", json.dumps(EVENT_SCHEMA).encode())
    channels = {
        leg: w.register_channel(LEG_TOPIC.format(leg=leg), "json", leg_sid, {"leg": leg})
        for leg in legs
    }
    ev_ch = w.register_channel(EVENTS_TOPIC, "json", ev_sid, {})
    log_sid = w.register_schema("foxglove.Log", "jsonschema", json.dumps(LOG_SCHEMA).encode())
    log_ch = w.register_channel(LOG_TOPIC, "json", log_sid, {})
    event_channels = (ev_ch, log_ch)
    template = _message_template(n)
    names = [*leg_signals(n)]
    t = data["t"]
    abs_ns = (rel_ns + t0_ns).tolist()
    t_list = t.tolist()
    per_leg = {}
    for leg in legs:
        cols = [data[f"{name}_{leg}"] for name in names]
        block = np.column_stack(cols)
        finite = np.isfinite(block).all(axis=1)
        per_leg[leg] = (block.tolist(), finite.tolist())
    events = _events(meta)
    ei = 0
    for k, ns in enumerate(abs_ns):
        while ei < len(events) and events[ei][0] <= t_list[k]:
            _add_event(w, event_channels, events[ei][1], t0_ns)
            ei += 1
        sec, nsec = divmod(ns, 1_000_000_000)
        for leg in legs:
            rows, finite = per_leg[leg]
            row = rows[k]
            if finite[k]:
                text = template % (sec, nsec, t_list[k], *row[:-1], "true" if row[-1] else "false")
            else:
                text = _slow_message(sec, nsec, t_list[k], row, n)
            w.add_message(
                channels[leg], log_time=ns, data=text.encode(), publish_time=ns, sequence=k
            )
        if progress is not None and k % PROGRESS_ROWS == PROGRESS_ROWS - 1:
            progress(PROGRESS_ROWS)
    for _, ev in events[ei:]:
        _add_event(w, event_channels, ev, t0_ns)
    w.add_metadata(
        "recording",
        {
            "format": str(meta.get("format", "")),
            "subject": str(meta.get("subject") or ""),
            "start_time": str(meta.get("start_time") or ""),
            "software_version": str(meta.get("software_version") or ""),
            "complete": str(meta.get("complete")),
            "source_csv": csv_path.name,
        },
    )
    config = meta.get("config")
    if isinstance(config, dict):
        w.add_metadata("config", {str(k): json.dumps(v) for k, v in config.items()})
    w.finish()


def _slow_message(sec: int, nsec: int, t: float, row: list[float], n: int) -> str:
    vals = [_clean(x) for x in row]
    keys_head = ["q", "q_motor", "qhat", "qpred", "p", "w", "omega"]
    msg: dict[str, Any] = {"timestamp": {"sec": sec, "nsec": nsec}, "t": _clean(t)}
    msg.update(zip(keys_head, vals[:7], strict=True))
    msg["alpha"] = vals[7 : 8 + n]
    msg.update(zip(["tau_t", "tau_a", "tau", "tau_actual"], vals[8 + n : 12 + n], strict=True))
    msg["assist"] = bool(row[-1]) if math.isfinite(row[-1]) else False
    return json.dumps(msg, allow_nan=False)


def _event_time(entry: Any) -> bool:
    """Whether a sidecar's change or fault has a usable controller time (one that is
    not is skipped, like an entry that is not an object: it cannot be placed)."""
    if not isinstance(entry, dict):
        return False
    t = entry.get("t")
    return isinstance(t, (int, float)) and not isinstance(t, bool) and abs(t) <= T_LIMIT


def _events(meta: dict[str, Any]) -> list[tuple[float, dict[str, Any]]]:
    out: list[tuple[float, dict[str, Any]]] = []
    changes, faults = meta.get("changes"), meta.get("faults")
    for c in changes if isinstance(changes, list) else []:
        if _event_time(c):
            out.append(
                (
                    float(c["t"]),
                    {
                        "t": float(c["t"]),
                        "kind": "change",
                        "key": str(c.get("key", "")),
                        "old": c.get("old"),
                        "new": c.get("new"),
                        "source": str(c.get("source", "")),
                    },
                )
            )
    for fl in faults if isinstance(faults, list) else []:
        if _event_time(fl):
            out.append(
                (
                    float(fl["t"]),
                    {
                        "t": float(fl["t"]),
                        "kind": "fault",
                        "fault": str(fl.get("kind", "")),
                        "message": str(fl.get("message", "")),
                    },
                )
            )
    out.sort(key=lambda e: e[0])
    return out


def _add_event(w: Writer, channels: tuple[int, int], ev: dict[str, Any], t0_ns: int) -> None:
    """One event on /events (structured) and on /log (a line for Foxglove's Log panel)."""
    ns = max(0, t0_ns + round(ev["t"] * 1e9))  # MCAP's times are unsigned
    events, log = channels
    body = {"timestamp": _stamp(ns), **ev}
    w.add_message(events, log_time=ns, data=json.dumps(body, default=str).encode(), publish_time=ns)
    level, message = log_line(ev)
    line = {"timestamp": _stamp(ns), "level": level, "message": message, "name": "exoassist"}
    w.add_message(log, log_time=ns, data=json.dumps(line, default=str).encode(), publish_time=ns)


def main(argv: list[str] | None = None) -> int:
    """`python -m controller.mcap_export REC.csv OUT.mcap`"""
    import argparse
    import sys

    ap = argparse.ArgumentParser(prog="python -m controller.mcap_export", description=__doc__)
    ap.add_argument("recording", metavar="REC.csv")
    ap.add_argument("out", metavar="OUT.mcap")
    args = ap.parse_args(argv)
    try:
        path = export_mcap(args.recording, args.out)
    except ValueError as exc:
        print(f"mcap export: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"mcap export: error: cannot write: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
