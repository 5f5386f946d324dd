"""CiA 402 through fault and fault reset, heartbeats on both sides, fault injection,
malformed frames, and the disable paths — all observed on a virtual bus."""

from __future__ import annotations

import contextlib
import struct
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest
from canopen_rig import ROUND_UNIT, RigidLink, frames

from controller.canopen import cia402
from controller.canopen.network import DriveError, DriveNetwork
from controller.canopen.nmt import NmtState
from controller.config import GEAR_RATIO, Params
from controller.sim.channel import SimulatedBus


def rpdo_controlwords(log: list[tuple[int, bytes]], cob: int = 0x201) -> list[int]:
    return [struct.unpack("<Hh", data)[0] for c, data in log if c == cob]


def statuswords(log: list[tuple[int, bytes]], cob: int = 0x281) -> list[int]:
    return [struct.unpack("<Hh", data)[0] for c, data in log if c == cob]


def dedupe(values: list[int]) -> list[int]:
    return [v for i, v in enumerate(values) if i == 0 or values[i - 1] != v]


@pytest.fixture
def rig() -> Iterator[tuple[SimulatedBus, DriveNetwork, can.BusABC, dict[str, RigidLink]]]:
    channel = f"test-{uuid.uuid4()}"
    plants = {"hip_right": RigidLink(0.1), "hip_left": RigidLink(-0.1)}
    sim = SimulatedBus(Params(), channel=channel, plants=plants, factory=ROUND_UNIT)
    sniffer = can.Bus(interface="virtual", channel=channel)
    net = sim.master_network()
    yield sim, net, sniffer, plants
    net.close()
    sniffer.shutdown()
    sim.close()


def test_enable_walks_the_state_machine(rig) -> None:
    sim, net, sniffer, _ = rig
    net.bring_up()
    log = frames(sniffer)
    # alignment cycles with disable voltage, then shutdown, switch on, enable operation
    assert dedupe(rpdo_controlwords(log)) == [0x0000, 0x0006, 0x0007, 0x000F]
    assert dedupe(statuswords(log)) == [0x0240, 0x0221, 0x0233, 0x1237]
    assert sim.drive("hip_right").state == cia402.OPERATION_ENABLED


def test_emcy_fault_and_fault_reset(rig) -> None:
    sim, net, sniffer, plants = rig
    net.bring_up()
    for _ in range(3):
        net.cycle({"hip_right": 0.1, "hip_left": 0.1})
    assert plants["hip_right"].torque_actual == pytest.approx(0.1)
    net.events()
    frames(sniffer)

    sim.drive("hip_right").raise_emcy(0x2310)
    fb1 = net.cycle({"hip_right": 0.1, "hip_left": 0.1})
    fb2 = net.cycle({"hip_right": 0.1, "hip_left": 0.1})
    log = frames(sniffer)
    assert (0x081, bytes([0x10, 0x23, 0x03, 0, 0, 0, 0, 0])) in log  # code, register
    assert fb1["hip_right"].state == cia402.FAULT_REACTION_ACTIVE
    assert fb1["hip_right"].statusword == 0x021F
    assert fb2["hip_right"].state == cia402.FAULT and fb2["hip_right"].statusword == 0x0208
    # the drive applies no torque from the fault on; the master sends zero as well
    assert plants["hip_right"].torque_actual == 0.0
    assert fb2["hip_right"].torque_actual == 0.0
    assert [struct.unpack("<Hh", d)[1] for c, d in log if c == 0x201][-1] == 0
    assert plants["hip_left"].torque_actual == pytest.approx(0.1)  # the other leg runs on
    events = net.events()
    emcy = [e for e in events if e.kind == "emcy"]
    assert len(emcy) == 1 and emcy[0].node == 1 and emcy[0].code == 0x2310
    assert "overcurrent error" in emcy[0].message and "current" in emcy[0].message
    assert any(e.kind == "state" and "-> Fault" in e.message for e in events)

    net.fault_reset()
    log = frames(sniffer)
    assert dedupe(rpdo_controlwords(log)) == [0x0000, 0x0080, 0x0006, 0x0007, 0x000F]
    assert dedupe(statuswords(log)) == [0x0208, 0x0240, 0x0221, 0x0233, 0x1237]
    assert (0x081, bytes(8)) in log  # EMCY "error reset"
    assert any(e.kind == "emcy" and e.code == 0 for e in net.events())
    fb = net.cycle({"hip_right": 0.05})
    assert fb["hip_right"].state == cia402.OPERATION_ENABLED
    net.cycle({"hip_right": 0.05})  # applied from that SYNC on: in the plant one period later
    assert plants["hip_right"].torque_actual == pytest.approx(0.05)


def test_persistent_fault_is_not_cleared(rig) -> None:
    sim, net, _, plants = rig
    net.bring_up()
    sim.drive(2).raise_emcy(0x4210, persistent=True)
    net.cycle({})
    net.cycle({})
    with pytest.raises(DriveError, match=r"node 2: hip_left: fault reset did not clear"):
        net.fault_reset()
    assert plants["hip_left"].torque_actual == 0.0
    sim.drive(2).clear_persistent_fault()
    net.fault_reset()
    assert net.state_of("hip_left") == cia402.OPERATION_ENABLED


class SpinningLink(RigidLink):
    """A link that keeps turning (no friction), with the motor speed a drive's quick
    stop is timed by (controller.sim.plant.JointPlant's attribute)."""

    @property
    def motor_velocity(self) -> float:
        return self.velocity * GEAR_RATIO


def test_a_fault_reset_waits_out_the_fault_reaction() -> None:
    """An EPOS4 reacts to a fault with a quick stop (0x605E = 2 in maxon's DCF) at 0x6085
    = 10000 rpm/s: from 3 rad/s at the hip (4280 rpm at the motor) 0.43 s in Fault
    reaction active, where a fault reset's edge does nothing (CiA 402 acts on it in
    Fault only). Sent then, it was lost, and the reset refused "did not clear"."""
    channel = f"test-{uuid.uuid4()}"
    plants = {"hip_right": SpinningLink(0.1), "hip_left": RigidLink(-0.1)}
    with SimulatedBus(Params(), channel=channel, plants=plants) as sim:
        net = sim.master_network()
        try:
            net.bring_up()
            plants["hip_right"].velocity = 3.0
            net.cycle({})
            sim.drive(1).raise_emcy(0x8611)  # a following error; its cause is gone at once
            net.cycle({})
            assert net.state_of("hip_right") == cia402.FAULT_REACTION_ACTIVE
            t0 = net.time
            net.fault_reset()
            assert net.time - t0 == pytest.approx(0.43, abs=0.03)  # the reaction, then on
            assert net.state_of("hip_right") == cia402.OPERATION_ENABLED
            assert net.state_of("hip_left") == cia402.OPERATION_ENABLED
        finally:
            net.close()


def test_drive_disables_itself_when_the_host_heartbeat_stops(rig) -> None:
    sim, net, sniffer, plants = rig
    net.bring_up()
    for _ in range(50):
        net.cycle({"hip_right": 0.1})
    assert plants["hip_right"].torque_actual == pytest.approx(0.1)
    frames(sniffer)
    # the host stops entirely: no SYNC, no heartbeat; time passes for the drives
    sim.advance(0.2)
    assert plants["hip_right"].torque_actual == pytest.approx(0.1)  # within 0x1016 time
    sim.advance(0.2)
    log = frames(sniffer)
    assert (0x081, bytes([0x30, 0x81, 0x11, 0, 0, 0, 0, 0])) in log  # 0x8130, comm. error
    assert (0x082, bytes([0x30, 0x81, 0x11, 0, 0, 0, 0, 0])) in log
    assert plants["hip_right"].torque_actual == 0.0
    assert sim.drive(1).state == cia402.FAULT
    # a communication error: to pre-operational (0x1029:01 = 0, maxon's DCF), no PDOs
    assert sim.drive(1).nmt_state == sim.drive(2).nmt_state == NmtState.PRE_OPERATIONAL
    fb = net.cycle({"hip_right": 0.1})
    assert fb["hip_right"] is None and fb["hip_left"] is None
    assert [e.code for e in net.events() if e.kind == "emcy"] == [0x8130, 0x8130]
    # the host is back: the fault reset starts the drives again, then enables them
    net.fault_reset()
    assert net.state_of("hip_right") == net.state_of("hip_left") == cia402.OPERATION_ENABLED
    for _ in range(5):
        net.cycle({"hip_right": 0.1})
    assert plants["hip_right"].torque_actual == pytest.approx(0.1)


def test_consumer_heartbeat_arms_on_the_first_heartbeat() -> None:
    """CiA 301: a drive does not time out a host it has never heard."""
    channel = f"test-{uuid.uuid4()}"
    with SimulatedBus(Params(), channel=channel, plants={"hip_right": RigidLink(),
                      "hip_left": RigidLink()}) as sim:  # fmt: skip
        d = sim.drive(1)
        d.od[(0x1016, 1)] = (127 << 16) | 300
        sim.advance(1.0)
        assert d.state == cia402.SWITCH_ON_DISABLED and d.error_code == 0
        d.on_heartbeat(127, b"\x05")
        sim.advance(0.31)
        assert d.state == cia402.FAULT and d.error_code == 0x8130


def test_master_detects_a_lost_drive_heartbeat(rig) -> None:
    sim, net, _, _ = rig
    net.bring_up()
    net.events()
    sim.drive(2).stop_heartbeat()
    lost_at = None
    for i in range(1, 600):
        fb = net.cycle({})
        events = net.events()
        if any(e.kind == "heartbeat_lost" for e in events):
            assert [e.node for e in events if e.kind == "heartbeat_lost"] == [2]
            lost_at = i
            break
        assert fb["hip_left"] is not None and fb["hip_left"].fresh  # PDOs still flow
    # last beat at most 100 ms before the stop; timeout 3 x 100 ms
    assert lost_at is not None and 200 < lost_at <= 400
    for _ in range(500):
        net.cycle({})
    assert not [e for e in net.events() if e.kind == "heartbeat_lost"]  # reported once
    sim.drive(2).resume_heartbeat()
    for _ in range(150):
        net.cycle({})
    assert any(e.kind == "state" and "heartbeat back" in e.message for e in net.events())


def test_dropped_tpdos(rig) -> None:
    sim, net, _, _ = rig
    net.bring_up()
    sim.drive(1).drop_tpdos(cycles=2)
    assert net.cycle({})["hip_right"] is None
    assert net.cycle({})["hip_right"] is None
    fb = net.cycle({})
    assert fb["hip_right"] is not None and fb["hip_right"].fresh
    sim.drive(1).drop_tpdos(cycles=1, pdo=2)
    partial = net.cycle({})["hip_right"]
    assert partial is not None and not partial.fresh  # new encoders, old statusword


def test_encoder_glitch(rig) -> None:
    sim, net, _, _plants = rig
    net.bring_up()
    before = net.cycle({})["hip_left"]
    sim.drive("hip_left").glitch_encoder(2, 1000, cycles=1)
    glitched = net.cycle({})["hip_left"]
    after = net.cycle({})["hip_left"]
    step = 1000 * 2 * 3.141592653589793 / 16384
    assert glitched.q - before.q == pytest.approx(step, abs=1e-3)
    assert glitched.q_motor == pytest.approx(before.q_motor, abs=1e-3)
    assert after.q == pytest.approx(before.q, abs=1e-3)
    sim.drive("hip_left").glitch_encoder(1, -4096 * 10, cycles=1)  # 10 motor revolutions
    m = net.cycle({})["hip_left"]
    assert m.q_motor - before.q_motor == pytest.approx(-10 * 2 * 3.141592653589793 / GEAR_RATIO)
    with pytest.raises(ValueError, match="sensor is 1"):
        sim.drive(1).glitch_encoder(3, 1)


def test_bus_off(rig) -> None:
    sim, net, sniffer, plants = rig
    net.bring_up()
    net.cycle({"hip_right": 0.1})
    net.events()
    frames(sniffer)
    sim.drive(1).go_bus_off()
    lost = False
    for _ in range(450):
        fb = net.cycle({"hip_right": 0.1})
        assert fb["hip_right"] is None and fb["hip_left"] is not None
        lost |= any(e.kind == "heartbeat_lost" and e.node == 1 for e in net.events())
    assert lost
    assert plants["hip_right"].torque_actual == 0.0  # the drive faulted itself
    assert not [f for f in frames(sniffer) if f[0] in (0x181, 0x281, 0x701, 0x081)]
    sim.drive(1).recover_bus()
    fb = net.cycle({})
    assert any(e.kind == "emcy" and e.code == 0x81FD for e in net.events())
    # a communication error: pre-operational (0x1029:01 = 0), so no TPDOs, in Fault
    assert fb["hip_right"] is None and sim.drive(1).state == cia402.FAULT
    for _ in range(150):  # until its heartbeat (every 100 ms) is back
        net.cycle({})
    assert any("heartbeat back" in e.message for e in net.events())
    net.fault_reset()
    assert net.state_of("hip_right") == cia402.OPERATION_ENABLED


def test_malformed_frames_change_nothing(rig) -> None:
    sim, net, _sniffer, _ = rig
    net.bring_up()
    good = net.cycle({})
    net.events()
    rogue = can.Bus(interface="virtual", channel=sim.channel)
    try:
        rogue.send(can.Message(arbitration_id=0x181, data=b"\x01\x02\x03", is_extended_id=False))
        rogue.send(can.Message(arbitration_id=0x082, data=b"\x10\x23", is_extended_id=False))
        rogue.send(can.Message(arbitration_id=0x702, data=b"", is_extended_id=False))
        fb = net.cycle({})
        events = net.events()
        kinds = [(e.node, e.kind) for e in events]
        assert kinds == [(1, "bus"), (2, "bus"), (2, "bus")]
        assert "TPDO1 (0x181) has 3 bytes, expected 8; ignored" in events[0].message
        assert "malformed EMCY" in events[1].message
        assert fb["hip_right"].q == pytest.approx(good["hip_right"].q, abs=1e-3)
        assert fb["hip_right"].state == cia402.OPERATION_ENABLED
        # an RPDO of the wrong length: the drive reports a PDO length error and faults
        rogue.send(can.Message(arbitration_id=0x202, data=b"\x0f\x00", is_extended_id=False))
        sim.pump()
        net.cycle({})
        fb = net.cycle({})
        assert fb["hip_left"].state == cia402.FAULT
        assert [e.code for e in net.events() if e.kind == "emcy"] == [0x8210]
    finally:
        rogue.shutdown()


def test_disable_all_and_close(rig) -> None:
    sim, net, sniffer, plants = rig
    net.bring_up()
    net.cycle({"hip_right": 0.2, "hip_left": -0.2})
    frames(sniffer)
    net.disable_all()
    net.disable_all()  # twice is fine
    log = frames(sniffer)
    assert log[:3] == [
        (0x201, struct.pack("<Hh", 0x0006, 0)),
        (0x202, struct.pack("<Hh", 0x0006, 0)),
        (0x080, b""),
    ]
    assert (0x201, struct.pack("<Hh", 0x0000, 0)) in log
    assert sim.drive(1).state == cia402.SWITCH_ON_DISABLED
    assert sim.drive(2).state == cia402.SWITCH_ON_DISABLED
    net.cycle({"hip_right": 0.2})  # cycling on does not re-enable
    assert plants["hip_right"].torque_actual == 0.0
    assert sim.drive(1).state == cia402.SWITCH_ON_DISABLED
    net.close()
    log = frames(sniffer)
    # the drives stop watching the host, and return to pre-operational
    assert (0x601, bytes([0x23, 0x16, 0x10, 0x01, 0, 0, 0, 0])) in log
    assert (0x000, bytes([0x80, 0x00])) in log
    sim.advance(1.0)
    assert sim.drive(1).state == cia402.SWITCH_ON_DISABLED  # no heartbeat fault
    net.close()
    net.bus.shutdown()
    net.disable_all()  # after the bus is gone: still no exception


def test_context_manager_disables_on_exception() -> None:
    channel = f"test-{uuid.uuid4()}"
    plants = {"hip_right": RigidLink(), "hip_left": RigidLink()}
    with SimulatedBus(Params(), channel=channel, plants=plants, factory=ROUND_UNIT) as sim:
        with pytest.raises(RuntimeError), sim.master_network() as net:
            net.bring_up()
            net.cycle({"hip_right": 0.1})
            raise RuntimeError("the loop crashed")
        assert sim.drive(1).state == cia402.SWITCH_ON_DISABLED
        net.cycle({"hip_right": 0.1})
        assert plants["hip_right"].torque_actual == 0.0


SDO_DISABLE = bytes([0x2B, 0x40, 0x60, 0x00, 0x00, 0x00, 0x00, 0x00])  # 0x6040 = 0


def _torque_on_hip_left(rig) -> None:
    """Drives up, 0.1 Nm on hip_left, the sniffer emptied."""
    _, net, sniffer, plants = rig
    net.bring_up()
    net.cycle({"hip_left": 0.1})
    net.cycle({"hip_left": 0.1})  # applied from the first SYNC on: in the plant one period later
    assert plants["hip_left"].torque_actual == pytest.approx(0.1)
    net.events()
    frames(sniffer)


def _another_device_sends(rig, cob: int, data: bytes) -> list:
    """With 0.1 Nm on hip_left, another device sends one frame: the `nmt` events of the
    cycle that reads it."""
    _torque_on_hip_left(rig)
    rogue = can.Bus(interface="virtual", channel=rig[0].channel)
    try:
        rogue.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
    finally:
        rogue.shutdown()
    return _nmt_events(rig[1], 1)


def _nmt_events(net: DriveNetwork, cycles: int) -> list:
    events = []
    for _ in range(cycles):
        net.cycle({"hip_left": 0.1})
        events += [e for e in net.events() if e.kind == "nmt"]
    return events


def test_a_drive_sent_to_pre_operational_by_another_device_is_disabled_at_once(rig) -> None:
    # A pre-operational drive ignores RPDOs and holds the last target torque: the zero a
    # trip commands would never reach it. The master hears the command itself, disables
    # the drive by SDO in the same cycle (its heartbeat says so only up to 0.1 s later)
    # and reports a fault; at close the drive is disabled, so its watch of the host goes.
    sim, net, sniffer, plants = rig
    events = _another_device_sends(rig, 0x000, b"\x80\x02")
    assert [(e.node, e.message) for e in events] == [
        (
            2,
            "hip_left: another device sent NMT enter pre-operational (0x000 80 02): it "
            "ignores the zero torque sent by RPDO; disabled by SDO (0x6040 = 0)",
        )
    ]
    assert (0x602, SDO_DISABLE) in frames(sniffer)
    assert [e.node for e in _nmt_events(net, 150)] == [2]  # and at its heartbeat
    assert sim.drive(2).state == cia402.SWITCH_ON_DISABLED
    assert plants["hip_left"].torque_actual == 0.0
    # the fault it is: the supervisor trips on it
    from controller.safety import SafetySupervisor

    safety = SafetySupervisor(
        Params().safety, ["hip_right", "hip_left"], {1: "hip_right", 2: "hip_left"}
    )
    safety.check_inputs(0.0, {}, events, late=False)
    assert safety.tripped and safety.reasons()[0].startswith("drive: hip_left ")
    net.close()
    assert sim.drive(2).od[(0x1016, 1)] == 0  # disabled: the watch may go
    assert sim.drive(2).state == cia402.SWITCH_ON_DISABLED


def test_a_drive_stopped_by_another_device_is_sent_to_pre_operational_and_disabled(
    rig,
) -> None:
    # a stopped drive answers no SDO: the master sends it back to pre-operational first
    sim, net, sniffer, plants = rig
    events = _another_device_sends(rig, 0x000, b"\x02\x00")
    assert [e.node for e in events] == [1, 2]  # node 0: both drives
    assert "another device sent NMT stop (0x000 02 00)" in events[1].message
    log = frames(sniffer)
    for node in (1, 2):
        nmt = log.index((0x000, bytes([0x80, node])))
        assert log.index((0x600 + node, SDO_DISABLE)) > nmt
    fb = net.cycle({"hip_left": 0.1})
    assert fb["hip_left"] is None and fb["hip_right"] is None  # no PDOs
    assert sim.drive(2).nmt_state == NmtState.PRE_OPERATIONAL
    assert sim.drive(2).state == cia402.SWITCH_ON_DISABLED
    assert plants["hip_left"].torque_actual == 0.0


def test_a_drive_that_boots_while_running_is_disabled_by_sdo(rig) -> None:
    # A reset of communication (another device's, or the drive's own) leaves the power
    # stage as it was: the boot-up is the master's news that its RPDOs no longer count
    sniffer = rig[2]
    events = _another_device_sends(rig, 0x702, b"\x00")
    assert [e.message for e in events] == [
        "hip_left: left NMT operational (now boot-up): it ignores the zero torque sent "
        "by RPDO; disabled by SDO (0x6040 = 0)"
    ]
    assert (0x602, SDO_DISABLE) in frames(sniffer)


def test_a_quick_stop_from_elsewhere_is_not_undone_by_the_master(rig) -> None:
    # A drive that reports Quick stop active (its own quick-stop input, another tool's
    # command) takes the enable command the master sends every cycle as transition 16,
    # back to Operation enabled: the master disables it by SDO instead, and only an
    # Enable (fault reset) walks it up again. The simulated drive's state machine acts before
    # its TPDOs, so the drive's report is set in its TPDO2 as it reaches the master.
    sim, net, sniffer, plants = rig
    _torque_on_hip_left(rig)
    recv = net._io.recv
    reported = cia402.STATUSWORD_OF_STATE[cia402.QUICK_STOP_ACTIVE] | cia402.SW_REMOTE
    armed = [True]

    def drive_reports_quick_stop(timeout: float | None = None) -> can.Message | None:
        msg = recv(timeout)
        if msg is not None and msg.arbitration_id == 0x282 and armed[0]:
            armed[0] = False
            msg.data = bytearray(struct.pack("<Hh", reported, 0))
        return msg

    net._io.recv = drive_reports_quick_stop  # type: ignore[method-assign]
    for _ in range(20):
        net.cycle({"hip_left": 0.1})
    assert not armed[0]
    log = frames(sniffer)
    assert log.count((0x602, SDO_DISABLE)) == 1
    # the RPDOs after it (enable operation) do not walk a disabled drive up
    assert rpdo_controlwords(log[log.index((0x602, SDO_DISABLE)) :], cob=0x202)
    assert sim.drive(2).state == cia402.SWITCH_ON_DISABLED
    assert plants["hip_left"].torque_actual == 0.0
    assert sim.drive(1).state == cia402.OPERATION_ENABLED  # the other drive: as it was
    net.fault_reset()
    assert sim.drive(2).state == cia402.OPERATION_ENABLED


def test_four_joints_with_one_absent_and_the_default_plant() -> None:
    joints = [
        {"name": "hip_right", "side": "right", "role": "hip", "node_id": 1},
        {"name": "hip_left", "side": "left", "role": "hip", "node_id": 2},
        {"name": "knee_right", "side": "right", "role": "knee", "node_id": 3},
        {"name": "knee_left", "side": "left", "role": "knee", "node_id": 4, "present": False},
    ]
    params = Params.model_validate({"hardware": {"joints": joints}})
    with SimulatedBus(params, channel=f"test-{uuid.uuid4()}") as sim:
        assert sorted(sim.drives) == ["hip_left", "hip_right", "knee_right"]
        from controller.sim.plant import JointPlant

        assert isinstance(sim.drive("knee_right").plant, JointPlant)
        with sim.master_network() as net:
            net.bring_up()
            for _ in range(200):
                fb = net.cycle({})
            assert sorted(fb) == ["hip_left", "hip_right", "knee_right"]
            for name, f in fb.items():
                plant = sim.drive(name).plant
                assert f is not None and f.fresh and f.state == cia402.OPERATION_ENABLED
                assert f.q == pytest.approx(plant.output_angle, abs=2 * 3.1416 / 16384)
                # aligned at bring-up: q_M - q stays within the play (+ quantisation)
                assert abs(f.q_motor - f.q) <= 2 * params.sim.backlash + 1e-3


def test_silent_drive_fails_bring_up_and_is_reported_by_fault_reset(rig) -> None:
    sim, net, _, plants = rig
    sim.drive(2).drop_tpdos(cycles=1000)
    with pytest.raises(DriveError, match=r"node 2: hip_left: no TPDOs after NMT start"):
        net.bring_up()
    assert sim.drive(1).state == cia402.SWITCH_ON_DISABLED  # left disabled
    sim.drive(2).drop_tpdos(cycles=0)
    net.bring_up()
    sim.drive(2).go_bus_off()
    net.cycle({})
    net.cycle({})
    net.events()
    net.fault_reset()  # the silent drive is reported, the other one enabled
    events = net.events()
    assert [(e.node, e.kind, e.message) for e in events if e.kind == "bus"] == [
        (2, "bus", "hip_left: no TPDOs; not enabled")
    ]
    fb = net.cycle({"hip_right": 0.1, "hip_left": 0.1})
    assert fb["hip_left"] is None and fb["hip_right"].state == cia402.OPERATION_ENABLED
    net.cycle({"hip_right": 0.1, "hip_left": 0.1})  # in the plant one period after its SYNC
    assert plants["hip_right"].torque_actual == pytest.approx(0.1)
    assert plants["hip_left"].torque_actual == 0.0


def test_torque_that_is_not_a_number_is_zero(rig) -> None:
    _sim, net, sniffer, plants = rig
    net.bring_up()
    frames(sniffer)
    net.cycle({"hip_right": float("nan"), "hip_left": None})  # type: ignore[dict-item]
    log = dict(frames(sniffer))
    assert log[0x201] == struct.pack("<Hh", 0x000F, 0)
    assert log[0x202] == struct.pack("<Hh", 0x000F, 0)
    assert plants["hip_right"].torque_actual == 0.0


def test_disable_during_enable_wins(rig) -> None:
    """A signal handler's disable_all() in the middle of enabling aborts the enable."""
    sim, net, _, plants = rig
    net.bring_up()
    net.disable_all()
    calls = [0]

    def pump_then_interrupt() -> None:
        sim.pump()
        calls[0] += 1
        if calls[0] == 2:
            net.disable_all()  # as a SIGINT handler would, on the same thread

    net.after_sync = pump_then_interrupt
    with pytest.raises(DriveError, match="disabled while enabling"):
        net.fault_reset()
    net.after_sync = sim.pump
    for _ in range(3):
        net.cycle({"hip_right": 0.1})
    assert sim.drive(1).state == cia402.SWITCH_ON_DISABLED
    assert plants["hip_right"].torque_actual == 0.0


def test_a_dead_host_bus_is_reported_once(rig) -> None:
    sim, net, _, plants = rig
    net.bring_up()
    net.cycle({"hip_right": 0.1})
    net.events()
    net.bus.shutdown()  # the host's CAN adapter is gone
    for _ in range(5):
        fb = net.cycle({"hip_right": 0.1})
        assert fb == {"hip_right": None, "hip_left": None}
    events = net.events()
    assert [e.kind for e in events] == ["bus"]
    assert "failed" in events[0].message
    net.disable_all()  # still safe
    sim.advance(0.4)  # the drives notice the silence and disable themselves
    assert plants["hip_right"].torque_actual == 0.0
    assert sim.drive(1).error_code == 0x8130


def test_a_rebooted_drive_is_configured_again_by_fault_reset(rig) -> None:
    sim, net, sniffer, plants = rig
    net.bring_up()
    for _ in range(200):
        net.cycle({"hip_left": 0.05})  # the link moves: the motor counts grow
    net.events()
    before = net.cycle({})["hip_left"]
    rogue = can.Bus(interface="virtual", channel=sim.channel)
    try:
        rogue.send(can.Message(arbitration_id=0x000, data=b"\x81\x02", is_extended_id=False))
    finally:
        rogue.shutdown()
    fb = net.cycle({"hip_left": 0.05})
    assert fb["hip_left"] is None  # pre-operational after the reboot: no PDOs
    assert any(e.node == 2 and "rebooted" in e.message for e in net.events())
    assert sim.drive(2).od[(0x1016, 1)] == 0  # its configuration is gone
    frames(sniffer)
    net.fault_reset()
    log = frames(sniffer)
    assert any(cob == 0x602 for cob, _ in log) and not any(cob == 0x601 for cob, _ in log)
    after = net.cycle({})["hip_left"]
    assert after is not None and after.state == cia402.OPERATION_ENABLED
    assert after.q == pytest.approx(plants["hip_left"].output_angle, abs=1e-3)
    # the incremental encoder restarted at zero; the new alignment puts q_M back on q
    assert after.q_motor == pytest.approx(after.q, abs=1e-3)
    assert abs(after.q - before.q) > 0.01


def test_injection_from_another_thread_while_cycling(rig) -> None:
    import threading

    sim, net, _, plants = rig
    net.bring_up()
    seen: list[str] = []
    started = threading.Event()

    def loop() -> None:
        for i in range(3000):
            fb = net.cycle({"hip_right": 0.05})
            seen.append(fb["hip_right"].state)
            if i == 10:
                started.set()

    worker = threading.Thread(target=loop)
    worker.start()
    started.wait(5.0)
    sim.drive(1).raise_emcy(0x7320)  # position sensor error, from this thread
    worker.join(30.0)
    assert not worker.is_alive()
    assert seen[-1] == cia402.FAULT
    first_fault = seen.index(cia402.FAULT_REACTION_ACTIVE)
    assert all(s == cia402.FAULT for s in seen[first_fault + 1 :])  # no flapping back
    assert plants["hip_right"].torque_actual == 0.0
    assert [e.code for e in net.events() if e.kind == "emcy"] == [0x7320]


def test_another_device_on_the_masters_own_cob_ids_is_a_fault_while_it_sends() -> None:
    # A second master, or a tool left connected, sending the host's heartbeat feeds the
    # drives' watch of a host that may have hung; its RPDOs or SYNCs would command them
    from controller.loop import ControlLoop
    from controller.safety import EnableRefused

    params = Params()
    with SimulatedBus(params, channel=f"test-{uuid.uuid4()}") as sim:
        loop = ControlLoop(params, sim.master_network())
        rogue = can.Bus(interface="virtual", channel=sim.channel)
        try:
            loop.bring_up()
            loop.run_for(0.05)
            assert not loop.safety.tripped
            rogue.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))
            loop.run_for(0.005)
            assert loop.safety.tripped
            assert any(
                "another device sends on 0x77F (the host heartbeat of "
                "hardware.can.host_node_id 127)" in r
                for r in loop.safety.reasons()
            )
            rogue.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            loop.run_for(0.5)
            with pytest.raises(
                EnableRefused, match=r"another device still sends on 0x080 \(SYNC\)"
            ):
                loop.enable("test")
            loop.run_for(1.0)  # silent for a second: enable goes through
            loop.enable("test")
            assert not loop.safety.tripped
        finally:
            rogue.shutdown()
            loop.close()


def _hook_recv(net: DriveNetwork, change) -> None:
    """Every frame the master reads passes through `change(msg) -> msg | None`."""
    recv = net._io.recv

    def hooked(timeout: float | None = None) -> can.Message | None:
        return change(recv(timeout))

    net._io.recv = hooked  # type: ignore[method-assign]


def test_a_quick_stop_seen_only_in_a_late_tpdo2_is_a_fault_and_disables(rig) -> None:
    # A real drive's TPDO2 may come after the master's deadline (read in the next
    # cycle's drain, counted late). If it was the one that said Quick stop active, the
    # enable command of the RPDO already sent takes the drive back to Operation enabled
    # (transition 16) and every later TPDO2 says so: the late one must be read too.
    _, net, sniffer, _ = rig
    _torque_on_hip_left(rig)
    reported = cia402.STATUSWORD_OF_STATE[cia402.QUICK_STOP_ACTIVE] | cia402.SW_REMOTE
    held: list[can.Message] = []
    state = {"armed": True}

    def late_quick_stop(msg: can.Message | None) -> can.Message | None:
        if msg is not None and msg.arbitration_id == 0x282 and state["armed"]:
            state["armed"] = False
            msg.data = bytearray(struct.pack("<Hh", reported, 0))
            held.append(msg)  # past the deadline: this cycle's collection misses it
            return None
        if msg is None and held and not state["armed"] and state.get("next"):
            return held.pop()  # the next cycle's drain reads it
        return msg

    _hook_recv(net, late_quick_stop)
    net.cycle({"hip_left": 0.1})
    assert held  # its cycle went without it
    state["next"] = True
    events = []
    for _ in range(3):
        net.cycle({"hip_left": 0.1})
        events += net.events()
    from controller.safety import SafetySupervisor

    safety = SafetySupervisor(
        Params().safety, ["hip_right", "hip_left"], {1: "hip_right", 2: "hip_left"}
    )
    safety.check_inputs(0.0, {}, events, late=False)
    assert safety.tripped and "hip_left" in safety.reasons()[0]
    assert "Quick stop active" in safety.reasons()[0]
    log = frames(sniffer)
    assert (0x602, SDO_DISABLE) in log


def test_the_rpdos_to_a_drive_that_left_operation_unasked_say_disable(rig) -> None:
    # A real drive takes an SDO write some milliseconds after the RPDOs of the next
    # SYNCs: until then they must not carry the enable command that undoes its quick stop
    sim, net, sniffer, _ = rig
    _torque_on_hip_left(rig)
    _quick_stop_reported_once(net)
    for _ in range(5):
        net.cycle({"hip_left": 0.1})
    log = frames(sniffer)
    after = log[log.index((0x602, SDO_DISABLE)) :]
    assert set(rpdo_controlwords(after, cob=0x202)) == {cia402.CW_DISABLE_VOLTAGE}
    assert set(rpdo_controlwords(after, cob=0x201)) == {cia402.CW_ENABLE_OPERATION}
    net.fault_reset()  # Enable walks it up again
    assert sim.drive(2).state == cia402.OPERATION_ENABLED
    net.cycle({"hip_left": 0.1})
    assert rpdo_controlwords(frames(sniffer), cob=0x202)[-1] == cia402.CW_ENABLE_OPERATION


@pytest.mark.parametrize("kind", ["error", "extended"])
def test_an_error_frame_or_an_extended_frame_on_a_tpdo_id_is_not_feedback(rig, kind) -> None:
    # socketcan gives an error frame its error class as the id: 0x181 is RESTARTED |
    # BUSERROR | TX_TIMEOUT, the TPDO1 of node 1; a 29-bit frame is another protocol
    net = rig[1]
    net.bring_up()
    good = net.cycle({})["hip_right"]
    assert good is not None
    extra = {"error": {"is_error_frame": True}, "extended": {"is_extended_id": True}}[kind]

    recv = net._io.recv
    pending: list[can.Message] = []

    def after_tpdo1(timeout: float | None = None) -> can.Message | None:
        if pending:
            return pending.pop()
        msg = recv(timeout)
        if msg is not None and msg.arbitration_id == 0x181:
            data = bytes([0, 0, 8, 0, 0, 0, 128, 0])
            pending.append(can.Message(arbitration_id=0x181, data=data, **extra))
        return msg

    net._io.recv = after_tpdo1  # type: ignore[method-assign]
    fb = net.cycle({})["hip_right"]
    assert fb is not None and fb.q == pytest.approx(good.q, abs=1e-3)
    assert fb.q_motor == pytest.approx(good.q_motor, abs=1e-3)


def test_a_second_device_with_a_drives_node_id_is_a_fault() -> None:
    # Two units set to the same node id: both take the master's configuration, both
    # are enabled, both answer every SYNC and both apply the torque. Their TPDOs twice
    # per SYNC give them away.
    from controller.loop import ControlLoop
    from controller.safety import EnableRefused

    params = Params()
    channel = f"test-{uuid.uuid4()}"
    with SimulatedBus(params, channel=channel) as sim:
        one = [j for j in params.hardware.joints if j.node_id == 1]
        twin = SimulatedBus(apply_joints(params, one), channel=channel)
        try:
            net = sim.master_network()
            net.after_sync = lambda: (sim.pump(), twin.pump())
            loop = ControlLoop(params, net)
            loop.bring_up()
            loop.run_for(0.02)
            assert loop.safety.tripped
            assert any("another device sends on 0x181" in r for r in loop.safety.reasons())
            with pytest.raises(EnableRefused, match="another device still sends on 0x181"):
                loop.enable("test")
        finally:
            loop.close()
            twin.close()


def apply_joints(params: Params, joints: list) -> Params:
    from controller.config import apply_patch

    return apply_patch(params, {"hardware": {"joints": [j.model_dump() for j in joints]}})


@contextlib.contextmanager
def _running_loop() -> Iterator[tuple[SimulatedBus, Any]]:
    """A ControlLoop on the simulated drives, brought up and run for 20 ms."""
    from controller.loop import ControlLoop

    params = Params()
    with SimulatedBus(params, channel=f"test-{uuid.uuid4()}") as sim:
        loop = ControlLoop(params, sim.master_network())
        try:
            loop.bring_up()
            loop.run_for(0.02)
            yield sim, loop
        finally:
            loop.close()


def test_an_emcy_during_the_enable_s_fault_reset_refuses_the_enable() -> None:
    # The reset's own reports (EMCY 0x0000, state changes) are no fault; an EMCY of
    # another drive that comes in meanwhile is
    from controller.safety import EnableRefused

    with _running_loop() as (sim, loop):
        rogue = can.Bus(interface="virtual", channel=sim.channel)
        try:
            loop.estop("test")
            loop.run_for(0.01)
            reset = loop.network.fault_reset

            def reset_with_an_emcy() -> None:
                emcy = bytes([0x20, 0x81, 0x11, 0, 0, 0, 0, 0])  # 0x8120, CAN error passive
                rogue.send(can.Message(arbitration_id=0x082, data=emcy, is_extended_id=False))
                reset()

            loop.network.fault_reset = reset_with_an_emcy  # type: ignore[method-assign]
            with pytest.raises(EnableRefused, match="emcy: hip_left 0x8120"):
                loop.enable("test")
        finally:
            rogue.shutdown()


def test_a_heartbeat_heard_between_cycles_is_timed_by_the_clock(rig) -> None:
    # Real drives: network time follows the clock at each cycle. A reconfiguration's
    # SDO exchanges take about a second without a cycle; the heartbeats heard meanwhile
    # were stamped with the last cycle's time and seemed lost at the next cycle (and
    # the Enable after a reboot was refused for a drive heard every 0.1 s)
    _, net, _, _ = rig
    now = [100.0]
    net._clock = lambda: now[0]
    net.bring_up()
    for _ in range(3):
        now[0] += 0.001
        net.cycle({})
    net.events()
    for _ in range(8):  # 0.8 s of SDO, the drives beating on
        now[0] += 0.1
        for node in (1, 2):
            beat = can.Message(arbitration_id=0x700 + node, data=b"\x05", is_extended_id=False)
            net.handle_frame_between_cycles(beat)  # as the SDO client hands it on
    now[0] += 0.001
    net.cycle({})
    assert net.heartbeats.lost == 0
    assert [e for e in net.events() if e.kind == "heartbeat_lost"] == []


def _quick_stop_reported_once(net: DriveNetwork) -> None:
    """The next TPDO2 of hip_left says Quick stop active (the drive itself stays)."""
    reported = cia402.STATUSWORD_OF_STATE[cia402.QUICK_STOP_ACTIVE] | cia402.SW_REMOTE
    state = {"armed": True}

    def quick_stop(msg: can.Message | None) -> can.Message | None:
        if msg is not None and msg.arbitration_id == 0x282 and state["armed"]:
            state["armed"] = False
            msg.data = bytearray(struct.pack("<Hh", reported, 0))
        return msg

    _hook_recv(net, quick_stop)


def test_an_enable_confirms_the_disable_sent_unconfirmed_before_it_walks(rig) -> None:
    # The disable by SDO that follows a quick stop is not waited for: a real drive acts
    # on it milliseconds later. An Enable pressed meanwhile walked the drive up, and the
    # late SDO then dropped it to Switch on disabled: the Enable writes it again and
    # waits for the answer (SDO requests are served in order) before the walk
    sim, net, sniffer, _ = rig
    _torque_on_hip_left(rig)
    _quick_stop_reported_once(net)
    net.cycle({"hip_left": 0.1})
    net.fault_reset()
    log = frames(sniffer)
    disables = [i for i, f in enumerate(log) if f == (0x602, SDO_DISABLE)]
    assert len(disables) == 2  # the unconfirmed one, and the Enable's
    answer = log.index((0x582, struct.pack("<BHB4x", 0x60, 0x6040, 0)), disables[1])
    walk = [
        i
        for i, (cob, data) in enumerate(log)
        if i > disables[0] and cob == 0x202 and data[:2] != b"\x00\x00"
    ]
    assert walk and answer < walk[0]  # answered before the walk's first command
    assert sim.drive(2).state == cia402.OPERATION_ENABLED


def test_a_quick_stop_seen_during_an_enable_refuses_it() -> None:
    # The statusword that says Quick stop active first read inside the Enable's fault
    # reset (the clinician pressed Enable just then): no statusword check of the loop
    # runs there, and the walk took the drive back to Operation enabled unreported
    from controller.safety import EnableRefused

    with _running_loop() as (_, loop):
        loop.estop("test")
        loop.run_for(0.01)
        _quick_stop_reported_once(loop.network)
        with pytest.raises(EnableRefused, match="hip_left: left Operation enabled unasked"):
            loop.enable("test")
        loop.enable("test")  # pressed again: nothing left
        assert not loop.safety.tripped


def test_a_fault_an_enable_finds_while_running_is_latched_not_only_refused() -> None:
    # Enable pressed while running (nothing to clear) runs a fault reset all the same;
    # a fault it finds (here a quick stop first seen there) was refused and forgotten:
    # the loop ran on, its torque to a drive the walk had just taken out of quick stop
    from controller.safety import EnableRefused

    with _running_loop() as (_, loop):
        assert loop.safety.mode == "running"
        _quick_stop_reported_once(loop.network)
        with pytest.raises(EnableRefused, match="left Operation enabled unasked"):
            loop.enable("test")
        assert loop.safety.tripped and loop.safety.mode == "fault"
        assert any("left Operation enabled unasked" in r for r in loop.safety.reasons())
