"""The control loop: drives -> safety -> law -> safety -> drives, once per period.

`ControlLoop` implements controller/interface.py's ControlInterface. It runs either in
its own thread (`start()`/`stop()`, the dashboard's mode) or in the calling thread
(`run_for()`, headless runs and tests: `run` stays in the calling process
so a tool can share the virtual bus). One cycle:

1. drain the command queue (parameter patches, assist toggles, resets, enable): every
   change lands between two cycles, all of a patch at once, and is logged
2. `network.cycle(torques)`: send last cycle's (already gated) torques, SYNC, collect
   feedback; then the drive events
3. the supervisor checks feedback and events (controller/safety.py)
4. the law computes the next torques from the usable feedback (controller/law.py)
5. the supervisor gates them: zero for everything once anything tripped
6. telemetry row, recording row

Timing (thread or `realtime=True`): controller/pacing.py's Pacer (absolute deadlines,
sleep or spin as `control.pacing` says, the statistics), with SCHED_FIFO and the CPUs'
wake-up latency held low while paced (`control.cpu_latency_us`, controller/realtime.py).
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import math
import os
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol

from controller.canopen.errors import DriveError
from controller.config import ConfigError, Params, apply_patch, hip_legs
from controller.interface import Mode, ParamChange
from controller.law import ControlLaw, JointOutput, saturate
from controller.mailbox import ChangeLog, Command, Mailbox
from controller.pacing import LoopStats, Pacer, choose_pacing, rt_budget
from controller.realtime import cpu_latency, fifo_scheduling
from controller.recording import RecordingWriter, columns, leg_signals, trace_path
from controller.safety import AssistanceRefused, EnableRefused, SafetySupervisor, reset_reports
from controller.telemetry import EXTRA_SIGNALS, TelemetryRing

SWITCH_INTERVAL_S = float(os.environ.get("EXOASSIST_SWITCH_INTERVAL", "0.0001"))


class DriveNetworkLike(Protocol):
    """What the loop needs from controller/canopen's DriveNetwork (or a stand-in)."""

    # s between the last two SYNCs (feedback samples): one period, or more when late
    sync_interval: float

    def bring_up(self) -> None: ...
    def cycle(self, torques: dict[str, float]) -> dict[str, Any]: ...
    def events(self) -> list[Any]: ...
    @property
    def degraded(self) -> bool: ...
    def persistent_faults(self) -> list[Any]: ...
    def disable_all(self) -> None: ...
    def fault_reset(self) -> None: ...
    def close(self) -> None: ...


def _close_trial(rec: RecordingWriter | None, trace: Any) -> None:
    """Close a detached recording and its trial trace; a trace that fails to close is
    named in the sidecar (written by rec.close())."""
    error = trace.close() if trace is not None else None
    if rec is not None:
        rec.close(**({"trace_error": error} if error else {}))


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def telemetry_columns(params: Params) -> list[str]:
    """The telemetry ring's columns for a config: the recording's, then EXTRA_SIGNALS."""
    return [*columns(params.oscillator.n, hip_legs(params)), *EXTRA_SIGNALS]


def state_body(
    row: dict[str, float] | None, legs: list[str], leg_cols: list[str], status: dict[str, Any]
) -> dict[str, Any]:
    """The GET /api/state body from the newest telemetry row and the loop's status (the
    same for the loop in a thread and in its own process)."""
    by_leg: dict[str, dict[str, Any]] = {}
    for leg in legs:
        d: dict[str, Any] = {}
        for c in leg_cols:
            v = row[f"{c}_{leg}"] if row else 0.0
            d[c] = bool(v) if c == "assist" else v
        d["interaction"] = row[f"interaction_{leg}"] if row else math.nan  # not measured
        by_leg[leg] = d
    return {"t": row["t"] if row else 0.0, "legs": by_leg, **status}


class ControlLoop:
    """The soft real-time control loop with its safety supervisor (ControlInterface)."""

    def __init__(
        self,
        params: Params,
        network: DriveNetworkLike,
        *,
        interaction: Callable[[], dict[str, float]] | None = None,
        telemetry_capacity: int = 8192,
        on_close: Callable[[], None] | None = None,
        rt_priority: int | None = None,
        telemetry_ring: TelemetryRing | None = None,
        own_interpreter: bool = False,
    ) -> None:
        self._params = params
        self.network = network
        self._interaction = interaction  # sim only: the human's cuff torque per leg
        self._on_close = on_close  # releases the hardware (bus, simulator)
        # SCHED_FIFO priority (1..99) for the paced cycles; None: the default scheduler
        self.rt_priority = rt_priority
        self.rt_status = "off"  # "fifo N" once applied, or why it could not be
        # pacing "auto" spins only under SCHED_FIFO and where no other thread needs this
        # interpreter's GIL: run_for() (headless), or a process of its own (ControlProcess)
        self._own_interpreter = own_interpreter
        self.pacing_status = "not paced"  # how the paced cycles wait, once they run
        self.cpu_latency_status = "off"
        self.cpu_status = "any"  # the CPU(s) it runs on (ControlProcess pins its own)
        self.dt = 1.0 / params.control.rate_hz
        self.joints = [j for j in params.hardware.joints if j.present]
        self.joint_names = [j.name for j in self.joints]
        self.law = ControlLaw(params)
        self.legs: dict[str, str] = {
            j.side: j.name for j in self.joints if j.role == "hip"
        }  # side -> joint
        self.leg_order = hip_legs(params)
        self.safety = SafetySupervisor(
            params.safety, self.joint_names, {j.node_id: j.name for j in self.joints}
        )
        self.n_osc = params.oscillator.n
        self.leg_cols = leg_signals(self.n_osc)
        self._no_alpha = (0.0,) * (self.n_osc + 1)  # a row's alpha columns without a pool
        cols = telemetry_columns(params)
        if telemetry_ring is not None and telemetry_ring.columns != cols:
            raise ValueError("telemetry ring: its columns do not match this configuration")
        self.telemetry_ring = telemetry_ring or TelemetryRing(cols, telemetry_capacity)
        self.stats = LoopStats()
        self._pacer: Pacer | None = None  # while paced cycles run
        self.cycles = 0
        self._tau_out = dict.fromkeys(self.joint_names, 0.0)
        self._last_q = dict.fromkeys(self.joint_names, 0.0)
        self._q_in = dict.fromkeys(self.joint_names, 0.0)  # the law's inputs, reused
        self._qm_in = dict.fromkeys(self.joint_names, 0.0)
        self._outputs: dict[str, JointOutput] = {}
        self.change_log = ChangeLog()
        self._mailbox = Mailbox(self._execute)
        self._estop_request: str | None = None  # set from any thread, taken at cycle top
        self._estops = 0  # e-stops requested so far: an enable asked before one is void
        self._shut_down: str | None = None  # a clean shutdown's e-stop: no enable after it
        # (kind, reason) latched from another thread (the web-side watchdog): the same
        self._fault_requests: collections.deque[tuple[str, str]] = collections.deque()
        # kind -> reason of a cause another thread sees persist (a silent web side):
        # enable is refused while it is held (hold_fault / release_fault)
        self._held_faults: dict[str, str] = {}
        self._active = False  # a thread or run_for() is cycling
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._brought_up = False
        self._disabled = False  # disable_all() since the last bring-up
        self._recorder: RecordingWriter | None = None
        self._faults_logged = 0
        self._recording_path: Path | None = None
        self._period_err_us = 0.0
        self._stopped = True
        self.error: BaseException | None = None  # what ended the thread, if anything

    # ------------------------------------------------------------------ interface
    def params(self) -> Params:
        return self._params

    def update_params(self, patch: dict[str, Any], source: str) -> Params:
        # Validated once, where the parameters live: the loop merges the patch (not a
        # whole Params) into what is in effect when it takes it, between two cycles, so
        # a queued patch cannot undo a change made meanwhile (assistance off after a
        # fault); a bad one raises here through the mailbox and changes nothing.
        return self._submit("params", patch, source).arg

    def set_assist(self, leg: str, enabled: bool, source: str) -> None:
        if leg not in ("right", "left"):
            raise ConfigError(f"unknown leg {leg!r}; expected 'right' or 'left'")
        self.update_params({"assistance": {leg: bool(enabled)}}, source)

    def reset_oscillators(self, source: str) -> None:
        self._submit("reset", None, source)

    def estop(self, source: str) -> None:
        # Taken at the top of the next cycle without waiting for the queue; if no loop is
        # cycling, the torques are zeroed and the drives disabled right here.
        self._estops += 1  # before the request: an enable still queued is older than it
        self._estop_request = source
        if not self._active:
            self._take_estop()
            if self._brought_up:
                with contextlib.suppress(Exception):
                    self.network.disable_all()
                self._disabled = True

    def shut_down(self, source: str) -> None:
        """A clean shutdown has begun: an e-stop that no enable undoes (a request still
        in flight as the server stopped re-enabled the torque, and nothing watched it)."""
        self._shut_down = source
        self.estop(source)

    def enable(self, source: str) -> None:
        # with the e-stops seen so far: one that comes while this waits in the queue
        # is the later request, and the enable is refused (it used to undo the e-stop)
        self._submit("enable", self._estops, source)

    def request_fault(self, kind: str, reason: str) -> None:
        """Latch a fault from any thread (for example the watchdog of a silent web side):
        zero torque and assistance off from the next cycle on, until enable()."""
        self._fault_requests.append((kind, reason))
        if not self._active:
            self._take_fault_requests()

    def hold_fault(self, kind: str, reason: str) -> None:
        """A fault whose cause persists, seen from another thread: latched as
        request_fault does, and every enable is refused until release_fault(kind)."""
        self._held_faults[kind] = reason
        self.request_fault(kind, reason)

    def release_fault(self, kind: str) -> None:
        """Its cause is gone: enable may clear the latched fault again."""
        self._held_faults.pop(kind, None)

    def snapshot(self) -> dict[str, Any]:
        return state_body(
            self.telemetry_ring.latest(), self.leg_order, self.leg_cols, self.status()
        )

    def status(self) -> dict[str, Any]:
        """The snapshot's parts that do not come from the telemetry ring."""
        rec = self._recorder
        return {
            "mode": self.mode,
            "faults": self.safety.reasons(),
            "loop": self.loop_stats(),
            "recording": str(self._recording_path) if self._recording_path else None,
            # a failed write of the running recording (disk full, ...), within one flush
            "recording_error": None if rec is None else rec.error,
            "drives": self.drives_config(),
        }

    def _torque_limit_problems(self, torque_limit: float) -> list[DriveError]:
        """The drives that cannot deliver `torque_limit` (DriveNetwork's check; none for
        a stand-in network without one)."""
        check = getattr(self.network, "torque_limit_problems", None)
        return check(torque_limit) if callable(check) else []

    def drives_config(self) -> dict[str, Any]:
        """Per joint, the drive's own motor/sensor/gear configuration read at bring-up
        (DriveNetwork.drive_config(); {} for a stand-in network without one)."""
        report = getattr(self.network, "drive_config", None)
        return report() if callable(report) else {}

    def telemetry(self, since: int) -> tuple[list[dict[str, Any]], int]:
        return self.telemetry_ring.frames(since, limit=2048)

    def changes(self, since: int = 0) -> list[ParamChange]:
        return self.change_log.since(since)

    def start_recording(self, path: Path, meta: dict[str, Any]) -> None:
        # The files are opened (and later closed, with their fsyncs) here in the caller's
        # thread; the loop only swaps the writer in between two cycles.
        params = self._params
        body = {"config": params.model_dump(mode="json"), "drives": self.drives_config(), **meta}
        # a tracing CAN master gives the trial its own trace beside the CSV
        # (controller/canopen/trace.py); the sidecar's "trace" gets its SYNC numbers
        # once the control thread has attached it
        open_trace = getattr(self.network, "open_trial_trace", None)
        trace = open_trace(trace_path(path)) if callable(open_trace) else None
        if trace is not None:
            body["trace"] = {"file": trace.path.name}
        try:
            writer = RecordingWriter(
                Path(path), self.n_osc, self.leg_order, body, background=True, flush_interval=0.5
            )
        except BaseException:
            if trace is not None:
                trace.close()
            raise
        try:
            arg = (writer, params, trace)
            old = self._submit("record", arg, str(meta.get("source", "api"))).arg
        except BaseException:
            writer.abort()
            if trace is not None:
                trace.close()
            raise
        _close_trial(*old)

    def stop_recording(self) -> Path | None:
        rec, trace = self._submit("unrecord", None, "api").arg
        _close_trial(rec, trace)
        return None if rec is None else rec.path

    # ------------------------------------------------------------------ state
    @property
    def mode(self) -> Mode:
        if self._stopped and not self.safety.tripped:
            return "stopped"
        return self.safety.mode  # type: ignore[return-value]

    @property
    def faults(self) -> list[dict[str, Any]]:
        """Every fault since start (not only the latched ones)."""
        return [f.to_dict() for f in self.safety.history]

    @property
    def t(self) -> float:
        return self.cycles * self.dt

    def loop_stats(self) -> dict[str, Any]:
        err, cost = self.stats.percentiles()
        return {
            "rate_hz": self._params.control.rate_hz,
            "cycles": self.cycles,
            "late_cycles": self.stats.late_cycles,
            "period_error_us": err,
            "paced": self.stats.paced > 0,
            "scheduling": self.rt_status,
            "pacing": self.pacing_status,
            "cpu_latency": self.cpu_latency_status,
            "cpu": self.cpu_status,
            "max_late_us": self.stats.max_late_us,
            "cycle_cost_us": cost,
        }

    # ------------------------------------------------------------------ lifecycle
    def bring_up(self) -> None:
        """Bring the drives up (once), or re-enable them after a stop()."""
        if not self._brought_up:
            self.network.bring_up()
            if problems := self._torque_limit_problems(self._params.control.torque_limit):
                # the law's saturation must be the one that holds: a drive that clips
                # below it is refused, not run with a second, silent limit
                self.network.disable_all()
                raise problems[0]
            self._brought_up = True
        elif self._disabled:
            self.network.fault_reset()  # clears what is left and walks to Operation enabled
        self._disabled = False

    def start(self) -> None:
        """Bring the drives up and run the loop in its own thread."""
        if self._thread is not None and self._thread.is_alive():
            return
        self.bring_up()
        self._stop.clear()
        self._active = True
        self._stopped = False
        self._thread = threading.Thread(target=self._thread_main, name="control-loop")
        self._thread.daemon = True
        # an interpreter that exits without stop() must not leave the drives enabled
        atexit.register(self.stop)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the thread, send zero torque, disable the drives."""
        atexit.unregister(self.stop)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
        self._shutdown()

    def close(self) -> None:
        """stop(), then release the drives and the hardware."""
        self.stop()
        with contextlib.suppress(Exception):
            self.network.close()
        if self._on_close is not None:
            on_close, self._on_close = self._on_close, None
            on_close()

    def run_for(
        self,
        duration: float,
        realtime: bool = False,
        on_cycle: Callable[[int], None] | None = None,
    ) -> int:
        """Cycle in the calling thread for `duration` s of controller time; returns the
        number of cycles run. `realtime` paces the cycles by the clock (else as fast as
        the machine allows); `on_cycle(k)` runs after every cycle, inside the timing.
        Disables the drives on any exception (the caller decides when to close)."""
        self.bring_up()
        n = round(duration / self.dt)
        self._mailbox.cycling_thread = threading.current_thread()
        self._active = True
        self._stopped = False
        try:
            if realtime:
                self._paced(lambda k: k < n, on_cycle, own_interpreter=True)
            else:
                for k in range(n):
                    self._cycle(late=False)
                    if on_cycle is not None:
                        on_cycle(k)
        except BaseException:
            self._shutdown()
            raise
        finally:
            self._active = False
            self._mailbox.cycling_thread = None
            self._mailbox.drain()  # apply what is still queued: nothing runs to take it
        return n

    # ------------------------------------------------------------------ internals
    def _thread_main(self) -> None:
        self._mailbox.cycling_thread = threading.current_thread()
        try:
            self._paced(lambda k: not self._stop.is_set(), None, self._own_interpreter)
        except BaseException as exc:  # the loop must never die with torque applied
            self.error = exc
            self.safety.trip(self.t, "drive", None, f"control loop crashed: {exc!r}")
            self._shutdown()
        finally:
            self._active = False
            self._mailbox.cycling_thread = None
            self._mailbox.drain()  # apply what is still queued: nothing runs to take it

    def _paced(
        self,
        keep_going: Callable[[int], bool],
        on_cycle: Callable[[int], None] | None,
        own_interpreter: bool,
    ) -> None:
        # A woken control thread waits for the GIL up to the switch interval (5 ms by
        # default) while another thread computes, and a spinning one hands the GIL to
        # the others (recorder, request server) only when that interval forces it:
        # shorten it for the whole process.
        sys.setswitchinterval(min(sys.getswitchinterval(), SWITCH_INTERVAL_S))
        with self._realtime_scheduling():
            c = self._params.control
            fifo = self.rt_status.startswith("fifo")
            rest_ns, self.pacing_status = choose_pacing(
                c.pacing, own_interpreter, fifo, c.rate_hz, rt_budget() if fifo else None
            )
            pacer = self._pacer = Pacer(
                c.rate_hz, rest_ns, self._params.safety.late_threshold_s, self.stats
            )
            k = 0
            try:
                for late in pacer:
                    if not keep_going(k):
                        break
                    self._period_err_us = pacer.period_error_us
                    if self._cycle(late=late):
                        pacer.restart()  # a blocking command (enable: SDO traffic)
                    if on_cycle is not None:
                        on_cycle(k)
                    k += 1
            finally:
                self._pacer = None

    @contextlib.contextmanager
    def _realtime_scheduling(self) -> Iterator[None]:
        """SCHED_FIFO for the calling thread and the PM QoS wake-up latency while it paces
        cycles; both are undone afterwards so that run_for() leaves the caller as it was."""
        latency_us = self._params.control.cpu_latency_us
        with (
            fifo_scheduling(self.rt_priority) as status,
            cpu_latency(None if latency_us == "off" else latency_us) as latency,
        ):
            if self.rt_priority:
                self.rt_status = status
            self.cpu_latency_status = latency
            yield

    def _take_estop(self) -> None:
        source = self._estop_request
        if source is None:
            return
        self._estop_request = None
        was = self.safety.mode
        self.safety.estop(self.t, source)
        self._tau_out = dict.fromkeys(self.joint_names, 0.0)
        self._log("estop", was, "estop", source)
        self._assistance_off("safety")

    def _take_fault_requests(self) -> None:
        while self._fault_requests:
            kind, reason = self._fault_requests.popleft()
            self.safety.trip(self.t, kind, None, reason)
        self._tau_out = dict.fromkeys(self.joint_names, 0.0)

    def _cycle(self, late: bool) -> bool:
        """One control cycle; returns True if a blocking command ran in it."""
        if self._estop_request is not None:
            self._take_estop()
        if self._fault_requests:
            self._take_fault_requests()
        blocked = self._mailbox.drain()
        t = self.cycles * self.dt
        safety = self.safety
        if safety.tripped:
            self._tau_out = dict.fromkeys(self.joint_names, 0.0)
        network = self.network
        feedback = network.cycle(self._tau_out)
        events = network.events()
        if network.degraded:  # a cause that persists trips again after an enable
            events += network.persistent_faults()
        usable = safety.check_inputs(t, feedback, events, late)
        outputs = self._step_laws(t, feedback, usable)
        safety.check_outputs(t, outputs)
        gated = safety.gate(t, {name: out.tau for name, out in outputs.items()}, usable)
        if safety.tripped:
            a = self._params.assistance
            if any(getattr(a, s) for s in self.leg_order):
                self._assistance_off("safety")
        tripped = safety.tripped
        for name, o in outputs.items():
            # what is recorded is what goes out: the law's saturated command, or zero
            # where the supervisor withheld it, and assistance as applied
            v = gated[name]
            if v != o.tau or (tripped and o.assist):
                outputs[name] = replace(o, tau=v, assist=o.assist and not tripped)
        self._tau_out = gated
        self._outputs = outputs
        if len(safety.history) != self._faults_logged:
            self._log_faults()
        self._write_row(t, outputs)
        self.cycles += 1
        return blocked

    def _step_laws(
        self, t: float, feedback: dict[str, Any], usable: set[str]
    ) -> dict[str, JointOutput]:
        """ControlLaw.step on the usable feedback; each output also gets the torque its
        drive reported (tau_actual)."""
        nan = math.nan
        last_q, q_in, qm_in = self._last_q, self._q_in, self._qm_in
        for name in self.joint_names:
            if name in usable:
                fb = feedback[name]
                q_in[name] = last_q[name] = fb.q
                qm_in[name] = fb.q_motor
            else:
                # q_M = NaN makes the law idle (zero torque, estimator untouched); q keeps
                # its last good value so that the estimates stay finite
                q_in[name], qm_in[name] = last_q[name], nan
        law = self.law
        outputs = law.step(q_in, qm_in, self.network.sync_interval)
        for name in law.nan_states:
            self.safety.trip(t, "nan", name, f"NaN in the estimator state: {name}")
        for name, o in outputs.items():
            fb = feedback.get(name)
            if fb is not None:
                o.tau_actual = fb.torque_actual
        return outputs

    def _write_row(self, t: float, outputs: dict[str, JointOutput]) -> None:
        row: list[float] = [t]
        extend = row.extend
        legs = self.legs
        for leg in self.leg_order:
            o = outputs[legs[leg]]
            extend((o.q, o.q_motor, o.qhat, o.qpred, o.p, o.w, o.omega))
            extend(o.alpha if o.alpha else self._no_alpha)
            extend((o.tau_t, o.tau_a, o.tau, o.tau_actual, 1.0 if o.assist else 0.0))
        rec = self._recorder
        if rec is not None:  # the by-leg view only when something records it
            rec.append(t, {leg: outputs[legs[leg]] for leg in self.leg_order})
        # the simulated human's cuff torque; NaN where nothing measures it (real drives):
        # a zero would read as a perfectly transparent device
        inter = self._interaction() if self._interaction is not None else {}
        row.append(inter.get("right", math.nan))
        row.append(inter.get("left", math.nan))
        row.append(self._period_err_us)
        self.telemetry_ring.write(row)

    # ---- commands (run in the loop between two cycles) ----
    def _submit(self, kind: str, arg: Any, source: str) -> Command:
        return self._mailbox.submit(kind, arg, source)

    def _execute(self, cmd: Command) -> bool:
        blocked = False
        try:
            if cmd.kind == "params":
                new = apply_patch(self._params, cmd.arg, running=True)
                self._apply_params(new, cmd.source)
                cmd.arg = new
            elif cmd.kind == "reset":
                self.law.reset()
                self._log("oscillators.reset", None, None, cmd.source)
            elif cmd.kind == "enable":
                blocked = True
                if self._shut_down is not None:  # whichever e-stop came first
                    self._log("enable", self.safety.mode, self.safety.mode, cmd.source)
                    raise EnableRefused("enable refused: the server is shutting down")
                if cmd.arg != self._estops:
                    self._log("enable", self.safety.mode, self.safety.mode, cmd.source)
                    raise EnableRefused("enable refused: an emergency stop came after it")
                self._enable(cmd.source)
            elif cmd.kind == "record":
                writer, params, trace = cmd.arg
                if params is not self._params:  # changed while the files were opened
                    writer.meta["config"] = self._params.model_dump(mode="json")
                cmd.arg = self._detach_recorder()
                self._recorder = writer
                self._recording_path = writer.path
                if trace is not None:  # its first frames are this cycle's: row 0's
                    writer.meta["trace"] = self.network.attach_trial_trace(trace)  # type: ignore[attr-defined]
            elif cmd.kind == "unrecord":
                cmd.arg = self._detach_recorder()
        except BaseException as exc:  # raised in the caller's thread by Mailbox.submit
            cmd.error = exc
        return blocked

    def _enable(self, source: str) -> None:
        """Fault reset, then one zero-torque cycle to re-check every fault source; the
        latched faults are cleared only if none of their causes is still present."""
        was = self.safety.mode
        held = list(self._held_faults.values())
        if held:  # checked first: nothing is reset for an enable that cannot be
            self._log("enable", was, was, source)
            raise EnableRefused("enable refused, still present: " + "; ".join(held))
        network = self.network
        try:
            network.fault_reset()
        except DriveError as exc:
            raise EnableRefused(f"enable refused: {exc}") from None
        self._disabled = False
        events = reset_reports(network.events())  # then what is still present, below
        zero = dict.fromkeys(self.joint_names, 0.0)
        feedback = network.cycle(zero)
        events += network.events()
        if network.degraded:
            events += network.persistent_faults()
        blockers = self.safety.blockers(feedback, events)
        if blockers:
            if not self.safety.tripped:
                # pressed while running (nothing to clear), the reset found a fault: it
                # is latched as the cycle's checks latch it, not only refused
                self.safety.check_inputs(self.t, feedback, events, late=False)
            self._log("enable", was, self.safety.mode, source)  # tried, and refused
            raise EnableRefused("enable refused, still present: " + "; ".join(blockers))
        self.safety.enable()
        self._log("enable", was, "running", source)

    def _apply_params(self, new: Params, source: str) -> None:
        old = self._params
        if new.oscillator.n != old.oscillator.n or new.control.rate_hz != old.control.rate_hz:
            raise ConfigError("oscillator.n and control.rate_hz need a restart")
        mode = self.safety.mode
        if mode in ("estop", "fault") and any(
            getattr(new.assistance, leg) and not getattr(old.assistance, leg)
            for leg in self.leg_order
        ):
            during = "an e-stop" if mode == "estop" else "a fault"
            raise AssistanceRefused(
                f"assistance cannot be switched on during {during}: press Enable first"
            )
        limit = new.control.torque_limit
        if limit > old.control.torque_limit and (problems := self._torque_limit_problems(limit)):
            raise ConfigError(str(problems[0]))
        self.law.set_params(new)
        self.safety.set_params(new.safety)
        if self._pacer is not None:
            self._pacer.late_threshold_s = new.safety.late_threshold_s
        self._params = new
        if limit < old.control.torque_limit:
            # the command computed under the old limit goes out at the top of the next
            # cycle: a lowered limit holds from that frame on, not one cycle later
            self._tau_out = {name: saturate(v, limit) for name, v in self._tau_out.items()}
        a, b = _flatten(old.model_dump()), _flatten(new.model_dump())
        for key, value in b.items():
            if a.get(key) != value:
                self._log(key, a.get(key), value, source)

    def _assistance_off(self, source: str) -> None:
        patch = {"assistance": dict.fromkeys(self.leg_order, False)}
        self._apply_params(apply_patch(self._params, patch, running=True), source)

    def _log(self, key: str, old: Any, new: Any, source: str) -> None:
        rec = self._recorder
        name = None if rec is None else rec.path.name
        change = self.change_log.append(self.t, key, old, new, source, name)
        if rec is not None:
            rec.log_change(change.t, key, old, new, source, change.wall)

    def _log_faults(self) -> None:
        rec = self._recorder
        for f in self.safety.history[self._faults_logged :]:
            if rec is not None:
                rec.log_fault(f.t, f.kind, f.reason)
        self._faults_logged = len(self.safety.history)

    # ---- recording ----
    def _detach_recorder(self) -> tuple[RecordingWriter | None, Any]:
        """Stop writing rows and the trial trace; the caller closes what it gets back
        (_close_trial)."""
        rec = self._recorder
        self._recorder = None
        self._recording_path = None
        detach = getattr(self.network, "detach_trial_trace", None)
        return rec, detach() if callable(detach) else None

    def _close_recording(self) -> None:
        _close_trial(*self._detach_recorder())

    def _shutdown(self) -> None:
        """Zero torque out, drives disabled, recording closed; safe to call twice."""
        self._tau_out = dict.fromkeys(self.joint_names, 0.0)
        if self._brought_up:
            with contextlib.suppress(Exception):
                self.network.cycle(self._tau_out)
            with contextlib.suppress(Exception):
                self.network.disable_all()
            self._disabled = True
        with contextlib.suppress(Exception):
            self._close_recording()
        self._stopped = True
