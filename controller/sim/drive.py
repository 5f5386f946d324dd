"""A simulated EPOS4-class drive: a CiA 301/402 slave on a python-can `virtual` bus.

`SimulatedDrive` is one node: object dictionary, NMT, SDO server, PDOs and the CiA 402
state machine; on SYNC it steps its plant one period and sends its TPDOs. The channel's
slave side with one drive per joint is controller/sim/channel.py's `SimulatedBus`.

Fault injection (per drive, from any thread; effective at the drive's next SYNC, each
visible to the master in that cycle's feedback or events):

    drive.drop_tpdos(cycles=1, pdo=None)    TPDOs missing -> JointFeedback None / not fresh
    drive.raise_emcy(code=0x2310)           EMCY frame, Fault reaction active -> Fault
    drive.glitch_encoder(sensor, counts, cycles=1)   0x60E4:01 (1) or :02 (2) jumps
    drive.go_bus_off() / recover_bus()      silent: no TPDO, heartbeat, SDO or EMCY;
                                            the drive faults (0x81FD, EMCY on recovery)
    drive.stop_heartbeat() / resume_heartbeat()   only the 0x1017 heartbeat stops
    drive.reboot()                          boot-up heartbeat, factory OD, pre-operational

The SDO server is sdo.SdoServer, the object dictionary od.SimObjectDictionary.

The drive's own protection: once it has heard the host's heartbeat (0x1016), a silence
longer than the consumer time sends EMCY 0x8130 and faults (zero torque); that and
bus-off are communication errors, after which the drive is in NMT pre-operational
(0x1029:01 = 0, maxon's DCF) and takes no PDO until started again. A fault's reaction
is a quick stop (0x605E = 2): Fault reaction active while the motor's speed would ramp
down at 0x6085 (10000 rpm/s), then Fault.
Drive time advances with each SYNC by the 0x60C2 period; `SimulatedBus.advance()`
lets time pass without SYNC (a host that stopped altogether).
"""

from __future__ import annotations

import math
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from controller.canopen import cia402, od
from controller.canopen.drive_config import OBJECTS, DriveConfiguration
from controller.canopen.emcy import build_emcy, error_register_for
from controller.canopen.nmt import NmtCommand, NmtState
from controller.canopen.units import JointScale
from controller.config import JointParams
from controller.sim.od import (
    ABORT_DEVICE_STATE,
    ABORT_INCOMPATIBLE,
    ABORT_PDO_LENGTH,
    FACTORY,
    Entry,
    FactoryConfiguration,
    SdoAbort,
    SimObjectDictionary,
)
from controller.sim.sdo import SdoServer

EMCY_HEARTBEAT = 0x8130
EMCY_BUS_OFF = 0x81FD
EMCY_PDO_LENGTH = 0x8210
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
# Bound once for the per-SYNC path: an IntEnum member or a module attribute is a lookup
# per use (NmtState.OPERATIONAL: ~70 ns on the shared machine, as much as the compare).
_OPERATIONAL = NmtState.OPERATIONAL
_TORQUE_STATES = cia402.TORQUE_STATES
_FAULT = cia402.FAULT
_FAULT_REACTION_ACTIVE = cia402.FAULT_REACTION_ACTIVE
_MODE_CST = od.MODE_CST
_SYNC_COB_ID = od.SYNC_COB_ID
# The consumer-heartbeat check (_check_consumer) is skipped until this long before the
# earliest deadline: far more than the rounding of `t - last` (1e-13 s after hours of
# drive time), so skipping it never hides a timeout the exact check would see.
_CONSUMER_MARGIN_S = 1e-6
_time = time.time


class Plant(Protocol):
    """The mechanics behind a drive (controller.sim.plant.JointPlant is the real one)."""

    motor_angle: float  # rad at the motor shaft (before the gear)
    output_angle: float  # rad at the gear output
    torque_actual: float  # Nm motor side

    def step(self, torque_motor_nm: float, dt: float) -> None: ...


Send = Callable[[int, bytes], None]


class _Tpdo(NamedTuple):
    # a tuple: tick() unpacks it in its TPDO loop, cheaper than attribute reads
    n: int
    cob_id: int
    every: int  # transmission type 1..240: every n-th SYNC
    pack: Callable[..., bytes]  # struct.Struct(...).pack of the mapped objects
    entries: list[Entry]


@dataclass(frozen=True, slots=True)
class _Rpdo:
    fmt: struct.Struct
    size: int
    entries: list[Entry]
    controlword: Entry | None
    synchronous: bool  # transmission type 0..240: latched until the next SYNC


def _format(entries: list[Entry]) -> str:
    return "<" + "".join(od.STRUCT_FORMAT[e.dtype][1] for e in entries)


class SimulatedDrive:
    """One CiA 402 node: object dictionary, NMT, SDO server, PDOs, state machine."""

    def __init__(
        self,
        joint: JointParams,
        plant: Plant,
        send: Send,
        period: float,
        factory: FactoryConfiguration = FACTORY,
        delayed: bool = True,
    ) -> None:
        self.joint = joint
        self.factory = factory  # its motor, sensors and gear, and its power-on values
        self.delayed = delayed  # EPOS4 timing (see tick)
        self.node = joint.node_id
        self.plant = plant
        self._send_raw = send
        self.default_period = period
        self.on_cob_ids_changed: Callable[[], None] = lambda: None
        # the joint's encoders (the same conversions as the master's, inverted), with the
        # resolutions of the sensors this drive has
        self._scale = JointScale.of(joint, DriveConfiguration(factory.values()))
        # fault injection state
        self.bus_off = False
        self.heartbeat_stopped = False
        self._drop: dict[int, int] = {1: 0, 2: 0}
        self._glitch: dict[int, tuple[int, int]] = {}
        self._pending_emcy: list[bytes] = []
        self._injections: deque[Callable[[], None]] = deque()  # thread-safe append/popleft
        self.power_on()

    # --- life cycle ----------------------------------------------------------------
    def power_on(self) -> None:
        """Boot: defaults in the object dictionary, Switch on disabled, boot-up frame."""
        self.od = SimObjectDictionary(self.node, self.factory)
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self.state = cia402.SWITCH_ON_DISABLED
        self.previous_controlword = 0
        # (state, controlword) the last command produced; two attributes, not a tuple
        # built per call (_apply_controlword runs on every SYNC)
        self._settled_state: str | None = None
        self._settled_cw: int | None = None
        self.t = 0.0
        self.error_code = 0
        self.fault_persists = False
        self._reaction_left = 0.0  # s of the fault reaction still to go
        self._motor_zero = self.plant.motor_angle  # incremental: zero where it stands
        self._rpdo_latched: dict[int, bytes | bytearray] = {}
        self._applied_torque = 0.0  # Nm motor side, from the last SYNC on (tick)
        self._sync_count = 0
        self._next_heartbeat = math.inf
        # producer node -> (time of its last heartbeat, 0x1016 timeout), once heard
        self._consumer_armed: dict[int, tuple[float, float]] = {}
        self._consumer_quiet_until = math.inf  # see _rearm_consumer
        self.sdo_server = SdoServer(self.od, self._write)
        e = self.od.entries
        # hot objects, touched on every SYNC
        self._statusword, self._mode_display = e[(0x6041, 0)], e[(0x6061, 0)]
        self._target_torque, self._torque_actual = e[(0x6071, 0)], e[(0x6077, 0)]
        self._sensor_1, self._sensor_2 = e[(0x60E4, 1)], e[(0x60E4, 2)]
        self._rated_torque = e[(0x6076, 0)]  # µNm: the drive scales by its own value
        self._pdo_cache: tuple[list[_Tpdo], dict[int, _Rpdo]] | None = None
        self._update_period()
        self._update_scales()
        self._update_inputs()
        self._send(od.heartbeat_cob_id(self.node), bytes([NmtState.BOOT_UP]))
        self.on_cob_ids_changed()

    def _send(self, cob_id: int, data: bytes) -> None:
        if not self.bus_off:
            self._send_raw(cob_id, data)

    def _update_period(self) -> None:
        """The SYNC period the drive expects: 0x60C2:01 x 10^0x60C2:02 s (or the default)."""
        value = self.od[(0x60C2, 1)]
        self.period = value * 10.0 ** self.od[(0x60C2, 2)] if value else self.default_period

    # --- fault injection (public API) ------------------------------------------------
    # Each call takes effect at the start of the drive's next period (SYNC or advance),
    # in the thread that pumps the bus: safe from a test thread while the loop runs.
    def drop_tpdos(self, cycles: int = 1, pdo: int | None = None) -> None:
        """Send no TPDO1 and/or TPDO2 (pdo=None: both) on the next `cycles` SYNCs."""
        if pdo not in (None, 1, 2):
            raise ValueError("pdo is 1, 2 or None (both)")
        self._injections.append(lambda: self._drop.update(dict.fromkeys(
            (1, 2) if pdo is None else (pdo,), cycles)))  # fmt: skip

    def raise_emcy(self, code: int = 0x2310, persistent: bool = False) -> None:
        """An internal error: EMCY `code`, Fault reaction active, then Fault.

        persistent=True: the cause stays, so a fault reset does not clear it.
        """
        if not 0 < code <= 0xFFFF:
            raise ValueError("an EMCY error code is 0x0001..0xFFFF")

        def fault() -> None:
            self.fault_persists = persistent
            self._enter_fault(code)

        self._injections.append(fault)

    def clear_persistent_fault(self) -> None:
        self._injections.append(lambda: setattr(self, "fault_persists", False))

    def glitch_encoder(self, sensor: int, counts: int, cycles: int = 1) -> None:
        """Add `counts` to 0x60E4:0<sensor> (1 motor, 2 output) for `cycles` SYNCs."""
        if sensor not in (1, 2):
            raise ValueError("sensor is 1 (motor, 0x60E4:01) or 2 (output, 0x60E4:02)")
        self._injections.append(lambda: self._glitch.__setitem__(sensor, (counts, cycles)))

    def go_bus_off(self) -> None:
        """The controller leaves the bus: nothing sent or received; the drive faults."""

        def off() -> None:
            self.bus_off = True
            self._enter_fault(EMCY_BUS_OFF)  # its EMCY is queued: the bus is gone
            self._communication_error()

        self._injections.append(off)

    def recover_bus(self) -> None:
        """Back on the bus: the queued EMCY goes out; the drive stays in Fault."""

        def back() -> None:
            self.bus_off = False
            for data in self._pending_emcy:
                self._send(od.emcy_cob_id(self.node), data)
            self._pending_emcy.clear()

        self._injections.append(back)

    def reboot(self) -> None:
        """The drive resets itself (power glitch, watchdog): boot-up heartbeat, factory
        configuration, pre-operational, incremental encoder from zero."""
        self._injections.append(self.power_on)

    def stop_heartbeat(self) -> None:
        self._injections.append(lambda: setattr(self, "heartbeat_stopped", True))

    def resume_heartbeat(self) -> None:
        self._injections.append(lambda: setattr(self, "heartbeat_stopped", False))

    # --- faults ----------------------------------------------------------------------
    def _enter_fault(self, code: int) -> None:
        register = error_register_for(code)
        self.error_code = code
        self.od[(0x603F, 0)] = code
        self.od[(0x1001, 0)] = register
        for i in range(5, 1, -1):  # 0x1003: newest first
            self.od[(0x1003, i)] = self.od[(0x1003, i - 1)]
        self.od[(0x1003, 1)] = code
        self.od[(0x1003, 0)] = min(5, self.od[(0x1003, 0)] + 1)
        if self.state != cia402.FAULT:
            if self.state != cia402.FAULT_REACTION_ACTIVE:
                self._reaction_left = self._fault_reaction_time()
            self.state = cia402.FAULT_REACTION_ACTIVE
        frame = build_emcy(code, register)
        if self.bus_off:
            self._pending_emcy.append(frame)
        else:
            self._send(od.emcy_cob_id(self.node), frame)
        self._update_statusword()

    def _fault_reaction_time(self) -> float:
        """s the fault reaction lasts (0: one period): 0x605E = 2 (maxon's DCF) is a
        quick stop, which ramps the motor's speed down at 0x6085 (rpm/s; torque here is
        zero meanwhile, as in Fault); 0 leaves the motor free at once. A plant that does
        not model the motor's speed stops at once."""
        if self.od[(0x605E, 0)] != 2:
            return 0.0
        speed = abs(getattr(self.plant, "motor_velocity", 0.0)) * 60.0 / (2.0 * math.pi)
        return speed / self.od[(0x6085, 0)]

    def _communication_error(self) -> None:
        """CiA 301's reaction to a communication error (the host's heartbeat lost,
        bus-off), as 0x1029:01 says, from Operational only: 0 (maxon's DCF) to
        pre-operational, 2 to stopped, 1 no change. Either way no PDO is sent or taken
        until the master starts the drive again."""
        if self.nmt_state != _OPERATIONAL:
            return
        behaviour = self.od[(0x1029, 1)]
        if behaviour == 0:
            self.nmt_state = NmtState.PRE_OPERATIONAL
        elif behaviour == 2:
            self.nmt_state = NmtState.STOPPED

    def _apply_controlword(self, cw: int) -> None:
        if cw == self._settled_cw and self.state == self._settled_state:
            return  # the same command on the state it produced: nothing changes
        new = cia402.next_state(self.state, cw, self.previous_controlword)
        if self.state == cia402.FAULT and new != cia402.FAULT:
            if self.fault_persists or self.bus_off:
                new = cia402.FAULT
            else:
                self.error_code = 0
                self.od[(0x603F, 0)] = 0
                self.od[(0x1001, 0)] = 0
                self._send(od.emcy_cob_id(self.node), build_emcy(0, 0))  # error reset
        self.state = new
        self.previous_controlword = cw
        self._settled_state, self._settled_cw = new, cw
        self._update_statusword()

    def _update_statusword(self) -> None:
        sw = cia402.STATUSWORD_OF_STATE[self.state] | cia402.SW_REMOTE
        if self.state == cia402.OPERATION_ENABLED and self._mode_display.value == od.MODE_CST:
            sw |= cia402.SW_TARGET_REACTED
        self._statusword.value = sw

    # --- frames ----------------------------------------------------------------------
    def on_nmt(self, command: int) -> None:
        if self.bus_off:
            return
        if command == NmtCommand.START:
            self.nmt_state = NmtState.OPERATIONAL
        elif command in (NmtCommand.STOP, NmtCommand.ENTER_PRE_OPERATIONAL):
            if self.state == cia402.OPERATION_ENABLED:
                self._apply_controlword(cia402.CW_DISABLE_VOLTAGE)  # no PDOs: no torque
            self.nmt_state = (
                NmtState.STOPPED if command == NmtCommand.STOP else NmtState.PRE_OPERATIONAL
            )
        elif command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            self.power_on()

    def on_rpdo(self, n: int, data: bytes | bytearray) -> None:
        if self.nmt_state != _OPERATIONAL or self.bus_off:
            return
        rpdo = (self._pdo_cache or self._pdos())[1].get(n)
        if rpdo is None:
            return
        if len(data) != rpdo.size:
            self._enter_fault(EMCY_PDO_LENGTH)
            return
        if rpdo.synchronous:
            self._rpdo_latched[n] = data  # applied at the next SYNC
        else:
            self._apply_rpdo(rpdo, data)

    def _apply_rpdo(self, rpdo: _Rpdo, data: bytes | bytearray) -> None:
        for entry, value in zip(rpdo.entries, rpdo.fmt.unpack(data), strict=True):
            high, low = entry.high, entry.low
            if high is not None and value > high:
                value = high
            if low is not None and value < low:
                value = low
            entry.value = value
        controlword = rpdo.controlword
        if controlword is not None:
            cw = int(controlword.value)
            # _apply_controlword's first check, here: the same command on every SYNC
            if cw != self._settled_cw or self.state != self._settled_state:
                self._apply_controlword(cw)

    def on_heartbeat(self, producer: int, data: bytes) -> None:
        if self.bus_off or len(data) != 1:
            return
        timeout = self._consumer_time(producer)
        if timeout is not None:
            self._consumer_armed[producer] = (self.t, timeout)
            self._rearm_consumer()

    def _rearm_consumer(self) -> None:
        """After any change of _consumer_armed: tick() calls _check_consumer only from
        shortly before the earliest deadline on (the exact check decides)."""
        armed = self._consumer_armed
        self._consumer_quiet_until = (
            min(last + timeout for last, timeout in armed.values()) - _CONSUMER_MARGIN_S
            if armed
            else math.inf
        )

    def _consumer_time(self, producer: int) -> float | None:
        for sub in (1, 2):
            value = self.od[(0x1016, sub)]
            if (value >> 16) & 0x7F == producer and value & 0xFFFF:
                return (value & 0xFFFF) / 1000.0
        return None

    def tick(self, dt: float, sync: bool) -> None:
        """One period of drive time: plant, latched RPDOs, torque, TPDOs, heartbeat.

        As an EPOS4 in CST (`delayed`, the default): the period that ends at this SYNC
        ran with the torque set at the previous one; at the SYNC the encoders are
        sampled for the TPDOs and the RPDO received before it sets the torque of the
        next period. So a torque computed from the feedback of SYNC k acts from SYNC
        k+1 on: one period from measurement to actuation. Not delayed, the torque of
        the RPDO acts at once and the TPDOs report the state after the plant's step:
        the older simulator, which hid that period."""
        delayed = self.delayed
        if delayed:
            self.plant.step(self._applied_torque, dt)
        injections = self._injections
        while injections:
            injections.popleft()()
        self.t += dt
        # a SYNC heard in Operational: latched RPDOs now, TPDOs after the plant's step
        synced = sync and self.nmt_state == _OPERATIONAL and not self.bus_off
        if synced:
            latched = self._rpdo_latched
            if latched:
                rpdos = (self._pdo_cache or self._pdos())[1]
                # in RPDO number order (one RPDO, the usual case, needs no sorting)
                for n, data in latched.items() if len(latched) == 1 else sorted(latched.items()):
                    if n in rpdos:
                        self._apply_rpdo(rpdos[n], data)
                latched.clear()
        torque = 0.0
        if self.state in _TORQUE_STATES and self._mode_display.value == _MODE_CST:
            torque = self._target_torque.value * self._nm_per_permille  # type: ignore[operator]  # an I16: an int
            # the current limit 0x3001:02 (times 0x3001:05) as the drive enforces it
            ceiling = self._torque_ceiling
            if torque > ceiling:
                torque = ceiling
            elif torque < -ceiling:
                torque = -ceiling
        self._applied_torque = torque
        if not delayed:
            self.plant.step(torque, dt)
        self._update_inputs()
        if synced:
            # the TPDOs, inline (a call per drive and SYNC less); never while bus-off
            self._sync_count = sync_count = self._sync_count + 1
            drop, send = self._drop, self._send_raw
            for n, cob_id, every, pack, e in (self._pdo_cache or self._pdos())[0]:
                if sync_count % every:
                    continue
                if drop.get(n, 0) > 0:
                    drop[n] -= 1
                    continue
                if len(e) == 2:  # both of this project's TPDOs
                    send(cob_id, pack(e[0].value, e[1].value))
                else:
                    send(cob_id, pack(*[x.value for x in e]))
        if self.state == _FAULT_REACTION_ACTIVE:
            self._reaction_left -= dt
            if self._reaction_left <= 1e-9:  # the reaction (torque off) is over
                self.state = _FAULT
                self._update_statusword()
        if self.t + 1e-9 >= self._next_heartbeat:  # inf while 0x1017 is 0
            self._produce_heartbeat()
        if self.t > self._consumer_quiet_until:  # inf while nothing is armed
            self._check_consumer()

    def _update_scales(self) -> None:
        """Per-mille <-> Nm of the drive's own 0x6076 (µNm), in the joint direction, and
        the torque its current limit allows."""
        rated = int(self._rated_torque.value) * od.RATED_TORQUE_UNIT
        self._nm_per_permille = self.joint.motor_sign * rated / 1000.0
        self._permille_per_nm = 1.0 / self._nm_per_permille if rated > 0 else 0.0
        # where its current controller limits the motor (Nm motor side): the master's
        # formula, on this drive's own objects
        values = {o: int(self.od[(o.index, o.subindex)]) for o in OBJECTS}
        self._torque_ceiling = DriveConfiguration(values).torque_ceiling

    def _update_inputs(self) -> None:
        p, scale = self.plant, self._scale
        motor = scale.motor_counts(p.motor_angle - self._motor_zero)
        output = scale.output_counts(p.output_angle)
        glitch = self._glitch
        if glitch:
            for sensor in (1, 2):
                if sensor in glitch:
                    counts, cycles = glitch[sensor]
                    if sensor == 1:
                        motor += counts
                    else:
                        output = (output + counts) % scale.output_counts_per_rev
                    if cycles <= 1:
                        del glitch[sensor]
                    else:
                        glitch[sensor] = (counts, cycles - 1)
        # saturated to the objects' types (i32, i16)
        self._sensor_1.value = (
            _I32_MAX if motor > _I32_MAX else _I32_MIN if motor < _I32_MIN else motor
        )
        self._sensor_2.value = output
        tq = round(p.torque_actual * self._permille_per_nm)
        self._torque_actual.value = 32767 if tq > 32767 else -32768 if tq < -32768 else tq

    def _pdos(self) -> tuple[list[_Tpdo], dict[int, _Rpdo]]:
        """The valid PDOs as configured, recomputed after any PDO parameter write."""
        if self._pdo_cache is None:
            e = self.od.entries
            tpdos, rpdos = [], {}
            for n in range(1, od.PDO_COUNT + 1):
                cob = self.od[(od.TPDO_COMMUNICATION + n - 1, 1)]
                ttype = self.od[(od.TPDO_COMMUNICATION + n - 1, 2)]
                if not cob & od.PDO_COB_ID_INVALID and 1 <= ttype <= 240:
                    objs = [e[(i, s)] for i, s, _ in self._mapping(od.TPDO_MAPPING, n)]
                    pack = struct.Struct(_format(objs)).pack
                    tpdos.append(_Tpdo(n, cob & 0x7FF, ttype, pack, objs))
                cob = self.od[(od.RPDO_COMMUNICATION + n - 1, 1)]
                if not cob & od.PDO_COB_ID_INVALID:
                    keys = [(i, s) for i, s, _ in self._mapping(od.RPDO_MAPPING, n)]
                    objs = [e[k] for k in keys]
                    cw = e[(0x6040, 0)] if (0x6040, 0) in keys else None
                    ttype = self.od[(od.RPDO_COMMUNICATION + n - 1, 2)]
                    fmt = struct.Struct(_format(objs))
                    rpdos[n] = _Rpdo(fmt, fmt.size, objs, cw, ttype <= 240)
            self._pdo_cache = (tpdos, rpdos)
        return self._pdo_cache

    def _produce_heartbeat(self) -> None:
        if self.t + 1e-9 >= self._next_heartbeat:  # inf while 0x1017 is 0 (tick checks too)
            self._next_heartbeat += self.od[(0x1017, 0)] / 1000.0
            if not self.heartbeat_stopped:
                self._send(od.heartbeat_cob_id(self.node), bytes([self.nmt_state]))

    def _check_consumer(self) -> None:
        if not self._consumer_armed:
            return
        for producer, (last, timeout) in list(self._consumer_armed.items()):
            if self.t - last > timeout + 1e-9:
                del self._consumer_armed[producer]  # re-armed by the next heartbeat
                self._rearm_consumer()
                self._enter_fault(EMCY_HEARTBEAT)
                self._communication_error()

    def _mapping(self, base: int, n: int) -> list[tuple[int, int, int]]:
        count = self.od[(base + n - 1, 0)]
        out = []
        for k in range(1, count + 1):
            m = self.od[(base + n - 1, k)]
            out.append((m >> 16, (m >> 8) & 0xFF, m & 0xFF))
        return out

    def rpdo_cob_ids(self) -> dict[int, int]:
        """Valid RPDO COB-ID -> RPDO number."""
        out = {}
        for n in range(1, od.PDO_COUNT + 1):
            cob = self.od[(od.RPDO_COMMUNICATION + n - 1, 1)]
            if not cob & od.PDO_COB_ID_INVALID:
                out[cob & 0x7FF] = n
        return out

    # --- SDO server ------------------------------------------------------------------
    def on_sdo(self, data: bytes) -> None:
        if len(data) != 8 or self.bus_off:
            return  # not an SDO request (a real drive ignores it too), or off the bus
        answer = self.sdo_server.answer(data)
        if answer is not None:
            self._send(od.sdo_tx_cob_id(self.node), answer)

    def _write(self, index: int, sub: int, raw: bytes) -> None:
        value = self.od.decode_write(index, sub, raw)
        if od.RPDO_COMMUNICATION <= index < od.TPDO_MAPPING + od.PDO_COUNT:
            self._pdo_cache = None
        if od.RPDO_COMMUNICATION <= index < od.RPDO_COMMUNICATION + od.PDO_COUNT or (
            od.TPDO_COMMUNICATION <= index < od.TPDO_COMMUNICATION + od.PDO_COUNT
        ):
            self._check_pdo_communication(index, sub, value)
        elif od.RPDO_MAPPING <= index < od.RPDO_MAPPING + od.PDO_COUNT:
            self._check_pdo_mapping(od.RPDO_COMMUNICATION, index, sub, value, receive=True)
        elif od.TPDO_MAPPING <= index < od.TPDO_MAPPING + od.PDO_COUNT:
            self._check_pdo_mapping(od.TPDO_COMMUNICATION, index, sub, value, receive=False)
        elif (index, sub) == (0x6060, 0) and not (
            0 < value <= 31 and self.od[(0x6502, 0)] & (1 << (value - 1))
        ):
            raise SdoAbort(0x0609_0030)
        self.od[(index, sub)] = value
        if (index, sub) == (0x6040, 0):
            self._apply_controlword(value)
        elif (index, sub) == (0x6060, 0):
            self.od[(0x6061, 0)] = value
            self._update_statusword()
        elif (index, sub) == (0x1003, 0):
            for i in range(1, 6):
                self.od[(0x1003, i)] = 0
        elif index == 0x1016:
            self._consumer_armed.clear()  # re-armed by the next heartbeat
            self._rearm_consumer()
        elif index == 0x60C2:
            self._update_period()
        elif (index, sub) in ((0x6076, 0), (0x3001, 2), (0x3001, 5)):
            self._update_scales()
        elif (index, sub) == (0x1017, 0):
            self._next_heartbeat = self.t + value / 1000.0 if value else math.inf
        elif index in range(od.RPDO_COMMUNICATION, od.RPDO_COMMUNICATION + od.PDO_COUNT):
            self.on_cob_ids_changed()

    def _check_pdo_communication(self, index: int, sub: int, value: int) -> None:
        if self.nmt_state == NmtState.OPERATIONAL:
            raise SdoAbort(ABORT_DEVICE_STATE)  # EPOS4: PDO configuration in pre-op only
        if sub == 1:
            old = self.od[(index, 1)]
            valid_before = not old & od.PDO_COB_ID_INVALID
            if valid_before and not value & od.PDO_COB_ID_INVALID and value != old:
                raise SdoAbort(0x0609_0030)  # CiA 301: invalidate before changing the id
        elif sub == 2 and 241 <= value <= 251:
            raise SdoAbort(0x0609_0030)  # reserved transmission types

    def _check_pdo_mapping(
        self, comm: int, index: int, sub: int, value: int, receive: bool
    ) -> None:
        n = index & 0xFF
        if self.nmt_state == NmtState.OPERATIONAL:
            raise SdoAbort(ABORT_DEVICE_STATE)
        if not self.od[(comm + n, 1)] & od.PDO_COB_ID_INVALID:
            raise SdoAbort(ABORT_INCOMPATIBLE)  # map only an invalidated PDO
        if sub == 0:
            objs = [self.od[(index, k)] for k in range(1, value + 1)]
            bits = 0
            for m in objs:
                bits += self.od.mappable_obj(m, receive)[2]
            if bits > 64:
                raise SdoAbort(ABORT_PDO_LENGTH)
        else:
            if self.od[(index, 0)] != 0:
                raise SdoAbort(ABORT_INCOMPATIBLE)  # CiA 301: sub0 = 0 first
            if value != 0:
                self.od.mappable_obj(value, receive)
