"""`exoassist report REC.csv --out FIG.png` (SPEC section 4): a recording drawn like the
paper's figures (app/report.py). Bad input: a message on stderr, exit code 2, no figure."""

from __future__ import annotations

import argparse
import sys

from controller.config import Params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC.csv", help="a recording (SPEC section 5)")
    parser.add_argument("--out", required=True, metavar="FIG.png", help="figure (.png/.pdf/.svg)")
    parser.add_argument("--start", type=float, default=None, metavar="S", help="from t = S (s)")
    parser.add_argument("--end", type=float, default=None, metavar="S", help="up to t = S (s)")


def run(args: argparse.Namespace, params: Params) -> int:
    from app.report import draw_report  # matplotlib only when drawing

    try:
        path = draw_report(args.recording, args.out, args.start, args.end)
    except ValueError as exc:  # RecordingError is a ValueError
        print(f"exoassist report: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"exoassist report: error: cannot write the figure: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0
