"""`exoassist drives`: scan the CAN bus and report each drive, checked against the config.

    exoassist drives [--json] [--dcf FILE] [--listen S] [--nodes 1,2,5-9]

Per node: identity, NMT state (from its heartbeat), CiA 402 state, error register and
error history (EPOS4 texts), motor, sensor and gear configuration; then what disagrees
with the config (and with a vendor DCF, --dcf). Nothing is written to the drives.
With hardware.kind = "sim" and no interface given, it scans the simulator's own drives.
Exit 0 if every drive answers and agrees, 1 on any mismatch or error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from app.commands import CommandError
from controller.config import ConfigError, Params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="one JSON document on stdout")
    parser.add_argument("--dcf", type=Path, default=None, metavar="FILE",
                        help="also check the drives' values against this DCF/EDS")  # fmt: skip
    parser.add_argument("--listen", type=float, default=0.3, metavar="S",
                        help="seconds to listen for heartbeats and EMCYs first")  # fmt: skip
    parser.add_argument("--nodes", default="", metavar="LIST",
                        help="more node ids to probe, e.g. 3,5-9")  # fmt: skip


def _nodes(text: str) -> list[int]:
    out: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        lo, _, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise ConfigError(f"--nodes {text!r}: expected ids like 3,5-9") from None
        if not 1 <= first <= last <= 127:
            raise ConfigError(f"--nodes {text!r}: node ids are 1..127")
        out += range(first, last + 1)
    return out


def run(args: argparse.Namespace, params: Params) -> int:
    from controller.hardware import HardwareError, scan_drives

    nodes = _nodes(args.nodes)
    if not 0 <= args.listen <= 60:
        raise ConfigError("--listen must be within 0..60 s")
    try:
        reports = scan_drives(params, nodes=nodes, listen_s=args.listen, dcf=args.dcf)
    except HardwareError as exc:  # one line, not a traceback
        raise CommandError(str(exc)) from None
    ok = all(not r.problems for r in reports) and bool(reports)
    if args.json:
        json.dump({"ok": ok, "nodes": [r.as_dict() for r in reports]}, sys.stdout, indent=1)
        print()
    else:
        for r in reports:
            print(_text(r.as_dict()))
        print("ok" if ok else "drives: mismatch or error (see above)")
    return 0 if ok else 1


def _text(d: dict[str, Any]) -> str:
    who = f"node {d['node']}" + (f" ({d['joint']})" if d["joint"] else "")
    if not d["answers"]:
        return "\n".join([f"{who}: no answer", *(f"  ERROR {p}" for p in d["problems"])])
    ident = d["identity"]
    hexed = {k: f"0x{v:08X}" if isinstance(v, int) else v for k, v in ident.items()}
    lines = [
        f"{who}: {ident.get('device_name')!s}, vendor {hexed.get('vendor_id')}, product "
        f"{hexed.get('product_code')}, revision {hexed.get('revision_number')}, serial "
        f"{hexed.get('serial_number')}",
        f"  NMT {d['nmt_state'] or 'unknown (no heartbeat heard)'}; CiA 402 {d['state']} "
        f"(statusword {d['statusword']}), mode {d['mode_display']}",
        f"  errors: register {d['error_register_text']}, code {d['error_code']}; history: "
        + (", ".join(d["error_history"]) or "empty"),
    ]
    versions = [f"{k} {v}" for k, v in ident.items() if "version" in k]
    if versions:
        lines.append("  " + ", ".join(versions))
    c = d["configuration"]
    if c is not None:
        m, g = c["motor_data"], c["gear"]
        lines += [
            f"  motor: {c['motor_type']['name']}, rated torque {c['rated_torque_nm']:.4f} Nm, "
            f"nominal current {m['nominal_current_a']:.3f} A, torque constant "
            f"{m['torque_constant_nm_per_a']:.6f} Nm/A, {m['pole_pairs']} pole pairs",
            f"  sensors ({c['axis']['sensors_configuration']}): 1 {c['axis']['sensor_1']} "
            f"({c['motor_encoder']['counts_per_rev']} counts/turn), 2 {c['axis']['sensor_2']} "
            f"({c['output_encoder']['single_turn_bits']} single-turn bits, "
            f"{c['output_encoder']['counts_per_rev']} counts/turn), 3 {c['axis']['sensor_3']}",
            f"  gear: {g['numerator']}/{g['denominator']} = {g['ratio']:.4f}",
        ]
    lines += [f"  heard: {h}" for h in d["heard"]]
    lines += [f"  WARNING {w}" for w in d["warnings"]]
    lines += [f"  MISMATCH/ERROR {p}" for p in d["problems"]]
    return "\n".join(lines)
