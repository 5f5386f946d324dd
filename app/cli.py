"""The `exoassist` command line: control and clinician software for a hip exoskeleton.

Each subcommand lives in its own module under app/commands/ (see its __init__ for what
a module offers). Only the chosen command is imported, so `exoassist replay` does not
pay for FastAPI or viser. This module gives every command the same frame: the common
flags it honours, logging on stderr (`-v`, `-q`), one error format
(`exoassist CMD: error: ...`), and SIGINT/SIGTERM turned into a clean stop that exits
128 + the signal's number (130, 143), as a shell reports it.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Any

from app.commands import CommandError, Interrupted
from controller.config import ConfigError, Params, load_params
from controller.recording import software_version

COMMANDS = {
    "serve": ("app.commands.serve", "control loop + HTTP API + live dashboard"),
    "run": ("app.commands.run", "headless run against the simulator or real drives"),
    "replay": ("app.commands.replay", "feed recorded hip angles through the estimator"),
    "tune": ("app.commands.tune", "search learning gains on synthetic gait"),
    "report": ("app.commands.report", "draw a recording like the paper's figures"),
    "export": ("app.commands.export", "export a recording as MCAP (Foxglove, PlotJuggler)"),
    "evaluate": ("app.commands.evaluate", "objective measures: passive, transparent, assisted"),
    "optimise": ("app.commands.optimise", "optimise the assistance per subject, in the loop"),
    "drives": ("app.commands.drives", "scan the CAN bus: each drive checked against the config"),
    "replay-can": ("app.commands.replay_can", "replay a CAN trace through the master's decoding"),
}
COMMON_FLAGS = ("config", "set", "hardware")  # what a command honours unless it says
log = logging.getLogger("exoassist")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each flag's default after its help, unless there is nothing to show
    (no default, a switch that is off, an empty list) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        default = action.default
        if default is None or default is False or default == [] or "default" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


def _common(parser: argparse.ArgumentParser, flags: tuple[str, ...]) -> None:
    if "config" in flags:
        parser.add_argument(
            "--config",
            default=None,
            metavar="PATH",
            help="TOML config (default: the configs/default.toml shipped with exoassist)",
        )
    if "set" in flags:
        parser.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="SECTION.KEY=VALUE",
            help="override a config value (repeatable)",
        )
    if "hardware" in flags:
        parser.add_argument(
            "--hardware",
            choices=("sim", "can"),
            default=None,
            help="simulated drives or real ones on CAN (default: the config's hardware.kind)",
        )
    noise = parser.add_mutually_exclusive_group()
    noise.add_argument(
        "-v",
        "--verbose",
        action="count",
        default=0,
        help="more messages on stderr (-vv: the libraries' too)",
    )
    noise.add_argument(
        "-q", "--quiet", action="store_true", help="only warnings and errors on stderr"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="exoassist", description=__doc__.splitlines()[0], formatter_class=HelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"exoassist {software_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


class _Prefixed(logging.Formatter):
    """`exoassist CMD: message`; warnings and errors say so, as the error format does."""

    def __init__(self, prog: str) -> None:
        super().__init__()
        self.prog = prog

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        if record.levelno >= logging.WARNING:
            text = f"{record.levelname.lower()}: {text}"
        return f"{self.prog}: {text}"


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever sys.stderr is when a message comes: a progress bar on the
    terminal puts its own there, which prints the message above the bar."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass  # StreamHandler.__init__ sets it


@contextmanager
def _logging(prog: str, verbose: int, quiet: bool) -> Iterator[None]:
    """Our messages (the `exoassist` loggers) at INFO, DEBUG with -v, WARNING with -q;
    the libraries' at WARNING, or DEBUG with -vv. Removed again on the way out, so that
    calls of main() in one process do not pile up handlers."""
    handler = _StderrHandler()
    handler.setFormatter(_Prefixed(prog))
    root = logging.getLogger()
    saved = (root.level, log.level)
    root.addHandler(handler)
    root.setLevel(logging.DEBUG if verbose >= 2 else logging.WARNING)
    log.setLevel(logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(saved[0])
        log.setLevel(saved[1])


@contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP raise Interrupted in the main thread, once.

    The SIGINT handler is installed explicitly: a shell that starts a command in the
    background (`exoassist run ... &` from a script) starts it with SIGINT ignored, and
    Python keeps it ignored. A second signal while the first one's clean-up runs is
    logged and ignored, so that the drives are disabled before the process ends.
    """
    if not _in_main_thread():
        yield
        return
    stopping: list[int] = []

    def handler(signum: int, frame: FrameType | None) -> None:
        if stopping:
            log.warning("%s: already stopping", signal.Signals(signum).name)
            return
        stopping.append(signum)
        raise Interrupted(signum)

    saved = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    # a closed terminal or a dropped ssh session (SIGHUP) stops as cleanly, unless the
    # command was started to outlive it (nohup: SIGHUP ignored, and kept so)
    if signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
        saved[signal.SIGHUP] = signal.signal(signal.SIGHUP, handler)
    try:
        yield
    finally:
        for sig, old in saved.items():
            signal.signal(sig, old)


def _in_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        try:
            build_parser().parse_args(argv)  # prints usage, help or the version
        except SystemExit as exc:
            return int(exc.code or 0)
        return 2
    name = argv[0]
    prog = f"exoassist {name}"
    module = importlib.import_module(COMMANDS[name][0])
    flags: tuple[str, ...] = getattr(module, "COMMON_FLAGS", COMMON_FLAGS)
    parser = argparse.ArgumentParser(
        prog=prog, description=COMMANDS[name][1], formatter_class=HelpFormatter
    )
    _common(parser, flags)
    module.add_arguments(parser)
    try:
        args = parser.parse_args(argv[1:])
    except SystemExit as exc:
        return int(exc.code or 0)
    with _logging(prog, args.verbose, args.quiet):
        try:
            with _stop_on_signals():
                return int(module.run(args, _params(args)))
        except (ConfigError, CommandError) as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return exc.code if isinstance(exc, CommandError) else 2
        except Interrupted as exc:
            return exc.exit_code
        except KeyboardInterrupt:  # main() called from another thread: no handler of ours
            return 128 + signal.SIGINT


def _params(args: argparse.Namespace) -> Params:
    overrides: list[str] = list(getattr(args, "overrides", []))
    if getattr(args, "hardware", None):
        overrides.append(f"hardware.kind={args.hardware}")
    if not hasattr(args, "config"):
        return Params()  # a command that reads no config (report, export)
    return load_params(args.config, overrides)


if __name__ == "__main__":
    sys.exit(main())
