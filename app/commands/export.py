"""`exoassist export REC.csv --out OUT.mcap`: a recording as MCAP for Foxglove/PlotJuggler."""

from __future__ import annotations

import argparse
import sys

from controller.config import Params
from controller.mcap_export import export_mcap


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC.csv", help="a recording or replay CSV")
    parser.add_argument("--out", required=True, metavar="OUT.mcap")


def run(args: argparse.Namespace, params: Params) -> int:
    try:
        path = export_mcap(args.recording, args.out)
    except ValueError as exc:
        print(f"exoassist export: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"exoassist export: error: cannot write: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {path}")
    return 0
