"""`exoassist export REC.csv --out OUT.mcap`: a recording as MCAP for Foxglove/PlotJuggler."""

from __future__ import annotations

import argparse

from controller import mcap_export
from controller.config import Params


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("recording", metavar="REC.csv", help="a recording or replay CSV")
    parser.add_argument("--out", required=True, metavar="OUT.mcap")


def run(args: argparse.Namespace, params: Params) -> int:
    # the same checks, messages and exit codes as `python -m controller.mcap_export`
    return mcap_export.main([args.recording, args.out])
