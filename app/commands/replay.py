"""`exoassist replay IN.csv --out OUT.csv [--metrics OUT.json]` (SPEC section 4).

Feeds recorded hip angles through the controller's estimator and assistance law offline
(controller/replay.py) and writes the per-cycle recording (SPEC section 5, with its
sidecar OUT.meta.json) and, if asked, the metrics JSON. Bad input: a message on stderr,
exit code 2, no output file.
"""

from __future__ import annotations

import argparse
import json
import sys

from controller.config import Params
from controller.replay import ReplayInputError, replay_file


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", metavar="IN.csv", help="t (s), q_right and/or q_left (rad)")
    parser.add_argument("--out", required=True, metavar="OUT.csv", help="per-cycle recording")
    parser.add_argument("--metrics", default=None, metavar="OUT.json", help="metrics JSON")
    parser.add_argument("--quiet", action="store_true", help="do not print the metrics")


def run(args: argparse.Namespace, params: Params) -> int:
    try:
        metrics = replay_file(args.input, args.out, args.metrics, params)
    except ReplayInputError as exc:
        print(f"exoassist replay: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"exoassist replay: error: cannot write the output: {exc}", file=sys.stderr)
        return 1
    if not args.quiet:
        legs = ", ".join(
            f"{leg}: onset {m['onset_s']} s, rms est {_num(m['rms_est_deg'])}°, "
            f"rms pred {_num(m['rms_pred_deg'])}°, ω {_num(m['omega_final'])} rad/s"
            for leg, m in metrics["legs"].items()
        )
        print(
            f"replayed {metrics['samples']} samples at {metrics['rate_hz']:g} Hz "
            f"({metrics['duration']:.3f} s) -> {args.out}; {legs}"
        )
        if args.metrics is None:
            print(json.dumps(metrics, indent=2))
    return 0


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"
