"""Replay of a CAN trace through the master's own decoding (`exoassist replay-can`).

The recorded frames are read with python-can's `can.LogReader` and handed, in their
order, to a DriveNetwork of the same config on a `ReplayBus`: each recorded SYNC is one
`DriveNetwork.cycle()`, whose `recv()` calls get the frames the master received before
and after that SYNC, so the TPDOs, EMCYs, heartbeats and boot-ups go through the very
code the loop runs (TPDO unpacking, `JointScale`, the CiA 402 state, the heartbeat watch)
and the SafetySupervisor makes the same fault decisions from them. What the master sent
is taken from the trace, not recomputed: the RPDOs give the torque commands, the SDO
answers the drive's configuration (`bringup.adopt`), NMT start the encoder alignment
(`bringup.align`). A frame is the master's by its COB-ID (NMT, SYNC, RPDO1 and SDO
requests of the config's nodes, the host's heartbeat), so a trace taken by another
device on the bus (candump) replays too.

Which received frames answered which SYNC: in the master, the TPDO collection after a
SYNC ends when every TPDO came, or at the tpdo_timeout on real drives; the rest is read
at the start of the next cycle (a late TPDO, ignored). The replay ends each collection
the same way: at the next frame the master sent, once every TPDO came, and for a trace
of real drives (hardware.kind = "can") at the first frame stamped later than the SYNC
plus hardware.can.tpdo_timeout_periods. The master's own trace makes that exact: it
stamps each frame when the master sent or read it, and an answer it took after its
deadline (its thread woke late) at the deadline (frames.TracedBus). With the simulator
the master reads every answer before it sends again. A trace taken outside the master
(candump) has the bus's times: a TPDO that arrived after the deadline but was still
taken, because the master's thread woke late, is counted late there.

The fault checks run from the SYNC after the one that ends a CiA 402 walk (every RPDO
says Enable operation and every drive answers Operation enabled: where bring-up hands
over to the loop) and stop at an RPDO with any other controlword (disable, walk, fault
reset). A new walk after such a stop is the clinician's Enable: the latched faults are
cleared as the loop's enable() clears them. An Enable that leaves no frame of its own
(no drive was in Fault) is not seen: a fault of the same kind and joint after it is
not reported again. Overrun (late cycles) is not checked: a trace does not show the
pacing the loop saw.
"""

from __future__ import annotations

import dataclasses
import math
import struct
from collections import Counter, deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from controller.canopen import cia402, od
from controller.canopen.bringup import adopt, align
from controller.canopen.drive_config import OBJECTS, DriveConfiguration, mismatches
from controller.canopen.network import DriveNetwork, NetworkSettings
from controller.canopen.nmt import NmtCommand
from controller.canopen.node import DriveNode, JointFeedback
from controller.canopen.sdo import describe_abort, expedited_upload
from controller.config import Params
from controller.safety import SafetySupervisor, reset_reports

_RPDO1 = struct.Struct(od.RPDO1_FORMAT)
STAMP_RESOLUTION_S = 5e-6  # BLF keeps ns, ASC and candump logs µs
_OBJECTS = {(o.index, o.subindex): o for o in OBJECTS}
# per-node counts of the summary, by COB-ID function code
_FUNCTIONS = {
    0x080: "emcy",
    0x180: "tpdo1",
    0x280: "tpdo2",
    0x200: "rpdo1",
    0x580: "sdo_answer",
    0x600: "sdo_request",
    0x700: "heartbeat",
}


class TraceReadError(ValueError):
    """A trace that cannot be opened at all; the message names the file and why."""


@dataclass
class Command:
    controlword: int
    permille: int
    torque: float  # Nm, motor side, joint direction (JointScale.torque); NaN unscaled


@dataclass
class SyncRow:
    """One recorded SYNC and what the master made of it."""

    sync: int  # counted from 1 in the trace
    time: float  # s since the trace's first frame
    t: float | None  # the loop's time (s) if the loop was cycling, else None
    feedback: dict[str, JointFeedback | None]
    commands: dict[str, Command | None]  # the RPDO1 sent before this SYNC


@dataclass
class ReplayFault:
    sync: int
    time: float
    t: float | None
    kind: str
    joint: str | None
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "sync": self.sync, "time": self.time, "t": self.t,
            "kind": self.kind, "joint": self.joint, "reason": self.reason,
        }  # fmt: skip


@dataclass
class ReplayResult:
    path: str
    frames: int = 0
    syncs: int = 0
    nodes: dict[int, Counter[str]] = field(default_factory=dict)
    foreign: int = 0  # not CANopen traffic of the config's nodes (other ids, extended,
    # remote, error frames): the master ignores them too
    malformed: int = 0  # the master's frames that do not decode (an RPDO1 of the wrong size)
    rows: list[SyncRow] = field(default_factory=list)
    faults: list[ReplayFault] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)  # the trace or config problems
    sdo_aborts: list[str] = field(default_factory=list)  # the drives' refusals, in order
    truncated: str | None = None  # why reading stopped before the end of the file
    network: DriveNetwork | None = None  # the master replayed through, as it ended

    def summary(self) -> dict[str, Any]:
        return {
            "trace": self.path,
            "frames": self.frames,
            "syncs": self.syncs,
            "loop_cycles": sum(1 for r in self.rows if r.t is not None),
            "nodes": {str(n): dict(sorted(c.items())) for n, c in sorted(self.nodes.items())},
            "foreign_frames": self.foreign,
            "malformed_frames": self.malformed,
            "truncated": self.truncated,
            "errors": self.errors,
            "sdo_aborts": self.sdo_aborts,
            "faults": [f.to_dict() for f in self.faults],
        }


class ReplayBus:
    """The replaying master's FrameBus: recv() returns the frames queued for the part
    of the cycle in progress (before the SYNC: `before`; after it: `after`), send() only
    notes that the SYNC went out (what the master sent is read from the trace)."""

    def __init__(self) -> None:
        self.before: deque[can.Message] = deque()
        self.after: deque[can.Message] = deque()
        self.collecting = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == od.SYNC_COB_ID:
            self.collecting = True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        queue = self.after if self.collecting else self.before
        return queue.popleft() if queue else None

    def end_cycle(self) -> None:
        """What the collection left (it had every TPDO) is read at the next cycle's start."""
        self.collecting = False
        self.before.extendleft(reversed(self.after))
        self.after.clear()


def read_trace(path: Path) -> tuple[Iterator[can.Message], list[str]]:
    """The frames of `path` (python-can's reader for its suffix), lazily; the list gets
    why reading stopped early, if it does. TraceReadError if it cannot be opened."""
    if not path.is_file():
        raise TraceReadError(f"{path}: no such file")
    try:
        reader = can.LogReader(str(path))
    except Exception as exc:  # an unknown suffix, a header that is not one
        raise TraceReadError(f"{path}: cannot read it as a CAN trace: {exc}") from None
    stopped: list[str] = []

    def frames() -> Iterator[can.Message]:
        n = 0
        try:
            for msg in reader:
                n += 1
                yield msg
        except Exception as exc:  # a damaged file
            stopped.append(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
        finally:
            stop = getattr(reader, "stop", None)
            if callable(stop):
                stop()
        if not stopped and isinstance(reader, can.BLFReader):
            # python-can reads a BLF up to where it ends (a cut container in part) and
            # stops there without a word; the header, written whole on close, tells
            announced = reader.object_count
            if announced == 0 and n > 0:
                stopped.append(
                    "the file was never closed (a kill, a power cut): its header is "
                    "empty, the frames after the last complete container are lost"
                )
            elif announced > n:
                stopped.append(f"cut short: the header announces {announced} frames, {n} read")

    return frames(), stopped


class _Replay:
    def __init__(self, params: Params, result: ReplayResult) -> None:
        self.params = params
        self.result = result
        self.bus = ReplayBus()
        # never trace the replay: hardware.can.trace may name the very file replayed
        settings = dataclasses.replace(NetworkSettings.of(params), trace=None)
        # real drives' network time is the drives' (the loop's clock): here the SYNCs'
        # stamps; a simulated run's counts periods, as the simulator's drives do
        self._sync_time = 0.0
        clock = (lambda: self._sync_time) if params.hardware.kind == "can" else None
        self.net = DriveNetwork(self.bus, params.hardware.joints, settings, clock=clock)  # type: ignore[arg-type]
        self.drives = {d.node: d for d in self.net.drives}
        self.host_heartbeat = od.heartbeat_cob_id(settings.host_node_id)
        joints = [j for j in params.hardware.joints if j.present]
        self.safety = SafetySupervisor(
            params.safety, [j.name for j in joints], {j.node_id: j.name for j in joints}
        )
        self.dt = settings.period_s
        # real drives: a frame stamped later than this after its SYNC was read as late
        # (the master stamps what it took as an answer within it: frames.TracedBus); the
        # margin covers the file's time resolution, far less than a cycle's computation
        self.deadline = (
            settings.tpdo_timeout_periods * settings.period_s + STAMP_RESOLUTION_S
            if params.hardware.kind == "can"
            else math.inf
        )
        self.sdo_values: dict[int, dict[Any, int]] = {n: {} for n in self.drives}
        self.starting: list[DriveNode] = []
        self.commands: dict[str, Command | None] = {}
        self.walk_ok = True  # every RPDO of this cycle said Enable operation
        self.armed = False  # the loop is cycling
        self.arms = 0
        self.loop_cycles = 0
        self.t0: float | None = None

    # --- the frames, in their order ------------------------------------------------
    def run(self, frames: Iterable[can.Message]) -> None:
        pending: deque[can.Message] = deque()  # received, not yet handed to the master
        it = iter(frames)
        msg = next(it, None)
        while msg is not None:
            self._count(msg)
            if not self._is_ours(msg):
                pending.append(msg)
                msg = next(it, None)
                continue
            cob = msg.arbitration_id
            if cob == od.SYNC_COB_ID:
                self.bus.before.extend(pending)
                pending.clear()
                sync_time = msg.timestamp
                msg = next(it, None)
                # the collection: what came after the SYNC up to the master's next frame
                while msg is not None and not self._is_ours(msg):
                    self._count(msg)
                    if msg.timestamp - sync_time > self.deadline:
                        pending.append(msg)  # after the deadline: read as late
                    elif pending:
                        pending.append(msg)  # behind a late one, late too
                    else:
                        self.bus.after.append(msg)
                    msg = next(it, None)
                self._cycle(sync_time)
                continue
            if cob & 0x780 == 0x200:
                self._rpdo(msg)
            elif cob == self.host_heartbeat:
                pass  # sent with the RPDOs: what came before is this cycle's drain
            else:  # SDO, NMT: the master handled what it had received between cycles
                while pending:
                    self._between_cycles(pending.popleft())
                self._request(msg)
            msg = next(it, None)
        while pending:
            self._between_cycles(pending.popleft())

    def _between_cycles(self, msg: can.Message) -> None:
        """A frame the master read between two cycles (in an SDO exchange), at the time
        its trace stamped it (the clock its heartbeats are then timed by)."""
        self._sync_time = msg.timestamp
        self.net.handle_frame_between_cycles(msg)

    def _is_ours(self, msg: can.Message) -> bool:
        """Sent by the master (by its COB-ID)."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            return False
        cob = msg.arbitration_id
        if cob in (od.NMT_COB_ID, od.SYNC_COB_ID) or cob == self.host_heartbeat:
            return True
        return cob & 0x780 in (0x200, 0x600) and (cob & 0x7F) in self.drives

    def _count(self, msg: can.Message) -> None:
        r = self.result
        r.frames += 1
        if self.t0 is None:
            self.t0 = msg.timestamp
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            r.foreign += 1
            return
        cob = msg.arbitration_id
        if cob == od.SYNC_COB_ID:
            r.syncs += 1
            return
        node, function = cob & 0x7F, _FUNCTIONS.get(cob & 0x780)
        if cob == od.NMT_COB_ID or cob == self.host_heartbeat:
            node, function = 0, "nmt" if cob == od.NMT_COB_ID else "host_heartbeat"
        elif node not in self.drives or function is None:
            r.foreign += 1
            return
        r.nodes.setdefault(node, Counter())[function] += 1

    # --- what the master sent ------------------------------------------------------
    def _rpdo(self, msg: can.Message) -> None:
        d = self.drives[msg.arbitration_id & 0x7F]
        if len(msg.data) != _RPDO1.size:
            self.result.malformed += 1
            self.commands[d.name] = None
            return
        cw, permille = _RPDO1.unpack(msg.data)
        scale = d.scale
        torque = scale.torque(permille) if scale is not None else math.nan
        self.commands[d.name] = Command(cw, permille, torque)
        # the master's own disable of a drive that left Operation enabled unasked is the
        # loop's (the replay's master decides it too, from the same TPDOs)
        own = d.disabled_unasked and cw == cia402.CW_DISABLE_VOLTAGE
        if cw != cia402.CW_ENABLE_OPERATION and not own:
            # disabled, walking, resetting a fault: not the loop
            self.walk_ok = False
            self.armed = self.net.enabled = False
            d.disabled_unasked = False
        d.controlword = cw  # what the master told the drive: "unasked" is judged by it

    def _request(self, msg: can.Message) -> None:
        cob, data = msg.arbitration_id, bytes(msg.data)
        if cob == od.NMT_COB_ID:
            if len(data) != 2:
                self.result.malformed += 1
                return
            command, node = data
            targets = list(self.drives.values()) if node == 0 else [self.drives.get(node)]
            for d in targets:
                if d is None:
                    continue
                if command == NmtCommand.ENTER_PRE_OPERATIONAL:
                    self.sdo_values[d.node] = {}  # a configuration (or the end) follows
                elif command == NmtCommand.START:
                    self._start(d)
        # an SDO request: its answer (below, in _answer) is what matters

    def _start(self, d: DriveNode) -> None:
        """NMT start: bring-up configured the drive; its first TPDOs align the encoders."""
        values = self.sdo_values[d.node]
        missing = [o for o in OBJECTS if o not in values]
        if missing:
            if d.scale is None:
                self._error(
                    f"{d.name}: the trace has no SDO answer for {missing[0]} before NMT "
                    "start: it does not begin with the bring-up (take it from the start)"
                )
            return
        config = DriveConfiguration(dict(values))
        if problems := config.problems() or mismatches(d.joint, config):
            self._error(
                f"{d.name}: {problems[0]}: the replay's config is not the run's "
                "(give the run's --config and --set)"
            )
        adopt(d, config)
        d.aligned = False
        if d not in self.starting:
            self.starting.append(d)

    def _error(self, text: str) -> None:
        if text not in self.result.errors:
            self.result.errors.append(text)

    # --- one recorded SYNC -----------------------------------------------------------
    def _cycle(self, sync_time: float) -> None:
        net = self.net
        self._sync_time = sync_time
        feedback: dict[str, Any] = net.cycle({})  # Any: what the loop hands on too
        self.bus.end_cycle()
        if self.starting and all([align(d) for d in self.starting]):
            net.heartbeats.started(self.starting, net.time)
            self.starting = []
        t: float | None = None
        if self.armed:
            t = self.loop_cycles * self.dt
            self.loop_cycles += 1
            events = net.events()
            if net.degraded:
                events += net.persistent_faults()
            before = len(self.safety.history)
            self.safety.check_inputs(t, feedback, events, late=False)
            for f in self.safety.history[before:]:
                self.result.faults.append(
                    ReplayFault(self.result.syncs, sync_time - (self.t0 or 0.0), t,
                                f.kind, f.joint, f.reason)
                )  # fmt: skip
        elif self.walk_ok and all(
            f is not None and f.fresh and f.state == cia402.OPERATION_ENABLED
            for f in feedback.values()
        ):
            # walk() is done: the loop's cycles start with the next SYNC
            self.armed = net.enabled = True  # as the master's once the walk is done
            self.arms += 1
            # a second walk is the clinician's enable(): fault reset, the faults cleared
            # unless the reset's reports hold one, as _enable() decides
            if self.arms > 1:
                reported = reset_reports(net.events())
                if net.degraded:
                    reported += net.persistent_faults()
                if not self.safety.blockers(feedback, reported):
                    self.safety.enable()
        self.result.rows.append(
            SyncRow(self.result.syncs, sync_time - (self.t0 or 0.0), t, feedback,
                    {d.name: self.commands.get(d.name) for d in net.drives})
        )  # fmt: skip
        self.commands = {}
        self.walk_ok = True

    def _answer(self, msg: can.Message) -> None:
        cob = msg.arbitration_id
        if cob & 0x780 != 0x580 or msg.is_extended_id:
            return
        node = cob & 0x7F
        if node not in self.drives:
            return
        data = bytes(msg.data)
        if len(data) == 8 and data[0] >> 5 == 4:  # an abort: a bring-up that stopped there
            index, subindex, code = struct.unpack_from("<HBI", data, 1)
            self.result.sdo_aborts.append(
                f"node {node}: 0x{index:04X}:{subindex:02X}: {describe_abort(code)}"
            )
            return
        upload = expedited_upload(msg.data)
        if upload is None:
            return
        index, subindex, data = upload
        obj = _OBJECTS.get((index, subindex))
        if obj is not None:
            try:
                self.sdo_values[node][obj] = od.decode(obj.dtype, data)
            except struct.error:
                self.result.malformed += 1


def replay_trace(path: Path, params: Params) -> ReplayResult:
    """Replay `path` through the master of `params` (its joints, node ids, rates and
    safety thresholds must be the recorded run's). Never raises for the trace's
    content: what cannot be decoded is counted, what stops the reading is `truncated`,
    what does not fit the config is in `errors`. TraceReadError if it cannot be opened."""
    frames, stopped = read_trace(path)
    result = ReplayResult(str(path))
    replay = _Replay(params, result)
    result.network = replay.net
    replay.run(_answers_too(frames, replay))
    if stopped:
        result.truncated = stopped[0]
    if result.frames == 0:
        result.errors.append("the trace holds no frame")
    elif result.syncs == 0:
        result.errors.append(
            "the trace holds no SYNC: it is not a trace of this master's cyclic exchange"
        )
    else:
        silent = [d for d in replay.net.drives if d.node not in result.nodes]
        if silent:
            d = silent[0]
            result.errors.insert(
                0,
                f"node {d.node} ({d.name}) has no frame in the trace: the config's "
                "node ids are not the run's",
            )
    return result


def _answers_too(frames: Iterator[can.Message], replay: _Replay) -> Iterator[can.Message]:
    """Each frame, its SDO answer read on the way: between cycles the master's own SDO
    client took them as they came (the NMT start that follows needs them)."""
    for msg in frames:
        replay._answer(msg)
        yield msg
