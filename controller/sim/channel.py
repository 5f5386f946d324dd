"""SimulatedBus: the slave side of a `virtual` channel, one SimulatedDrive per joint.

Nothing runs in a thread: `pump()` processes every pending frame synchronously (SDO,
NMT, RPDO, heartbeats) and, on SYNC, ticks each drive (controller/sim/drive.py). The
master calls it through `DriveNetwork(after_sync=...)`, so its code path is the one
used with real drives, and a headless run is deterministic. `advance()` lets drive time
pass without SYNC (a host that stopped altogether).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping

import can

from controller.canopen import od
from controller.canopen.frames import frame
from controller.config import SIM_CHANNEL, JointParams, Params
from controller.sim.bus import open_virtual
from controller.sim.drive import Plant, SimulatedDrive
from controller.sim.od import (
    FACTORY,
    FactoryConfiguration,
)
from controller.sim.timing import SyncClock

_SYNC_COB_ID = od.SYNC_COB_ID


class SimulatedBus:
    """The slave side of a `virtual` channel with a simulated drive per present joint."""

    def __init__(
        self,
        params: Params,
        channel: str | None = None,
        plants: Mapping[str, Plant] | None = None,
        wall_clock: bool = False,
        factory: FactoryConfiguration = FACTORY,
        factories: Mapping[str, FactoryConfiguration] | None = None,
    ) -> None:
        """`factory`: how every drive is commissioned (maxon's values for this actuation
        unit unless given); `factories`: per joint name, drives commissioned otherwise.
        `wall_clock`: the plants advance by the elapsed wall time between SYNCs (a
        paced loop's jitter reaches them); else by the period, with the late SYNCs of
        `sim.late_fraction` injected (controller/sim/timing.py)."""
        self.params = params
        self.channel = channel or params.hardware.can.channel or SIM_CHANNEL
        # its own end of the channel: a SimVirtualBus, whose deliver() hands the drives'
        # frames to every other bus on the channel the way VirtualBus.send would
        self.bus = open_virtual(self.channel)
        self._pending = self.bus.pending  # drained by pump() directly, if it is a deque
        self._master_buses: list[can.BusABC] = []
        # frames the drives send while pump() runs, delivered when it returns (_send)
        self._outbox: list[can.Message] = []
        period = 1.0 / params.control.rate_hz
        plants = dict(plants or {})
        self.drives: dict[str, SimulatedDrive] = {}
        self._pumping = False
        for j in params.hardware.joints:
            if not j.present:
                continue
            unit = (factories or {}).get(j.name, factory)
            plant = plants.get(j.name) or _default_plant(params, unit)
            delayed = params.sim.drive_timing == "epos4"
            drive = SimulatedDrive(j, plant, self._send, period, unit, delayed=delayed)
            drive.on_cob_ids_changed = self._rebuild_dispatch
            self.drives[j.name] = drive
        self.by_node = {d.node: d for d in self.drives.values()}
        self._drive_list = list(self.by_node.values())
        self.frames_received = 0
        # the drive time between the last two SYNCs: the master's clock in a synchronous
        # run, whose late SYNCs are injected here (controller/sim/timing.py)
        self.last_interval = period
        # None: every SYNC is one drive period after the previous one
        self.clock = (
            SyncClock(params.sim, wall=wall_clock)
            if wall_clock or params.sim.late_fraction > 0.0
            else None
        )
        self._rebuild_dispatch()

    def __enter__(self) -> SimulatedBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def drive(self, key: str | int) -> SimulatedDrive:
        """By joint name or node id."""
        return self.drives[key] if isinstance(key, str) else self.by_node[key]

    def _send(self, cob_id: int, data: bytes) -> None:
        # The drives send 4 of the 7 frames of a cycle: the same frame object, stamped,
        # into every other queue of the channel (bus.deliver), without VirtualBus.send's
        # layers; the master's python-can recv() reads it as any frame.
        msg = self.bus.stamp(frame(cob_id, data))
        if self._pumping:
            # Nobody reads the channel until pump() returns (the synchronous master
            # waits for it; a reader in another thread sees the frames a little later,
            # in the same order): one lock per queue for all of them
            self._outbox.append(msg)
        else:
            self.bus.deliver((msg,))

    def _rebuild_dispatch(self) -> None:
        """COB-ID -> handler(data) for every frame the drives listen to but SYNC, in the
        precedence of the CiA 301 services: SYNC, NMT and heartbeats before SDO/RPDO
        COB-IDs (an RPDO configured onto one of those ids is never dispatched)."""
        if not hasattr(self, "by_node"):
            return
        table: dict[int, Callable[[bytes], None]] = {}
        rpdo_handlers = set()
        for d in self.by_node.values():
            table[od.sdo_rx_cob_id(d.node)] = d.on_sdo
            for cob, n in d.rpdo_cob_ids().items():
                table[cob] = handler = functools.partial(d.on_rpdo, n)
                rpdo_handlers.add(handler)
        for producer in range(1, 0x80):
            table[0x700 + producer] = functools.partial(self._on_heartbeat, producer)
        table[od.NMT_COB_ID] = self._on_nmt
        table.pop(od.SYNC_COB_ID, None)  # SYNC: pump() ticks the drives itself
        self._dispatch = table
        # the entries that stayed RPDOs: pump() hands them the frame's data as it is
        self._rpdo_dispatch = {cob: h for cob, h in table.items() if h in rpdo_handlers}

    def _on_nmt(self, data: bytes) -> None:
        if len(data) == 2:
            for d in self._drive_list:
                if data[1] in (0, d.node):
                    d.on_nmt(data[0])

    def _on_heartbeat(self, producer: int, data: bytes) -> None:
        for d in self._drive_list:
            d.on_heartbeat(producer, data)

    def pump(self) -> None:
        """Process every pending frame now (re-entrant calls return at once)."""
        if self._pumping:
            return
        self._pumping = True
        received = 0
        try:
            recv, dispatch, pending = self._recv_nowait, self._dispatch, self._pending
            rpdos, drives = self._rpdo_dispatch, self._drive_list
            while True:
                if pending is not None:  # _recv_nowait(), inlined
                    if not pending:
                        break
                    msg = pending.popleft()
                elif (got := recv()) is None:
                    break
                else:
                    msg = got
                received += 1
                if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
                    continue
                cob = msg.arbitration_id
                if cob == _SYNC_COB_ID:  # a third of the frames: no lookup, no data copy
                    clock = self.clock
                    if clock is None:
                        for d in drives:
                            # a bus-off drive hears no SYNC (tick() knows), but its time passes
                            d.tick(d.period, True)
                    elif drives:
                        interval = clock.interval(drives[0].period)
                        self.last_interval = interval
                        for d in drives:
                            d.tick(interval, True)
                    continue
                handler: Callable[[bytes | bytearray], None] | None = rpdos.get(cob)
                if handler is not None:
                    # An RPDO (two thirds of the frames) latches the frame's data without
                    # a copy: a Frame is never changed after its send, and any other
                    # message in this queue is VirtualBus.send's private deep copy.
                    handler(msg.data)
                    continue
                service = dispatch.get(cob)
                if service is not None:
                    service(bytes(msg.data))
                    # an SDO write may have moved an RPDO
                    dispatch, rpdos = self._dispatch, self._rpdo_dispatch
        finally:
            self.frames_received += received
            self._pumping = False
            if self._outbox:
                out, self._outbox = self._outbox, []
                self.bus.deliver(out)

    def _recv_nowait(self) -> can.Message | None:
        # pump() takes the frames straight off the bus's deque where it has one (this
        # side is its only reader); otherwise through python-can's recv
        pending = self._pending
        if pending is not None:
            return pending.popleft() if pending else None
        return self.bus.recv(timeout=0.0)

    def advance(self, seconds: float) -> None:
        """Let drive time pass without SYNC (plants step with what they apply)."""
        for d in self.by_node.values():
            steps = max(1, round(seconds / d.period))
            for _ in range(steps):
                d.tick(d.period, sync=False)

    def master_network(self, joints: list[JointParams] | None = None):  # -> DriveNetwork
        """A DriveNetwork on a second bus of this channel, pumped by this simulator.

        The bus is a bus.SimVirtualBus: a python-can VirtualBus whose recv/send
        skip python-can's generic layers in this synchronous, single-threaded use."""
        from controller.canopen.network import DriveNetwork, NetworkSettings

        bus = open_virtual(self.channel)
        self._master_buses.append(bus)
        joints = joints if joints is not None else self.params.hardware.joints
        # a synchronous run's SYNCs go out on the simulator's schedule; a paced one's
        # (wall clock) on the master's own, which it measures
        interval = None if self.clock is not None and self.clock.wall else self._interval
        return DriveNetwork(
            bus,
            joints,
            NetworkSettings.of(self.params),
            after_sync=self.pump,
            sync_interval=interval,
        )

    def _interval(self) -> float:
        return self.last_interval

    def close(self) -> None:
        for bus in self._master_buses:
            bus.shutdown()
        self._master_buses.clear()
        self.bus.shutdown()


def _default_plant(params: Params, factory: FactoryConfiguration) -> Plant:
    from controller.sim.plant import JointPlant

    return JointPlant(params.sim, factory.gear_ratio)  # the gear the drive is set up for
