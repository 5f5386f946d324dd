"""`exoassist replay-can`: a CAN trace fed through the master's decoding, offline.

    exoassist replay-can TRACE.blf [--config C] [--set K=V] [--out FEEDBACK.csv] [--json]

Reads the trace (hardware.can.trace, or a trial's REC.blf; any format python-can reads:
.blf, .asc, .log, .csv, ...) and replays it through the master of the config, which must
be the recorded run's (joints, node ids, control.rate_hz, hardware.kind, the safety
thresholds: give the same --config and --set). Prints what it saw: frames, SYNCs, per
node counts, foreign and malformed frames, and every fault with its SYNC, time and
reason, as the loop decided it (controller/canopen/replay.py). `--out` writes one row per
SYNC: the feedback (q, q_motor, tau_actual: the recording's column names), the
statusword and CiA 402 state, the torque command sent before it. Exit 0 for a clean
trace, 1 if it holds a fault (like `run`), 2 if it cannot be read or does not fit the
config.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from app.commands import CommandError
from controller.config import ConfigError, Params, hip_legs
from controller.recording import json_text

COMMON_FLAGS = ("config", "set", "hardware")  # the run's, to replay as it ran


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("trace", type=Path, metavar="TRACE", help="the CAN trace (.blf, .asc, …)")
    parser.add_argument(
        "--out", type=Path, default=None, metavar="FEEDBACK.csv",
        help="the replayed feedback and commands, one row per SYNC",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="the summary as one JSON document")


def run(args: argparse.Namespace, params: Params) -> int:
    from controller.canopen.errors import DriveError
    from controller.canopen.replay import TraceReadError, replay_trace

    if args.out is not None and not args.out.parent.is_dir():
        raise ConfigError(f"folder does not exist: {args.out.parent}")
    try:
        result = replay_trace(args.trace, params)
    except TraceReadError as exc:
        raise CommandError(str(exc)) from None
    except DriveError as exc:  # a config the master refuses (no joint, a node id twice)
        raise CommandError(f"the config: {exc}") from None
    if args.out is not None:
        _write_csv(args.out, result, params)
    summary = result.summary()
    if args.json:
        print(json_text(summary))
    else:
        _print(summary)
    if result.errors:
        return 2
    # a trace whose loop never ran (its bring-up stopped: an SDO abort, a silent drive)
    # is a failed run, as `run` said it was
    return 1 if result.faults or not summary["loop_cycles"] else 0


def columns(params: Params) -> tuple[list[str], list[tuple[str, str]]]:
    """The CSV's columns, and (joint name, column suffix) in their order: the hip legs
    with the recording's suffixes (q_right, ...), any other joint by its name."""
    present = [j for j in params.hardware.joints if j.present]
    by_side: dict[str, str] = {j.side: j.name for j in present if j.role == "hip"}
    joints = [(by_side[leg], leg) for leg in hip_legs(params)]
    joints += [(j.name, j.name) for j in present if j.role != "hip"]
    cols = ["sync", "time", "t"]
    for _, suffix in joints:
        cols += [f"{c}_{suffix}" for c in FEEDBACK_COLUMNS]
    return cols, joints


# per joint: the recording's q, q_motor, tau_actual, then what only the bus shows
FEEDBACK_COLUMNS = (
    "q", "q_motor", "tau_actual", "statusword", "state", "fresh", "controlword", "tau_command",
)  # fmt: skip


def _num(x: float | None) -> str:
    return "" if x is None or not math.isfinite(x) else repr(float(x))


def _write_csv(path: Path, result: Any, params: Params) -> None:
    from controller.recording import write_text_atomic

    cols, joints = columns(params)
    lines = [",".join(cols)]
    for row in result.rows:
        cells = [str(row.sync), repr(row.time), _num(row.t)]
        for name, _ in joints:
            fb, cmd = row.feedback.get(name), row.commands.get(name)
            if fb is None:
                cells += ["", "", "", "", "", "0"]
            else:
                cells += [_num(fb.q), _num(fb.q_motor), _num(fb.torque_actual),
                          str(fb.statusword), fb.state, "1" if fb.fresh else "0"]  # fmt: skip
            cells += ["", ""] if cmd is None else [str(cmd.controlword), _num(cmd.torque)]
        lines.append(",".join(cells))
    write_text_atomic(path, "\n".join(lines))


def _print(s: dict[str, Any]) -> None:
    out = sys.stdout
    print(f"{s['trace']}: {s['frames']} frames, {s['syncs']} SYNCs, "
          f"{s['loop_cycles']} of them loop cycles", file=out)  # fmt: skip
    for node, counts in s["nodes"].items():
        what = ", ".join(f"{k} {v}" for k, v in counts.items())
        print(f"  node {node}: {what}" if node != "0" else f"  host: {what}", file=out)
    if s["foreign_frames"] or s["malformed_frames"]:
        print(f"  foreign frames {s['foreign_frames']}, malformed {s['malformed_frames']}",
              file=out)  # fmt: skip
    if s["truncated"]:
        print(f"  the trace ends early ({s['truncated']}): replayed up to there", file=out)
    for e in s["errors"]:
        print(f"  error: {e}", file=out)
    for a in s["sdo_aborts"]:
        print(f"  SDO abort: {a}", file=out)
    if not s["loop_cycles"]:
        print("  the loop never ran: bring-up did not finish", file=out)
    if not s["faults"]:
        print("  no fault", file=out)
    for f in s["faults"]:
        t = "" if f["t"] is None else f", loop t {f['t']:.3f} s"
        print(f"  fault at SYNC {f['sync']} ({f['time']:.3f} s into the trace{t}): "
              f"{f['reason']}", file=out)  # fmt: skip
