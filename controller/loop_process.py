"""The control loop in its own process, behind the same ControlInterface (docs/architecture.md).

Python's GIL makes a control thread share the interpreter with the web side: a JSON
encoding or a numpy call there holds it for hundreds of microseconds, and the 1 kHz
loop misses deadlines (bench figures in docs/control-loop.md). `ControlProcess` runs
the ControlLoop (and, in simulation, the virtual bus with the simulated drives) in a
child process:

- telemetry and the newest row: a SharedTelemetryRing in shared memory, read without
  asking the child
- everything else (parameter patches, commands, status, changes, recording): a request
  over a pipe, answered by a small server thread in the child that calls the loop's
  own thread-safe methods; errors (ConfigError, ...) come back and are raised here

If the parent dies, the pipe closes and the child stops the loop: zero torque, drives
disabled. If the parent hangs (stopped, deadlocked, its event loop blocked), the pipe
stays open: so the web side beats (`beat()`, every HEARTBEAT_PERIOD_S) into a shared
word the child's watchdog reads, and once it has beaten, silence beyond
`safety.web_timeout_s` switches assistance off, and `safety.web_fault_delay_s` more
latches a "web" fault: zero torque from the next cycle, until an explicit enable. A
web side that said it would beat (`watch_web_side`) is watched from the start: while it
starts, this process beats for it from a thread (which stops with the process, a
SIGSTOP included) for up to `safety.web_start_s`; no leg is assisted until the API's
own first beat, which switches on the legs the config assists. Its clean shutdown
(`disarm()`) stops the loop's torque at once (an e-stop by "shutdown"), before the
shutdown's own steps, any of which could hang. If
the child dies (a crash, a kill), a thread here sees its sentinel at once: `down_reason`
names the exit code or signal, every call raises ControlProcessGone with it, the
`on_exit` listeners run, and only an explicit `restart()` starts a new child. The code
above the interface does not change.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import math
import multiprocessing as mp
import multiprocessing.connection
import os
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from controller.config import Params, hip_legs, without_assistance
from controller.interface import ParamChange
from controller.loop import state_body, telemetry_columns
from controller.mailbox import APPLY_TIMEOUT_S
from controller.realtime import allowed_cpus, fifo_scheduling, loop_cpu, set_process_affinity
from controller.telemetry import SharedTelemetryRing, remove_stale_segments

REPLY_TIMEOUT_S = 5.0
# A request is run only if it reaches the child with this much of its caller's wait
# left: the loop takes a command within the mailbox's 2 s or drops it, and the answer
# then still comes in time. One that waited longer in the pipe (a stopped or stalled
# child) is not run: its caller gave up, or is about to, and said it failed (an enable
# reported as failed ran 7 s later, when a stopped child went on)
TAKE_MARGIN_S = APPLY_TIMEOUT_S + 0.5
STATUS_MAX_AGE_S = 0.02
START_TIMEOUT_S = 30.0
HEARTBEAT_PERIOD_S = 0.05  # how often the web side beats (app/api.py feeds it)
WATCHDOG_POLL_S = 0.01  # how often the child looks at the newest beat

# Methods the parent may call in the child (and nothing else).
_CALLS = frozenset(
    {
        "params", "update_params", "set_assist", "reset_oscillators", "estop", "enable",
        "status", "changes", "start_recording", "stop_recording", "faults",
    }
)  # fmt: skip


log = logging.getLogger("exoassist.control")


class ControlProcessError(RuntimeError):
    """The control process did not start or does not answer."""


class ControlProcessGone(ControlProcessError):
    """The control process has ended by itself (crash, kill); the message says how."""


def exit_description(exitcode: int | None) -> str:
    """'killed by SIGKILL', 'exited with code 1', ... for a child's exit code."""
    if exitcode is None:
        return "ended (exit status unknown)"
    if exitcode < 0:
        try:
            return f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"killed by signal {-exitcode}"
    return f"exited with code {exitcode}"


def _watch_web_side(
    loop: Any,
    beat: Any,
    api: Any,
    shutdown: Any,
    stop: threading.Event,
    held: dict[str, bool] | None,
) -> None:
    """Assistance off once the newest beat is older than safety.web_timeout_s; a "web"
    fault (zero torque, latched) after safety.web_fault_delay_s more.

    `held`: a web side that will beat (it beats from the start), whose loop was started
    with no leg assisted: until the API's first beat (`api` set) none is (assistance is
    switched off wherever it is switched on), and then the legs `held` marks are
    switched on, as configured (unless assistance was changed meanwhile). None: a parent
    that never beats (a bench): nothing is watched before a beat. Once `shutdown` is
    set, an e-stop (source "shutdown"), then nothing: a word of its own, which no beat
    writes (the beats go on through uvicorn's graceful shutdown). While the silence lasts
    the fault is held (ControlLoop.hold_fault): every enable is refused until the beats
    are back; the loop's supervisor keeps one entry per kind while latched."""
    assist_off = False  # this silence has switched assistance off already
    stopping = False
    pending = held  # the configured legs, until the API first beats
    while not stop.wait(WATCHDOG_POLL_S):
        if shutdown.value:
            if not stopping:
                stopping = True
                loop.shut_down("shutdown")
                loop.release_fault("web")  # no longer watched: the e-stop holds instead
            continue
        last = beat.value
        if pending is not None:
            if not api.value:
                _no_assistance_yet(loop)
            else:
                _assist_as_configured(loop, pending)
                pending = None
        if not last:
            continue
        silent_s = (time.monotonic_ns() - last) / 1e9
        s = loop.params().safety
        if silent_s <= s.web_timeout_s:
            assist_off = False
            loop.release_fault("web")  # beating again: an enable may clear the fault
            continue
        quiet = f"web side silent for {silent_s * 1000:.0f} ms"
        if silent_s > s.web_timeout_s + s.web_fault_delay_s:
            # held while the silence lasts: an enable meanwhile is refused (it used to
            # clear the fault, and torque flowed until the next poll tripped it again)
            loop.hold_fault(
                "web",
                f"{quiet} (safety.web_timeout_s + web_fault_delay_s = "
                f"{(s.web_timeout_s + s.web_fault_delay_s) * 1000:.0f} ms): zero torque",
            )
        elif not assist_off:
            assist_off = True
            legs = dict.fromkeys(loop.leg_order, False)
            try:
                # through the loop's one path, logged with its source like any change
                loop.update_params({"assistance": legs}, "watchdog")
            except Exception as exc:  # the loop does not take it: fault now instead
                loop.request_fault("web", f"{quiet}; assistance could not be switched off: {exc}")
            log.warning("%s: assistance off", quiet)


def _no_assistance_yet(loop: Any) -> None:
    """The API has not answered yet: whatever switched a leg's assistance on (the
    dashboard starts first), it is switched off again."""
    on = [leg for leg in loop.leg_order if getattr(loop.params().assistance, leg)]
    if on:
        try:
            loop.update_params({"assistance": dict.fromkeys(on, False)}, "watchdog")
        except Exception as exc:  # the loop does not take it: fault now instead
            loop.request_fault("web", f"assistance could not be switched off: {exc}")
        log.warning("the API has not answered yet: assistance off (%s)", ", ".join(on))


def _assist_as_configured(loop: Any, held: dict[str, bool]) -> None:
    """The API answers: the legs the config assists are switched on (source "start"),
    unless assistance was switched on meanwhile (the clinician's choice stands)."""
    on = {leg: True for leg, v in held.items() if v}
    if on and not any(getattr(loop.params().assistance, leg) for leg in held):
        with contextlib.suppress(Exception):  # refused: it stays off, which is safe
            loop.update_params({"assistance": on}, "start")


def _child_main(
    params: Params,
    hw_kwargs: dict[str, Any],
    rt_priority: int | None,
    shm_name: str,
    capacity: int,
    conn: Any,
    cpu: int | None = None,
    beat: Any = None,
    api: Any = None,
    shutdown: Any = None,
    watch_from_start: bool = False,
    parent_pid: int | None = None,
) -> None:
    import signal

    from controller.hardware import build_controller

    # first, so that every thread started below inherits it
    setting = params.control.cpu
    if cpu is not None:
        cpu_status = set_process_affinity({cpu})
    elif isinstance(setting, int):
        cpu_status = f"any (control.cpu {setting}: not a CPU this process may use)"
    else:
        cpu_status = "any"

    closing = threading.Event()  # the finally below runs: nothing may cut it short

    def _terminate(signum: int, frame: object) -> None:
        if not closing.is_set():
            raise SystemExit(0)  # through the finally below: the drives get disabled

    signal.signal(signal.SIGTERM, _terminate)
    if parent_pid is not None:
        # A parent killed while this process starts (seconds: the interpreter, the
        # imports, the hardware) would leave it to bring the drives up and run the loop
        # with nobody to command or watch it, alongside the next serve on the folder
        # its parent held: an orphan stops before it starts the loop, or at once
        threading.Thread(
            target=_stop_when_orphaned, args=(parent_pid,), name="orphan-watch", daemon=True
        ).start()
    # Ctrl-C in a terminal reaches the whole process group: the parent decides the
    # shutdown order (recording, web side, then this loop), so the child ignores it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # a closed terminal, the same way
    if rt_priority:
        # Every thread of this process may hold the GIL the loop thread waits for: if a
        # normal-priority one were preempted while holding it, the real-time loop would
        # wait for it (priority inversion). So this thread, and the threads it starts
        # (the recorder's flusher), run SCHED_FIFO just below the loop (for good: the
        # process ends with them).
        fifo_scheduling(max(1, rt_priority - 1)).__enter__()
    ring = SharedTelemetryRing.attach(shm_name, telemetry_columns(params), capacity)
    # a web side that will beat: the loop starts with no leg assisted, and the legs the
    # config assists are switched on at its first beat (_watch_web_side)
    held = {leg: bool(getattr(params.assistance, leg)) for leg in hip_legs(params)}
    try:
        loop, _hw = build_controller(
            without_assistance(params) if watch_from_start else params,
            rt_priority=rt_priority, own_interpreter=True, **hw_kwargs,
        )  # fmt: skip
    except BaseException as exc:
        with contextlib.suppress(OSError):  # an orphan's parent reads nothing
            conn.send((0, "err", exc))
        ring.close()
        return
    loop.telemetry_ring = ring
    loop.cpu_status = cpu_status
    watchdog_stop = threading.Event()

    def shutting_down() -> bool:
        return shutdown is not None and bool(shutdown.value)

    try:
        # a child started after the shutdown began (a restart in flight at SIGTERM)
        # never brings the drives up: started first, it commanded torque for ~0.1 s
        if parent_pid is not None and os.getppid() != parent_pid:
            return  # orphaned while it started: the loop is never started
        if not shutting_down():
            loop.start()
        if shutting_down():  # before the start, or while it ran
            loop.shut_down("shutdown")
        if beat is not None:
            threading.Thread(
                target=_watch_web_side,
                args=(loop, beat, api, shutdown, watchdog_stop,
                      held if watch_from_start else None),
                name="web-watchdog", daemon=True,
            ).start()  # fmt: skip
        conn.send((0, "ok", None))
        while True:
            try:
                seq, method, args, deadline = conn.recv()
            except (EOFError, OSError):
                break  # the parent is gone: stop, zero torque, drives disabled
            if method == "close":
                break
            late = time.monotonic() - (deadline - TAKE_MARGIN_S)
            if late > 0.0:
                why = f"{method} reached the control process {late:.1f} s too late: not run"
                conn.send((seq, "err", ControlProcessError(why)))
                continue
            try:
                if method == "enable" and shutting_down():
                    loop.shut_down("shutdown")  # before the watchdog's next poll: refused
                if method == "faults":
                    result = loop.faults
                elif method in _CALLS:
                    result = getattr(loop, method)(*args)
                else:
                    raise AttributeError(f"not a control call: {method}")
                conn.send((seq, "ok", result))
            except (SystemExit, KeyboardInterrupt):
                raise  # SIGTERM (_terminate) during a request: through the finally below
            except BaseException as exc:  # sent back, raised in the parent
                try:
                    conn.send((seq, "err", exc))
                except Exception:
                    conn.send((seq, "err", RuntimeError(repr(exc))))
    finally:
        closing.set()
        watchdog_stop.set()
        loop.close()
        ring.close()
        with contextlib.suppress(Exception):
            conn.send((-1, "ok", "closed"))


ORPHAN_POLL_S = 0.05


def _stop_when_orphaned(parent_pid: int) -> None:
    """SIGTERM to this process once its parent is gone (re-parented: another parent
    pid), through the same path as the parent's own SIGTERM."""
    import signal

    while os.getppid() == parent_pid:
        time.sleep(ORPHAN_POLL_S)
    os.kill(os.getpid(), signal.SIGTERM)


def _start_resource_tracker() -> None:
    """multiprocessing's resource tracker (it unlinks the telemetry segment of a process
    that dies) starts with SIGHUP ignored: it is in the terminal's process group, and a
    closed terminal killed it, so the clean stop that followed printed its traceback."""
    from multiprocessing import resource_tracker

    if threading.current_thread() is not threading.main_thread():
        resource_tracker.ensure_running()  # a restart: it runs already
        return
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:
        resource_tracker.ensure_running()
    finally:
        signal.signal(signal.SIGHUP, old)


class ControlProcess:
    """ControlInterface for a ControlLoop running in a child process."""

    def __init__(
        self,
        params: Params,
        *,
        rt_priority: int | None = None,
        telemetry_capacity: int = 8192,
        watch_web_side: bool = False,
        **hw_kwargs: Any,
    ) -> None:
        """`watch_web_side`: a web side will beat (`beat()`); it is watched from the start
        (the module's docstring)."""
        self._params = params
        self._watch_from_start = watch_web_side
        self._hw_kwargs = hw_kwargs
        self._rt_priority = rt_priority
        self._capacity = telemetry_capacity
        self.telemetry_ring: SharedTelemetryRing | None = None
        self._proc: Any = None
        self._conn: Any = None
        self._lock = threading.Lock()
        self._seq = 0
        self._status_cache: tuple[float, dict[str, Any]] | None = None
        # bumped by every call that changes what status() reports: a status read that
        # began before such a call is not cached (see _status)
        self._status_epoch = 0
        self._status_lock = threading.Lock()  # the epoch's check and the cache's store
        self.leg_cols: list[str] = []
        self.leg_order = hip_legs(params)
        self.cpu: int | None = None  # the CPU the loop has to itself, if any
        self._parent_cpus: set[int] | None = None  # this process's, while it keeps off it
        # the web side's heartbeat: CLOCK_MONOTONIC ns of the newest beat, 0 = not watched.
        # A RawValue lives in an unlinked file shared by descriptor: nothing to leak.
        self._beat: Any = None
        self._api: Any = None  # set at the API's first beat (watch_web_side)
        self._shutdown: Any = None  # set by disarm() only, for good
        self._disarmed = False  # ... and so is this: a child started after it stops at once
        self._startup_over = threading.Event()  # the API beats (or shuts down) itself
        self._closing = False  # close() is under way: the child's exit is expected
        self._down: str | None = None  # why the child ended by itself, until restart()
        self._down_known = threading.Event()  # set once _down is
        # clear while start() waits for the child's first message: calls wait for it
        self._ready = threading.Event()
        self._ready.set()
        self._exit_listeners: list[Callable[[str], None]] = []
        self.generation = 0  # children started so far (a restart makes a new one)

    # ---- lifecycle ----
    def start(self) -> None:
        if self._proc is not None:
            return
        self._closing = False
        self._ready.clear()
        self._down = None
        self._down_known.clear()
        self._status_cache = None
        from controller.recording import leg_signals

        self.leg_cols = leg_signals(self._params.oscillator.n)
        remove_stale_segments()  # what earlier runs killed with their process group left
        _start_resource_tracker()
        self.telemetry_ring = SharedTelemetryRing.create(
            telemetry_columns(self._params), self._capacity
        )
        ctx = mp.get_context("spawn")  # a clean interpreter: no threads copied by fork
        parent, child = ctx.Pipe()
        self.cpu = loop_cpu(self._params.control.cpu)
        # a web side that will beat is watched from now on (the startup beats, below)
        self._beat = ctx.RawValue(
            ctypes.c_int64, time.monotonic_ns() if self._watch_from_start else 0
        )
        self._api = ctx.RawValue(ctypes.c_int8, 0)
        self._shutdown = ctx.RawValue(ctypes.c_int8, 1 if self._disarmed else 0)
        self._startup_over.clear()
        if self._watch_from_start:  # from before the child starts: it watches at once
            threading.Thread(
                target=self._startup_beats, args=(self._beat,), name="startup-beats",
                daemon=True,
            ).start()  # fmt: skip
        self._proc = ctx.Process(
            target=_child_main,
            args=(self._params, self._hw_kwargs, self._rt_priority,
                  self.telemetry_ring.name, self._capacity, child, self.cpu, self._beat,
                  self._api, self._shutdown, self._watch_from_start, os.getpid()),
            name="exoassist-control", daemon=True,
        )  # fmt: skip
        self._proc.start()
        child.close()
        if self.cpu is not None:
            # the loop's CPU is the loop's: this process (the web side, and the threads
            # and processes it starts from now on) keeps to the others until close()
            self._parent_cpus = allowed_cpus()
            set_process_affinity(self._parent_cpus - {self.cpu})
        # The pipe is published (self._conn) only after the child's first message: a
        # call made meanwhile (the dashboard's 20 Hz update during a restart) would read
        # the same connection as this handshake, take its message or lose its own reply
        # to it, and a reader left blocked in recv() would hold the lock for good. Until
        # then such a call waits (self._ready).
        try:
            try:
                if not parent.poll(START_TIMEOUT_S):
                    raise ControlProcessError("the control process did not start")
                _, status, value = parent.recv()
            except (EOFError, OSError, ControlProcessError) as exc:
                self._conn = parent  # for close(): tell the child to stop, close the pipe
                self.close()
                raise ControlProcessError(f"the control process did not start: {exc!r}") from None
            if status == "err":
                self._conn = parent
                self.close()
                raise value
            self._conn = parent
        finally:
            self._ready.set()
        self.generation += 1
        threading.Thread(
            target=self._watch_exit, args=(self._proc,), name="control-exit", daemon=True
        ).start()

    def _startup_beats(self, beat: Any) -> None:
        """Beat while the web side starts (the dashboard, the API's event loop), until
        the API beats itself, for at most safety.web_start_s. A thread of this process:
        stopped with it (SIGSTOP, a kill), which the child's watchdog then sees."""
        limit = self._params.safety.web_start_s
        end = time.monotonic() + limit
        while not self._startup_over.wait(HEARTBEAT_PERIOD_S):
            if self._disarmed:
                return
            if time.monotonic() > end:
                log.error(
                    "the web side did not come up within safety.web_start_s = %g s: "
                    "the control process stops the torque", limit,
                )  # fmt: skip
                return
            beat.value = time.monotonic_ns()

    def _watch_exit(self, proc: Any) -> None:
        """Wait for the child's sentinel; if nobody asked it to end, say how it ended."""
        multiprocessing.connection.wait([proc.sentinel])
        if self._closing or proc is not self._proc:
            return
        proc.join(1.0)  # reaps it: the exit code is known from here on
        reason = (
            f"the control process {exit_description(proc.exitcode)} "
            f"at {time.strftime('%H:%M:%S')}; it commands no torque; "
            "restart it explicitly (POST /api/control/restart, or the Restart button)"
        )
        self._down = reason
        self._down_known.set()
        log.error("%s", reason)
        for listener in list(self._exit_listeners):
            try:
                listener(reason)
            except Exception:
                log.exception("control process exit listener")

    @property
    def down_reason(self) -> str | None:
        """Why the child ended by itself (exit code or signal), None while it runs or
        after a close()."""
        return self._down

    def on_exit(self, listener: Callable[[str], None]) -> None:
        """Call listener(reason) when the child ends by itself (from a watcher thread)."""
        self._exit_listeners.append(listener)

    def restart(self) -> None:
        """Start a new child after the last one ended by itself; only on request, never
        automatically. The parameters are the last ones this side saw in effect, with
        assistance off on every leg (switched on again deliberately, as after enable)."""
        if self._proc is not None and self._down is None:
            raise ControlProcessError("the control process is running")
        if self._disarmed:
            raise ControlProcessError("the server is shutting down")
        self.close()
        self._params = without_assistance(self._params)
        self.start()

    def close(self) -> None:
        """Stop the loop in the child (zero torque, drives disabled) and end it."""
        self._closing = True
        self._startup_over.set()
        with self._lock:
            if self._conn is not None:
                with contextlib.suppress(Exception):
                    self._conn.send((-1, "close", (), math.inf))
                    if self._conn.poll(REPLY_TIMEOUT_S):
                        self._conn.recv()
                with contextlib.suppress(Exception):
                    self._conn.close()
                self._conn = None
            if self._proc is not None:
                self._proc.join(REPLY_TIMEOUT_S)
                if self._proc.is_alive():
                    self._proc.terminate()
                    self._proc.join(1.0)
                if self._proc.is_alive():  # stopped, or deaf to SIGTERM: exit waited on it
                    self._proc.kill()
                    self._proc.join(1.0)
                    log.warning(
                        "the control process did not stop: killed (real drives disable "
                        "themselves when the host's heartbeat stops)"
                    )
                self._proc = None
        if self.telemetry_ring is not None:
            self.telemetry_ring.close()
        if self._parent_cpus is not None:
            set_process_affinity(self._parent_cpus)
            self._parent_cpus = None

    stop = close

    # ---- the web side's heartbeat ----
    def beat(self) -> None:
        """The web side answers: call every HEARTBEAT_PERIOD_S from the code whose
        silence should stop the assistance (the API's event loop). The first beat arms
        the child's watchdog (with watch_web_side: ends the startup beats and switches
        on the legs the config assists)."""
        if self._beat is not None:
            self._beat.value = time.monotonic_ns()
            if not self._api.value:
                self._startup_over.set()
                self._api.value = 1

    def disarm(self) -> None:
        """A clean shutdown is on its way: zero torque now (the child e-stops, source
        "shutdown", within a poll, and refuses every enable after it), and the web side
        is no longer watched. Called from a signal handler (uvicorn's handle_exit): it
        takes no lock and sets no Event, which the thread it interrupts may hold (a
        SIGTERM during the first beat's Event.set() waited on itself for good)."""
        self._disarmed = True
        if self._shutdown is not None:
            self._shutdown.value = 1

    def _call(self, method: str, *args: Any) -> Any:
        if self._down is not None:
            raise ControlProcessGone(self._down)
        if not self._ready.wait(START_TIMEOUT_S + REPLY_TIMEOUT_S):  # a (re)start is under way
            raise ControlProcessError(f"the control process did not start in time for {method}")
        with self._lock:
            if self._conn is None:
                raise ControlProcessError("the control process is not running")
            # Every request carries a sequence number: a reply that comes after its
            # caller gave up (timeout) is dropped instead of answering the next call.
            self._seq += 1
            seq = self._seq
            deadline = time.monotonic() + REPLY_TIMEOUT_S
            try:
                self._conn.send((seq, method, args, deadline))
                while True:
                    left = deadline - time.monotonic()
                    if left <= 0 or not self._conn.poll(left):
                        raise ControlProcessError(f"the control process did not answer {method}")
                    got, status, value = self._conn.recv()
                    if got == seq:
                        break
            except (EOFError, OSError, BrokenPipeError) as exc:
                # it died under this call: the watcher names how within moments
                self._down_known.wait(1.0)
                if self._down is not None:
                    raise ControlProcessGone(self._down) from None
                raise ControlProcessError(f"the control process is gone: {exc!r}") from None
        if status == "err":
            raise value
        return value

    # ---- ControlInterface ----
    def params(self) -> Params:
        # kept: a restart after a crash starts from what was last in effect
        self._params = self._call("params")
        return self._params

    def update_params(self, patch: dict[str, Any], source: str) -> Params:
        self._params = self._call("update_params", patch, source)
        return self._params

    def set_assist(self, leg: str, enabled: bool, source: str) -> None:
        self._call("set_assist", leg, enabled, source)

    def reset_oscillators(self, source: str) -> None:
        self._call("reset_oscillators", source)

    def estop(self, source: str) -> None:
        self._call("estop", source)
        self._status_changed()

    def enable(self, source: str) -> None:
        self._call("enable", source)
        self._status_changed()

    def _status_changed(self) -> None:
        # Read-your-writes for the snapshot: a client that started or stopped a
        # recording (or e-stopped) and then reads /api/state must see it, not a status
        # up to STATUS_MAX_AGE_S old that another thread (the dashboard) cached before.
        with self._status_lock:
            self._status_epoch += 1
            self._status_cache = None

    def _status(self) -> dict[str, Any]:
        # several dashboards poll at 30-50 Hz each: ask the child at most every 20 ms;
        # but never answer from the cache for a process known dead (a status cached
        # moments before its death would say it runs)
        if self._down is not None:
            raise ControlProcessGone(self._down)
        now = time.monotonic()
        cached = self._status_cache
        if cached is not None and now - cached[0] < STATUS_MAX_AGE_S:
            return cached[1]
        epoch = self._status_epoch
        status = self._call("status")
        with self._status_lock:
            if epoch == self._status_epoch:  # else a change came in meanwhile: not cached
                self._status_cache = (now, status)
        return status

    def snapshot(self) -> dict[str, Any]:
        assert self.telemetry_ring is not None, "start() first"
        row = self.telemetry_ring.latest()
        return state_body(row, self.leg_order, self.leg_cols, self._status())

    def telemetry(self, since: int) -> tuple[list[dict[str, Any]], int]:
        assert self.telemetry_ring is not None, "start() first"
        return self.telemetry_ring.frames(since, limit=2048)

    def changes(self, since: int = 0) -> list[ParamChange]:
        return self._call("changes", since)

    def start_recording(self, path: Path, meta: dict[str, Any]) -> None:
        try:
            self._call("start_recording", Path(path), dict(meta))
        finally:
            self._status_changed()

    def stop_recording(self) -> Path | None:
        try:
            return self._call("stop_recording")
        finally:
            self._status_changed()

    @property
    def faults(self) -> list[dict[str, Any]]:
        return self._call("faults")
