"""`exoassist serve`: the control loop, the HTTP API and the live dashboard in one process.

The control loop runs in its own process (`--loop process`, the default:
figures in docs/dashboard.md) or as a thread of this one (`--loop thread`), on the
simulator by default or real drives with `--hardware can`; uvicorn serves the API and
the pages in the main thread; viser serves the dashboard from its own thread. If this
process dies, the control process notices the closed pipe and stops (zero torque,
drives disabled). Ctrl-C or SIGTERM stop uvicorn, then the dashboard,
then the loop, which sends zero torque and disables the drives; the same happens if any
part of the web side fails (the `finally` below), so the web side never leaves torque
applied. On real drives the heartbeat consumer (hardware.heartbeat_ms) also disables
them if this process dies outright.

Before anything starts, the data folder is locked (app/instance.py: one server per
folder; after a crash the next start comes up with assistance off) and the API's port
is bound (a port in use is found before any drive is brought up). The control process
watches the web side from its start: no assistance until the API's event loop first
beats, zero torque once a clean shutdown begins (controller/loop_process.py).

Everything binds to 127.0.0.1 unless told otherwise: `--host` for the API and pages,
`--gui-host` for the dashboard. Bound beyond loopback, either needs a token
(`--token-file`), and both then require it on every request but the health check. Both
answer only to their bound address, the loopback names and `--allowed-host` names, and
refuse state changes and sockets from other origins (app/security.py, docs/security.md).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import signal
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from app.commands import CommandError, Interrupted
from app.instance import DataDirInUse, InstanceLock
from controller.config import Params, without_assistance

log = logging.getLogger("exoassist.serve")
DEFAULT_SCENARIO = "speed-change"
# Browsing the pages alone starved a loop under the fair scheduler into overrun faults:
# real-time priority is the default wherever the system grants it.
DEFAULT_RT_PRIORITY = 50
WEB_NICE = -10  # the web side's nice value whenever the loop gets real-time priority
SCENARIO_PERIOD_S = 90.0  # the simulated user repeats the scenario every this many s
# s an idle HTTP connection stays open: longer than a script's client pools one (httpx:
# 5 s), so that the client drops it first. At uvicorn's default, also 5 s, a
# request sent on a pooled connection as the server closed it got a connection reset
# (browsers send such a request again; httpx does not)
KEEP_ALIVE_S = 75


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="API address (default loopback)")
    parser.add_argument("--port", type=int, default=8000, help="API port (0: any free port)")
    parser.add_argument("--gui-port", type=int, default=8080, help="dashboard (viser) port")
    parser.add_argument(
        "--gui-host",
        default="127.0.0.1",
        help="dashboard address (default loopback); beyond loopback it needs the token too",
    )
    parser.add_argument(
        "--allowed-host",
        action="append",
        default=[],
        metavar="NAME",
        help="a further Host name to answer to (the name or address clients use to reach "
        "this machine); repeatable. Others are refused (DNS rebinding)",
    )
    parser.add_argument("--no-gui", action="store_true", help="serve the API alone (headless)")
    parser.add_argument(
        "--data-dir", default=None, help="subjects, presets, trials (default: user data dir)"
    )
    parser.add_argument(
        "--token-file",
        default=None,
        metavar="PATH",
        help="file whose first line is the access token (required beyond loopback; "
        "or set EXOASSIST_TOKEN). Unlike --token it does not show in ps",
    )
    parser.add_argument(
        "--token",
        default=None,
        help="the access token on the command line (visible in ps: prefer --token-file)",
    )
    from controller.sim.exoskeleton import SCENARIOS

    parser.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        choices=SCENARIOS,
        help=f"simulated user's gait, repeated (default {DEFAULT_SCENARIO})",
    )
    parser.add_argument(
        "--loop",
        choices=("process", "thread"),
        default="process",
        help="run the control loop in its own process (default: the GIL of this one is "
        "shared with the web side, see docs/dashboard.md) or as a thread of this one",
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        metavar="1..99",
        help=f"SCHED_FIFO priority of the control loop (default {DEFAULT_RT_PRIORITY}, taken "
        "whenever the system allows it: Linux, root or CAP_SYS_NICE)",
    )
    parser.add_argument(
        "--no-rt",
        action="store_true",
        help="run the control loop under the default scheduler (it may then starve under load)",
    )
    parser.add_argument("--log-level", default="warning", help="uvicorn/viser log level")


def _data_dir(arg: str | None) -> Path:
    if arg:
        return Path(arg).expanduser()
    import platformdirs

    return Path(platformdirs.user_data_dir("exoassist", appauthor=False))


def _listen(host: str, port: int) -> socket.socket:
    """The API's listening socket (uvicorn serves on it), or CommandError if the port
    is taken: found before the control loop starts, not after."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(2048)  # uvicorn's default backlog
    except OSError as exc:
        sock.close()
        raise CommandError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    return sock


def run(args: argparse.Namespace, params: Params) -> int:
    import uvicorn

    from app.api import create_app
    from app.clinic import Clinic, Heartbeat
    from app.security import MAX_BODY, TrustPolicy, redact_queries_in_logs, resolve_token
    from app.storage import Store
    from controller.hardware import DriveError, HardwareError, build_controller
    from controller.loop_process import ControlProcessError

    if not args.no_gui:
        # imported before the control loop starts: viser's import takes the interpreter
        # for a second, which the startup beats (controller/loop_process.py) then share
        from app.dashboard import Dashboard

    logging.getLogger().setLevel(args.log_level.upper())  # the libraries' (app/cli.py)
    try:
        bound = [args.host] if args.no_gui else [args.host, args.gui_host]
        token = resolve_token(bound, args.token, args.token_file)
        allowed = tuple(args.allowed_host)
        gui_policy = TrustPolicy.for_bind(args.gui_host, allowed, token)
        TrustPolicy.for_bind(args.host, allowed, token)  # refuse a bad name before starting
    except ValueError as exc:
        raise CommandError(str(exc)) from None

    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise CommandError("--rt-priority must be within 1..99")
    rt_priority = _rt_priority(args)
    if rt_priority is not None:
        _raise_web_priority()
    can_cfg = params.hardware.can
    if params.hardware.kind == "can" and can_cfg.interface == "virtual":
        # python-can's in-process bus: nothing real is on it, the loop would find no drive
        raise CommandError(
            "--hardware can, but no real CAN interface is configured "
            f"(hardware.can.interface is 'virtual', channel {can_cfg.channel!r}); set one, "
            "e.g. --set hardware.can.interface=socketcan --set hardware.can.channel=can0"
        )
    # the folder first: another server on it would take its trials and its drives
    folder = _data_dir(args.data_dir)
    instance = InstanceLock(folder)
    try:
        instance.acquire()
    except (DataDirInUse, OSError) as exc:
        raise CommandError(str(exc)) from None
    try:
        # the API's port next, before any loop starts (and on real drives brings them up)
        listener = _listen(args.host, args.port)
    except CommandError:
        instance.abandon()
        raise
    after_crash = None
    if instance.crashed:
        after_crash = (
            f"the last server on this data folder did not stop cleanly (it left "
            f"'{instance.found}'): assistance started off on every leg"
        )
        log.warning(
            "the last server on %s did not stop cleanly: assistance starts off on every "
            "leg (switch it on again leg by leg)",
            folder,
        )
        params = without_assistance(params)
    try:
        store = Store(folder)
    except (OSError, sqlite3.Error) as exc:  # a folder it cannot write, a file in the way
        listener.close()
        instance.abandon()
        raise CommandError(f"cannot open the data folder {folder}: {exc}") from None
    hw = {"scenario": args.scenario, "duration": SCENARIO_PERIOD_S, "repeat": True}
    heartbeat: Heartbeat | None = None
    loop: Any = None
    try:
        if args.loop == "process":
            from controller.loop_process import ControlProcess

            # the web side beats from the API's event loop: watched from the start
            loop = ControlProcess(params, rt_priority=rt_priority, watch_web_side=True, **hw)
            # the control process watches this process's event loop; a loop thread lives
            # and hangs with this process, there is nothing to watch
            heartbeat = loop
        else:
            loop, _hardware = build_controller(params, rt_priority=rt_priority, **hw)
        loop.start()
        clinic = Clinic(loop, store, after_crash)  # recovers what a killed server left
    except (HardwareError, DriveError, ControlProcessError, OSError, sqlite3.Error) as exc:
        # one line, not a traceback; and no clean stop to record: a crash before this
        # start is still one for the next
        _abandon_start(loop, store, listener, instance)
        raise CommandError(str(exc)) from None
    except Interrupted:  # Ctrl-C, SIGTERM as it started (the lock said "running": a crash)
        _abandon_start(loop, store, listener, instance)
        raise
    dashboard = None
    exit_code = 0
    try:
        clinic.start()
        gui_url = None
        if not args.no_gui:
            # its refusal names the API's login page (a cookie is the host's, any port's)
            policy = dataclasses.replace(gui_policy, login_port=listener.getsockname()[1])
            dashboard = Dashboard(clinic, args.gui_host, args.gui_port, policy=policy)
            dashboard.start()
            gui_url = dashboard.url
        app = create_app(
            loop,
            store,
            token=token,
            gui_url=gui_url,
            clinic=clinic,
            heartbeat=heartbeat,
            host=args.host,
            allowed_hosts=allowed,
            sessions=gui_policy.sessions,  # one login for both ports: the cookie reaches both
        )
        config = uvicorn.Config(
            app,
            host=args.host,
            port=args.port,
            log_level=args.log_level,
            access_log=False,
            ws_max_size=MAX_BODY,  # nothing a client sends on the stream is that large
            timeout_keep_alive=KEEP_ALIVE_S,
        )
        redact_queries_in_logs()  # after the Config, which set uvicorn's logging up
        watched = heartbeat

        class Server(uvicorn.Server):
            """uvicorn's server, whose Ctrl-C / SIGTERM first stops the torque: the
            graceful shutdown after it (connections, the lifespan, the dashboard, the
            recording) takes a while, and any of it could hang."""

            def handle_exit(self, sig: int, frame: Any) -> None:
                if watched is not None:
                    watched.disarm()  # the control process e-stops (source "shutdown")
                super().handle_exit(sig, frame)
                # uvicorn raises the signals it caught again, the last first: the first
                # one names the exit (SIGTERM then Ctrl-C exited 130, not 143)
                captured = getattr(self, "_captured_signals", None)
                if isinstance(captured, list):
                    del captured[1:]

            @contextlib.contextmanager
            def capture_signals(self) -> Iterator[None]:
                """uvicorn's SIGINT and SIGTERM, and SIGHUP the same way where app/cli.py
                handles it (a closed terminal): uvicorn raises it again afterwards."""
                with super().capture_signals():
                    hup = signal.getsignal(signal.SIGHUP)
                    ours = callable(hup) and threading.current_thread() is threading.main_thread()
                    if ours:
                        signal.signal(signal.SIGHUP, self.handle_exit)
                    try:
                        yield
                    finally:
                        if ours:
                            signal.signal(signal.SIGHUP, hup)

        server = Server(config)
        threading.Thread(
            target=_announce, args=(server, args.host, gui_url, store), daemon=True
        ).start()
        # uvicorn handles Ctrl-C / SIGTERM itself, shuts down gracefully, then re-raises
        # the signal with the handler it found: app/cli.py's, which raises Interrupted,
        # so that we get here either way and exit 130 / 143 after the finally below.
        server.run(sockets=[listener])  # until Ctrl-C / SIGTERM
    except Interrupted as exc:
        exit_code = exc.exit_code
    except KeyboardInterrupt:  # run from a thread that got no handler of app/cli.py
        exit_code = 128 + signal.SIGINT
    finally:
        if dashboard is not None:
            dashboard.stop()
        clinic.close()  # stops a running recording, flushes the audit log
        down = clinic.control_down  # it ended by itself: nothing left to stop
        loop.close()  # zero torque, drives disabled, hardware released
        store.close()
        listener.close()
        instance.release()  # a clean stop: the next start is no restart after a crash
    if down is None:
        print("exoassist serve: stopped, drives disabled", flush=True)
    else:
        # a dead control process disabled nothing: say so, and what does it instead
        after = (
            "real drives disable themselves when its heartbeat stops (hardware.heartbeat_ms)"
            if params.hardware.kind == "can"
            else "the simulated drives ended with it"
        )
        print(f"exoassist serve: stopped; {down.split(';')[0]} before: {after}", flush=True)
    return exit_code


def _rt_priority(args: argparse.Namespace) -> int | None:
    """The loop's SCHED_FIFO priority: none with --no-rt; else --rt-priority or the
    default. Where the system refuses it the loop says so in /api/state and the
    dashboard (loop.scheduling "not applied: ...") and this warns at start."""
    if args.no_rt:
        return None
    from controller.realtime import fifo_permitted

    why_not = fifo_permitted()
    if why_not is not None:
        log.warning(
            "no real-time priority for the control loop (%s): it may starve under load; "
            "run as root or grant CAP_SYS_NICE",
            why_not,
        )
    return args.rt_priority or DEFAULT_RT_PRIORITY


def _raise_web_priority() -> None:
    """Nice WEB_NICE for this process and every thread it starts from here on.

    The control process watches this process's event loop (its heartbeat): on a loaded
    machine a web side at the default priority measured 100-170 ms without being
    scheduled while a browser started, enough to latch a false "web side silent" fault.
    A lower nice value gets it woken promptly; the loop itself stays above it (SCHED_FIFO).
    """
    try:
        os.setpriority(os.PRIO_PROCESS, 0, WEB_NICE)
    except (AttributeError, OSError) as exc:  # not Linux, or not permitted
        log.warning(
            "the web side keeps the default priority (%s); on a loaded machine its heartbeat "
            "may be late and stop the assistance",
            getattr(exc, "strerror", None) or exc,
        )


def _abandon_start(loop: Any, store: Any, listener: socket.socket, instance: InstanceLock) -> None:
    """A start that did not get to serve: whatever it opened closed (a bus, drives
    brought up halfway, the control process), the folder let go as it was found."""
    if loop is not None:
        loop.close()
    store.close()
    listener.close()
    instance.abandon()


def _announce(server: object, host: str, gui_url: str | None, store: object) -> None:
    """Print where to open everything once uvicorn listens (the port may have been 0)."""
    while not getattr(server, "started", False):
        if getattr(server, "should_exit", False):
            return
        time.sleep(0.05)
    try:
        port = server.servers[0].sockets[0].getsockname()[1]  # type: ignore[attr-defined]
    except (IndexError, OSError):  # stopped as it started: nothing to open
        return
    # every URL printed answers: a wildcard bind is reached through loopback here
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    base = f"http://{shown}:{port}"
    print(f"exoassist serve: pages     {base}/", flush=True)
    print(f"exoassist serve: API       {base}/api/health  reference: {base}/docs", flush=True)
    if gui_url:
        for wildcard in ("//0.0.0.0:", "//[::]:", "//:::"):
            gui_url = gui_url.replace(wildcard, "//127.0.0.1:")
        print(f"exoassist serve: dashboard {gui_url}", flush=True)
    print(f"exoassist serve: data      {store.data_dir}", flush=True)  # type: ignore[attr-defined]
    print("exoassist serve: ready (Ctrl-C to stop)", flush=True)
