"""The CANopen master for the EPOS4-class drives: bring-up, cyclic exchange, shutdown.

One `DriveNetwork` owns a raw python-can bus (no Notifier: the 1 kHz path is plain
send/recv) and every present joint of the config. `bring_up()` configures each drive
over SDO and walks the CiA 402 state machine to Operation enabled (bringup.py); then
the control loop calls `cycle(torques)` once per period: RPDO1 per drive, SYNC, and the
TPDOs that answer it. The drives' heartbeats are watched by heartbeat.py.
`disable_all()` is safe from finally, atexit and signal handlers.

With the simulator, `after_sync` is the simulated bus's `pump`: it is called after
every SYNC and after every SDO/NMT request, and once it returns every answer is
already queued, so the master never waits. For real drives it is None.
"""

from __future__ import annotations

import contextlib
import math
import struct
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from controller.canopen import bringup, cia402, od
from controller.canopen.drive_config import torque_limit_problem
from controller.canopen.emcy import EmcyFormatError, parse_emcy
from controller.canopen.errors import DriveError
from controller.canopen.frames import FrameBus, TracedBus, TraceWriter, frame
from controller.canopen.heartbeat import HEARTBEAT_TOLERANCE, HeartbeatWatch
from controller.canopen.nmt import NmtCommand, NmtState, nmt_command_name, nmt_state_name
from controller.canopen.node import DriveEvent, DriveNode, EventKind, JointFeedback
from controller.canopen.sdo import SdoClient, SdoError
from controller.canopen.trace import PREAMBLE_LIMIT, TrialTrace
from controller.config import JointParams, Params

__all__ = ["DriveError", "DriveEvent", "DriveNetwork", "JointFeedback", "NetworkSettings"]

MAX_EVENTS = 1000
DISABLE_LOCK_WAIT_S = 0.05
_HEARTBEAT_OPERATIONAL = bytes([NmtState.OPERATIONAL])
# precompiled: the 1 kHz path packs and unpacks with these
_RPDO1 = struct.Struct(od.RPDO1_FORMAT)
_TPDO1 = struct.Struct(od.TPDO1_FORMAT)
_TPDO2 = struct.Struct(od.TPDO2_FORMAT)
_PI = math.pi
_TORQUE_STATES = cia402.TORQUE_STATES
# heartbeat states of a drive that no longer takes RPDOs (a boot-up too: a reset of
# communication leaves the power stage as it was)
_OUT_OF_OPERATIONAL = (*bringup.NOT_STARTED, NmtState.BOOT_UP)
# s: a frame another device sent on one of the master's own COB-IDs keeps the network
# degraded this long (enable refused): ten of the default 100 ms heartbeats
INTRUDER_MEMORY_S = 1.0
# SYNCs in a row that each got two TPDO1s from one node: two devices with its node id
# (one drive answers each SYNC once; a TPDO late by a period puts two in one SYNC's
# window once, not three times in a row)
DOUBLED_SYNCS = 3
# the states in which a drive may still drive its motor
_POWERED_STATES = (cia402.OPERATION_ENABLED, cia402.QUICK_STOP_ACTIVE)
_isfinite = math.isfinite
_NUMBER = (int, float)  # isinstance(x, int | float) builds the union object on every call


@dataclass(frozen=True)
class NetworkSettings:
    """What the master needs besides the joints, as plain values: it keeps no Params, so
    nothing it holds can go stale when the user changes a parameter at runtime (these
    all need a restart: the drives are configured with them at bring-up)."""

    period_s: float  # the SYNC period, 1 / control.rate_hz
    host_node_id: int  # hardware.can.host_node_id
    heartbeat_ms: int  # hardware.heartbeat_ms: ours, and each drive's producer time
    sdo_timeout_s: float  # hardware.can.sdo_timeout_s
    tpdo_timeout_periods: float  # hardware.can.tpdo_timeout_periods (real drives)
    trace: str | None = None  # hardware.can.trace: log every frame to this file

    @classmethod
    def of(cls, params: Params) -> NetworkSettings:
        can_params = params.hardware.can
        return cls(
            period_s=1.0 / params.control.rate_hz,
            host_node_id=can_params.host_node_id,
            heartbeat_ms=params.hardware.heartbeat_ms,
            sdo_timeout_s=can_params.sdo_timeout_s,
            tpdo_timeout_periods=can_params.tpdo_timeout_periods,
            trace=can_params.trace or None,
        )


class DriveNetwork:
    """CiA 301/402 master for the present joints of `joints` on `bus`."""

    def __init__(
        self,
        bus: can.BusABC,
        joints: list[JointParams],
        settings: NetworkSettings,
        after_sync: Callable[[], None] | None = None,
        sync_interval: Callable[[], float] | None = None,
        clock: Callable[[], float] | None = None,
    ) -> None:
        """`sync_interval`: the time since the previous SYNC, where the master's own
        clock is not the drives' (a synchronous simulator's schedule of SYNCs, late
        ones included); else it is measured with time.perf_counter at each SYNC sent.
        `clock`: the drives' time (s, any origin), read at each cycle: real drives
        keep their heartbeat watches in it (time.monotonic), a replay in its trace's
        stamps. None: network time counts control periods (the synchronous simulator,
        whose drives count them too)."""
        self.bus = bus
        self.trace: TraceWriter | None = None
        if settings.trace:
            self.trace = TraceWriter(can.Logger(settings.trace), "can-trace")
        # every frame goes through _io: the bus itself, or the bus plus the trace file
        self.tpdo_timeout = settings.tpdo_timeout_periods * settings.period_s
        self._traced: TracedBus | None = None
        if self.trace is not None:
            self._traced = TracedBus(bus, self.trace, self.tpdo_timeout)
        self._io: FrameBus = bus if self._traced is None else self._traced
        # what bring_up() and fault_reset() sent and received: the start of each trial
        # trace (controller/canopen/trace.py)
        self._preamble: list[can.Message] = []
        self._trial: TrialTrace | None = None
        self.settings = settings
        self.after_sync = after_sync
        self.period = settings.period_s
        # The drives sample their encoders at each SYNC: the interval between two SYNCs
        # is the one between two feedback samples, which the law's velocities need (a
        # late cycle is a longer one). One period until two SYNCs have gone out.
        self._sync_interval_source = sync_interval
        self.sync_interval = self.period
        self._last_sync: float | None = None
        self.host_node_id = settings.host_node_id
        self.heartbeat_period = settings.heartbeat_ms / 1000.0
        self.heartbeat_timeout = HEARTBEAT_TOLERANCE * self.heartbeat_period
        self.drives = [DriveNode(j) for j in joints if j.present]
        if not self.drives:
            raise DriveError(0, "no present joint in the config")
        for d in self.drives:
            if d.node == self.host_node_id:
                raise DriveError(d.node, "node id is hardware.can.host_node_id (the host's)")
        self.by_name = {d.joint.name: d for d in self.drives}
        self._dispatch: dict[int, tuple[DriveNode, str]] = {}
        for d in self.drives:
            self._dispatch[d.tpdo1_id] = (d, "tpdo1")
            self._dispatch[d.tpdo2_id] = (d, "tpdo2")
            self._dispatch[od.emcy_cob_id(d.node)] = (d, "emcy")
            self._dispatch[od.heartbeat_cob_id(d.node)] = (d, "heartbeat")
        # What only this master sends: heard from the bus, another device sends it (a
        # second master, a tool left connected), commanding our drives or feeding their
        # watch of our heartbeat (a hung host would then go unnoticed by the drives)
        self._ours: dict[int, str] = {
            od.NMT_COB_ID: "NMT",
            od.SYNC_COB_ID: "SYNC",
            od.heartbeat_cob_id(self.host_node_id): "the host heartbeat of "
            f"hardware.can.host_node_id {self.host_node_id}",
        }
        for d in self.drives:
            self._ours[d.rpdo1_id] = f"{d.joint.name}'s RPDO1"
            self._ours[od.sdo_rx_cob_id(d.node)] = f"{d.joint.name}'s SDO requests"
        # COB-ID -> (network time last heard, what it is)
        self._intruders: dict[int, tuple[float, str]] = {}
        self._intruder_until = -math.inf  # a fault while one was heard this recently
        # the TPDOs alone, for the per-cycle collection: COB-ID -> (drive, 1 | 2)
        self._tpdo_dispatch: dict[int, tuple[DriveNode, int]] = {}
        for d in self.drives:
            self._tpdo_dispatch[d.tpdo1_id] = (d, 1)
            self._tpdo_dispatch[d.tpdo2_id] = (d, 2)
        self._sdo = {
            d.node: SdoClient(
                self._io,
                d.node,
                settings.sdo_timeout_s,
                self._service if after_sync is not None else None,  # real drives: wait
                self.handle_frame_between_cycles,
                self._beat_while_waiting,
            )
            for d in self.drives
        }
        self._events: deque[DriveEvent] = deque(maxlen=MAX_EVENTS)
        self._lock = threading.RLock()
        self._heartbeat_id = od.heartbeat_cob_id(self.host_node_id)
        # network time (s since start): what the heartbeats are timed in, ours (the drives'
        # 0x1016 watches them in real time) and theirs; control periods counted, or
        # `clock`'s time since the first cycle
        self.time = 0.0
        self._clock = clock
        self._clock_origin: float | None = None
        self._next_heartbeat = 0.0
        self.cycles = 0
        self.late_tpdos = 0
        self.closed = False
        self.enabled = False
        self.disable_requested = False  # set by disable_all(), aborts an enable
        self._bus_failing = False
        self.heartbeats = HeartbeatWatch(self.drives, self.heartbeat_timeout, self.report)

    # --- context manager -----------------------------------------------------------
    def __enter__(self) -> DriveNetwork:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- events --------------------------------------------------------------------
    def events(self) -> list[DriveEvent]:
        """The events since the last call, oldest first."""
        out = []
        while self._events:
            out.append(self._events.popleft())
        return out

    def report(self, node: int, kind: EventKind, message: str, code: int | None = None) -> None:
        self._events.append(DriveEvent(node, kind, message, code))

    def _bus_error(self, message: str) -> None:
        """A failing bus fails every cycle: report it once, until a cycle gets through."""
        if not self._bus_failing:
            self.report(0, "bus", message)
        self._bus_failing = True

    def persistent_faults(self) -> list[DriveEvent]:
        """The fault conditions present now (not news): a drive whose heartbeat is still
        missing, a bus that still fails. Events report each once; the loop hands these to
        the supervisor every cycle, so a fault cleared by enable() re-trips at once while
        its cause persists."""
        if not self.degraded:
            return []
        out = self.heartbeats.still_missing()
        if self._bus_failing:
            out.append(DriveEvent(0, "bus", "the bus still fails"))
        for cob, (last, what) in self._intruders.items():
            if self.time - last <= INTRUDER_MEMORY_S:
                text = f"another device still sends on 0x{cob:03X} ({what})"
                out.append(DriveEvent(0, "bus", text))
        return out

    @property
    def degraded(self) -> bool:
        return self._bus_failing or self.heartbeats.lost > 0 or self.time <= self._intruder_until

    # --- frames --------------------------------------------------------------------
    def _service(self) -> None:
        if self.after_sync is not None:
            self.after_sync()

    def _send(self, arbitration_id: int, data: bytes) -> bool:
        try:
            self._io.send(frame(arbitration_id, data))
        except can.CanError as exc:
            self._bus_error(f"send 0x{arbitration_id:03X} failed: {exc}")
            return False
        return True

    def handle_frame_between_cycles(self, msg: can.Message) -> None:
        """A frame read between two cycles (in an SDO exchange: bring-up's, a fault
        reset's, about a second on a reconfiguration). Network time stays at the last
        cycle's meanwhile: a heartbeat heard then is timed by the clock (real drives; a
        replay's is the frame's stamp), or it would seem 0.8 s old at the next cycle and
        lost."""
        clock, origin = self._clock, self._clock_origin
        now = self.time if clock is None or origin is None else clock() - origin
        self._handle_frame(msg, now)

    def _handle_frame(self, msg: can.Message, now: float | None = None) -> None:
        """Every received frame outside the TPDO collection goes through here; `now`:
        the network time it was read at (None: this cycle's)."""
        if msg.is_error_frame:
            self.report(0, "bus", "error frame on the bus")
            return
        entry = self._dispatch.get(msg.arbitration_id)
        if entry is None or msg.is_extended_id or msg.is_remote_frame:
            cob = msg.arbitration_id
            what = None if msg.is_extended_id else self._ours.get(cob)
            if what is not None:
                self._intruder(cob, what)
                if cob == od.NMT_COB_ID and self.enabled:
                    self._foreign_nmt(msg.data)
            return  # another device's traffic
        drive, kind = entry
        if kind == "emcy":
            self._on_emcy(drive, msg.data)
        elif kind == "heartbeat":
            was = drive.nmt_state
            self.heartbeats.on_heartbeat(drive, msg.data, self.time if now is None else now)
            now = drive.nmt_state
            if self.enabled and was == NmtState.OPERATIONAL and now in _OUT_OF_OPERATIONAL:
                self._left_operational(
                    drive,
                    f"left NMT operational (now {nmt_state_name(now)})",
                    stopped=now == NmtState.STOPPED,
                )
        else:
            n = 1 if kind == "tpdo1" else 2
            if len(msg.data) != (8 if n == 1 else 4):
                self._malformed(drive, n, msg)
                return
            self.late_tpdos += 1  # a TPDO outside its cycle: its values are stale
            if n == 1:
                drive.seen1 += 1
                return
            # its statusword is news all the same: a drive that reported leaving
            # Operation enabled only in this TPDO2 is back there at the next SYNC (the
            # enable command of the RPDO sent meanwhile, transition 16), and every later
            # TPDO2 says Operation enabled
            statusword = _TPDO2.unpack(msg.data)[0]
            state = cia402.state_from_statusword(statusword)
            if (
                drive.state == cia402.OPERATION_ENABLED
                and drive.controlword == cia402.CW_ENABLE_OPERATION
                and state != drive.state
            ):
                self.report(
                    drive.node,
                    "drive",
                    f"{drive.name}: left Operation enabled unasked ({state}, statusword "
                    f"0x{statusword:04X}, in a TPDO2 that came late); disabled",
                    statusword,
                )
                self._left_enabled(drive, state)

    def _doubled(self, d: DriveNode) -> None:
        what = (
            f"{d.name}'s TPDO1, twice per SYNC: two devices with node id {d.node}, or a "
            "bus that held its frames"
        )
        self._intruder(d.tpdo1_id, what)

    def _intruder(self, cob: int, what: str) -> None:
        """Another device sends on a COB-ID only the master or one drive may use: a bus
        fault, present while it was heard within INTRUDER_MEMORY_S."""
        last = self._intruders.get(cob)
        if last is None or self.time - last[0] > INTRUDER_MEMORY_S:  # news
            self.report(0, "bus", f"another device sends on 0x{cob:03X} ({what})")
        self._intruders[cob] = (self.time, what)
        self._intruder_until = self.time + INTRUDER_MEMORY_S

    def _on_emcy(self, drive: DriveNode, data: bytearray) -> None:
        try:
            emcy = parse_emcy(data)
        except EmcyFormatError as exc:
            self.report(drive.node, "bus", f"{drive.joint.name}: malformed EMCY ignored: {exc}")
            return
        if emcy.is_reset:
            text = "error reset (no error)"
        else:
            text = f"{emcy.describe()} (error register: {emcy.register_text()})"
        self.report(drive.node, "emcy", f"{drive.joint.name}: EMCY {text}", emcy.code)

    def _drain(self) -> None:
        while True:
            try:
                msg = self._io.recv(timeout=0.0)
            except can.CanError as exc:
                self._bus_error(f"receive failed: {exc}")
                return
            if msg is None:
                return
            self._handle_frame(msg)

    # --- the cyclic exchange -------------------------------------------------------
    def cycle(self, torques: dict[str, float]) -> dict[str, JointFeedback | None]:
        """RPDO1 per drive (torque saturated), SYNC, then the TPDOs answering it.

        A joint missing from `torques` gets zero torque; a drive that is not in
        Operation enabled is always sent zero. Returns per joint name the feedback, or
        None if its TPDOs did not arrive within the timeout.
        """
        with self._lock:
            clock = self._clock
            if clock is None:
                self.time += self.period
            else:  # the first cycle at one period, as counted
                now = clock()
                if self._clock_origin is None:
                    self._clock_origin = now - self.period
                self.time = now - self._clock_origin
                if self._traced is not None and clock is time.monotonic:
                    # the trace stamps this cycle's SYNC with the reading the network
                    # time comes from: a replay's network time is then this one, and
                    # its heartbeat verdicts the same (stamped at the send, a loaded
                    # machine's few ms between the two moved them)
                    self._traced.sync_at = now
            self.cycles += 1
            self._drain()
            send, pack = self._io.send, _RPDO1.pack
            enabled = self.enabled
            for d in self.drives:
                if d.seen1 > 1:  # since the last SYNC: two devices answer as this node?
                    d.doubled += 1
                    if d.doubled >= DOUBLED_SYNCS:
                        self._doubled(d)
                elif d.doubled:
                    d.doubled = 0
                d.seen1 = 0
                value = 0
                # (enabled: bring-up has built every drive's scale from its configuration)
                if enabled and d.state in _TORQUE_STATES and (scale := d.scale) is not None:
                    value = scale.permille(torques.get(d.name, 0.0))
                try:
                    send(frame(d.rpdo1_id, pack(d.controlword, value)))
                except can.CanError as exc:
                    self._bus_error(f"send 0x{d.rpdo1_id:03X} failed: {exc}")
                d.got1 = d.got2 = False
            if self.time >= self._next_heartbeat:
                self._next_heartbeat = self.time + self.heartbeat_period
                with contextlib.suppress(can.CanError):
                    send(frame(self._heartbeat_id, _HEARTBEAT_OPERATIONAL))
            try:
                send(frame(od.SYNC_COB_ID))
            except can.CanError as exc:
                self._bus_error(f"SYNC send failed: {exc}")
            if self._sync_interval_source is None:
                now = time.perf_counter()
                last, self._last_sync = self._last_sync, now
                if last is not None:
                    self.sync_interval = now - last
            if self.after_sync is not None:
                self.after_sync()
            if self._sync_interval_source is not None:
                self.sync_interval = self._sync_interval_source()
            if self._collect():
                self._bus_failing = False
            if self._traced is not None:
                self._traced.answered()
            heartbeats = self.heartbeats
            if self.time > heartbeats.quiet_until:
                heartbeats.check(self.time)
            feedback, out = self._feedback, {}
            for d in self.drives:  # a loop: a comprehension is one more frame per cycle
                out[d.name] = feedback(d)
            return out

    def _collect(self) -> bool:
        """Read the TPDOs answering this SYNC; True if all of them came."""
        pending = 2 * len(self.drives)
        # with a synchronous pump every answer is queued already: poll, never wait
        synchronous = self.after_sync is not None
        deadline = 0.0 if synchronous else time.monotonic() + self.tpdo_timeout
        recv, tpdos = self._io.recv, self._tpdo_dispatch
        unpack1, unpack2 = _TPDO1.unpack, _TPDO2.unpack
        timeout = 0.0
        while pending > 0:
            if not synchronous:
                timeout = max(deadline - time.monotonic(), 0.0)
            try:
                msg = recv(timeout)
            except can.CanError as exc:
                self._bus_error(f"receive failed: {exc}")
                return False
            if msg is None:
                return False
            entry = tpdos.get(msg.arbitration_id)
            if entry is None or msg.is_remote_frame or msg.is_extended_id or msg.is_error_frame:
                # EMCY, heartbeat, other traffic (socketcan gives an error frame its
                # error class as the id: 0x181 is RESTARTED | BUSERROR | TX_TIMEOUT)
                self._handle_frame(msg)
                continue
            d, n = entry
            data = msg.data
            if n == 1:
                if len(data) != 8:
                    self._malformed(d, 1, msg)
                    continue
                d.counts = unpack1(data)
                d.seen1 += 1
                if not d.got1:
                    pending -= 1
                    d.got1 = True
            else:
                if len(data) != 4:
                    self._malformed(d, 2, msg)
                    continue
                d.status = unpack2(data)
                if not d.got2:
                    pending -= 1
                    d.got2 = True
        return True

    def _malformed(self, d: DriveNode, n: int, msg: can.Message) -> None:
        expected = 8 if n == 1 else 4
        self.report(
            d.node,
            "bus",
            f"{d.joint.name}: TPDO{n} (0x{msg.arbitration_id:03X}) has {len(msg.data)} bytes, "
            f"expected {expected}; ignored",
        )

    def _feedback(self, d: DriveNode) -> JointFeedback | None:
        got1, got2 = d.got1, d.got2
        if not (got1 or got2) or d.counts is None or d.status is None:
            return None
        statusword, torque = d.status
        if statusword == d.decoded_statusword:
            state = d.decoded_state
        else:
            state = d.decoded_state = cia402.state_from_statusword(statusword)
            d.decoded_statusword = statusword
        if state != d.state:
            self.report(d.node, "state", f"{d.name}: {d.state} -> {state}", statusword)
            if d.state == cia402.OPERATION_ENABLED and d.controlword == cia402.CW_ENABLE_OPERATION:
                # told to stay in Operation enabled, it left: unasked
                self._left_enabled(d, state)
                if not self.enabled:
                    # in a fault reset or a walk (an Enable), where no statusword check
                    # of the loop's runs: a fault reported, which refuses the Enable
                    self.report(
                        d.node, "drive",
                        f"{d.name}: left Operation enabled unasked ({state}, statusword "
                        f"0x{statusword:04X}) during an Enable", statusword,
                    )  # fmt: skip
            d.state = state
        scale = d.scale
        if scale is None:
            return None  # not configured yet: no units to read the counts in
        motor, output = d.counts
        return JointFeedback(
            scale.q(output),
            scale.q_motor(motor, d.motor_offset),
            scale.torque(torque),
            statusword,
            state,
            got1 and got2,
        )

    # --- bring-up ------------------------------------------------------------------
    def nmt(self, command: NmtCommand, node: int = 0) -> None:
        """Send an NMT command (node 0: all nodes)."""
        self._send(od.NMT_COB_ID, bytes([command, node]))
        self._service()

    def sdo(self, node: int) -> SdoClient:
        return self._sdo[node]

    def bring_up(self) -> None:
        """SDO configuration, NMT start, state machine to Operation enabled.

        Raises DriveError naming the node and the step that failed; the drives are
        then left disabled (zero torque, controlword disable voltage).
        """
        with self._lock, self._capturing(restart=True):
            bringup.bring_up(self)

    def enable(self) -> None:
        """Walk every drive to Operation enabled (zero torque meanwhile)."""
        with self._lock:
            bringup.enable(self)

    def fault_reset(self) -> None:
        """Fault reset (rising edge of 0x6040 bit 7) on every drive in Fault, then
        Operation enabled for all; a drive that rebooted is configured again first.
        Raises DriveError if a drive answers and its fault persists; a silent drive is
        reported as an event and left to the loop's stale-feedback check."""
        with self._lock, self._capturing(restart=False):
            bringup.fault_reset(self)

    # --- trial traces (controller/canopen/trace.py) -------------------------------------
    @contextlib.contextmanager
    def _capturing(self, restart: bool) -> Iterator[None]:
        io = self._traced
        if io is None:
            yield
            return
        if restart:
            self._preamble = []
        io.capture, io.capture_limit = self._preamble, PREAMBLE_LIMIT
        try:
            yield
        finally:
            io.capture = None

    def open_trial_trace(self, path: Path) -> TrialTrace | None:
        """A trial trace at `path`, the bring-up already in it; None when this network
        does not trace (hardware.can.trace unset). Any thread; raises TraceError."""
        if self._traced is None:
            return None
        with self._lock:  # the copy only changes under it (bring-up, fault reset)
            preamble = list(self._preamble)
        complete = len(preamble) < PREAMBLE_LIMIT
        return TrialTrace.open(path, preamble, complete, self.settings.trace)

    def attach_trial_trace(self, trial: TrialTrace) -> dict[str, Any]:
        """From the next cycle on every frame also goes to `trial` (call between two
        cycles, in the cycling thread). Returns the sidecar's "trace" entry."""
        with self._lock:
            io = self._traced
            assert io is not None, "open_trial_trace() gave this trace"
            io.trial, self._trial = trial.writer, trial
            return {
                "file": trial.path.name,
                "first_sync": trial.preamble_syncs + 1,
                "complete_bring_up": trial.complete_preamble,
                "session_trace": self.settings.trace,
                "session_first_sync": self.cycles + 1,
            }

    def detach_trial_trace(self) -> TrialTrace | None:
        """Stop writing the trial trace (between two cycles); the caller closes it."""
        with self._lock:
            trial, self._trial = self._trial, None
            if self._traced is not None:
                self._traced.trial = None
            return trial

    @property
    def trial_trace_error(self) -> str | None:
        """Why the running trial's trace stopped, if it did."""
        trial = self._trial
        return trial.writer.error if trial is not None else None

    # --- shutdown ------------------------------------------------------------------
    def disable_all(self) -> None:
        """Zero torque, then controlword shutdown and disable voltage, on every drive.

        Safe to call twice, after close(), and from finally/atexit/signal handlers or
        another thread: it never raises, never waits for an answer, and waits at most
        DISABLE_LOCK_WAIT_S for a cycle or an enable in progress (which it aborts).
        """
        acquired = self._lock.acquire(timeout=DISABLE_LOCK_WAIT_S)
        try:
            self.disable_requested = True
            self.enabled = False
            for cw in (cia402.CW_SHUTDOWN, cia402.CW_DISABLE_VOLTAGE):
                for d in self.drives:
                    d.controlword = cw
                    self._send_quietly(d.rpdo1_id, struct.pack(od.RPDO1_FORMAT, cw, 0))
                self._send_quietly(od.SYNC_COB_ID, b"")
                if acquired:  # the simulator's pump is not for two threads at once
                    with contextlib.suppress(Exception):  # a shutdown path must not raise
                        self._service()
            # and by SDO, which also reaches a drive that left NMT Operational
            for d in self.drives:
                self._disable_by_sdo(d)
            if acquired:
                with contextlib.suppress(Exception):
                    self._service()
        finally:
            if acquired:
                self._lock.release()

    def _beat_while_waiting(self) -> None:
        """The host heartbeat, when due, while an SDO answer is awaited (bring-up of a
        rebooted drive takes some fifty requests: the other drives' watch of the host
        tripped during them). Real drives only, once the first cycle has started it."""
        clock, origin = self._clock, self._clock_origin
        if clock is None or origin is None:
            return
        now = clock() - origin
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.heartbeat_period
            self._send_quietly(self._heartbeat_id, _HEARTBEAT_OPERATIONAL)

    def _foreign_nmt(self, data: bytearray) -> None:
        """Another device's NMT command: any but start takes the drives it names out of
        Operational at once, so they are disabled at once (their next heartbeat says so
        only up to one 0x1017 period later, and they held their torque meanwhile)."""
        if len(data) != 2 or data[0] == NmtCommand.START:
            return
        try:
            command = NmtCommand(data[0])
        except ValueError:
            return  # a command no drive acts on
        name = nmt_command_name(command)
        for d in self.drives:
            if data[1] in (0, d.node):
                why = f"another device sent NMT {name} (0x000 {bytes(data).hex(' ')})"
                self._left_operational(d, why, stopped=command == NmtCommand.STOP)

    def _left_operational(self, d: DriveNode, why: str, stopped: bool) -> None:
        """A drive out of NMT Operational (another device's NMT command, its own
        communication error) ignores RPDOs and holds the last target torque it got:
        only an SDO reaches it, and a stopped drive answers SDOs only once sent back to
        pre-operational. Disabled by SDO, and a fault."""
        if stopped:
            self._send_quietly(od.NMT_COB_ID, bytes([NmtCommand.ENTER_PRE_OPERATIONAL, d.node]))
        self._disable_by_sdo(d)
        self.report(
            d.node,
            "nmt",
            f"{d.joint.name}: {why}: it ignores the zero torque sent by RPDO; disabled by "
            "SDO (0x6040 = 0)",
        )

    def _left_enabled(self, d: DriveNode, state: str) -> None:
        """`d` left Operation enabled unasked, now in `state` (a quick stop from
        elsewhere, a fault): the enable command of the next RPDOs would take it back by
        itself (from Quick stop active, transition 16; from Switched on, 4). Out of a
        fault only a fault reset takes it; from any other state its RPDOs say disable
        voltage from now on. An SDO write says so too (it reaches a drive that takes no
        RPDO; a real drive acts on it some milliseconds later, after the next SYNCs): it
        stays off until an Enable walks it up."""
        if state not in bringup.FAULT_STATES:
            d.controlword = cia402.CW_DISABLE_VOLTAGE
            d.disabled_unasked = True
        self._disable_by_sdo(d)

    def _disable_by_sdo(self, d: DriveNode) -> None:
        """Controlword disable voltage by an SDO write, not waited for: it reaches a
        drive in any NMT state but stopped (a pre-operational one ignores RPDOs). A
        real drive acts on it some milliseconds later: the next Enable writes it again
        and waits for the answer first (bringup.enable), so that this one cannot land
        after the walk and disable the drive again."""
        if self.closed:
            return
        d.sdo_disable_pending = True
        with contextlib.suppress(Exception):  # a shutdown path must not raise
            self._sdo[d.node].send_download(od.CONTROLWORD, cia402.CW_DISABLE_VOLTAGE)

    def _send_quietly(self, arbitration_id: int, data: bytes) -> None:
        if self.closed:
            return
        with contextlib.suppress(Exception):  # the bus may already be gone
            self._io.send(frame(arbitration_id, data))

    def close(self) -> None:
        """Disable the drives, stop their host-heartbeat watch, return them to
        pre-operational. Never raises; safe to call twice. Does not shut the bus."""
        with self._lock:
            if self.closed:
                return
            self.disable_all()
            for d in self.drives:
                sdo = self._sdo[d.node]
                saved, sdo.timeout = sdo.timeout, min(sdo.timeout, 0.05)
                try:
                    # A clean exit must not leave the drives to fault on our silence, but
                    # a drive still enabled keeps that watch: the host's silence is then
                    # what disables it
                    sdo.download(od.CONTROLWORD, cia402.CW_DISABLE_VOLTAGE)
                    state = cia402.state_from_statusword(sdo.upload_int(od.STATUSWORD))
                    if state in _POWERED_STATES:
                        still = f"{d.joint.name}: on close: still in {state}"
                        self.report(d.node, "state", f"{still}; its host-heartbeat watch stays")
                    else:
                        sdo.download(od.CONSUMER_HEARTBEAT_TIME_1, 0)
                except (SdoError, can.CanError) as exc:
                    self.report(d.node, "bus", f"{d.joint.name}: on close: {exc}")
                finally:
                    sdo.timeout = saved
            self._send_quietly(od.NMT_COB_ID, bytes([NmtCommand.ENTER_PRE_OPERATIONAL, 0]))
            with contextlib.suppress(Exception):
                self._service()
            self.closed = True
            # every exit path comes through here (stop, a fault's end of run, SIGTERM's
            # unwinding): the files get their last container and their header
            trial, self._trial = self._trial, None
            if trial is not None:
                trial.close()
            if self.trace is not None:
                self.trace.close()

    # --- introspection -------------------------------------------------------------
    @property
    def trace_error(self) -> str | None:
        """Why the hardware.can.trace file stopped, if it did."""
        return self._traced.error if self._traced is not None else None

    def drive_config(self) -> dict[str, dict[str, Any]]:
        """Per joint name, the drive's own motor, sensor and gear configuration as read
        at bring-up (drive_config.DriveConfiguration.as_dict()); {} before it."""
        return {
            d.name: {"node": d.node, **d.drive_config.as_dict()}
            for d in self.drives
            if d.drive_config is not None
        }

    def torque_limit_problems(self, torque_limit: float) -> list[DriveError]:
        """One error per drive brought up that cannot deliver `torque_limit` (Nm motor
        side, control.torque_limit): drive_config.torque_limit_problem."""
        return [
            DriveError(d.node, line)
            for d in self.drives
            if d.drive_config is not None
            and (line := torque_limit_problem(torque_limit, d.joint.name, d.drive_config))
        ]

    def joint_names(self) -> list[str]:
        return [d.joint.name for d in self.drives]

    def state_of(self, name: str) -> str:
        return self.by_name[name].state
