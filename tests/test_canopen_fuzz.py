"""Malformed and random CAN frames: neither side raises, and nothing protected changes."""

from __future__ import annotations

import struct
import uuid

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.canopen import cia402
from controller.config import GEAR_RATIO, Params
from controller.sim.channel import SimulatedBus


class HeldLink:
    """A link held still: the feedback must not move whatever the frames say."""

    def __init__(self) -> None:
        self.output_angle = 0.3
        self.motor_angle = 0.3 * GEAR_RATIO
        self.torque_actual = 0.0

    def step(self, torque_motor_nm: float, dt: float) -> None:
        self.torque_actual = torque_motor_nm


PAYLOAD = st.binary(min_size=0, max_size=8)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(requests=st.lists(st.binary(min_size=8, max_size=8), min_size=1, max_size=20))
def test_random_sdo_requests_never_break_the_simulated_drive(requests: list[bytes]) -> None:
    channel = f"fuzz-{uuid.uuid4()}"
    plants = {"hip_right": HeldLink(), "hip_left": HeldLink()}
    with SimulatedBus(Params(), channel=channel, plants=plants) as sim:
        client = can.Bus(interface="virtual", channel=channel)
        try:
            drive = sim.drive(1)
            identity = {k: drive.od[k] for k in [(0x1000, 0), (0x1018, 1), (0x6041, 0)]}
            for data in requests:
                client.send(can.Message(arbitration_id=0x601, data=data, is_extended_id=False))
                sim.pump()
                answers = []
                while (msg := client.recv(timeout=0.0)) is not None:
                    if msg.arbitration_id == 0x581:
                        answers.append(bytes(msg.data))
                assert len(answers) <= 1
                assert all(len(a) == 8 for a in answers)
                # read-only objects never change through SDO
                assert drive.od[(0x1000, 0)] == identity[(0x1000, 0)]
                assert drive.od[(0x1018, 1)] == identity[(0x1018, 1)]
        finally:
            client.shutdown()


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    frames=st.lists(
        st.tuples(
            st.sampled_from([0x181, 0x281, 0x081, 0x701, 0x182, 0x282, 0x082, 0x702, 0x7FF]),
            PAYLOAD,
        ),
        min_size=1,
        max_size=15,
    )
)
def test_random_frames_at_the_master_are_reported_not_raised(frames) -> None:
    channel = f"fuzz-{uuid.uuid4()}"
    plants = {"hip_right": HeldLink(), "hip_left": HeldLink()}
    with SimulatedBus(Params(), channel=channel, plants=plants) as sim:
        net = sim.master_network()
        net.bring_up()
        good = net.cycle({})
        rogue = can.Bus(interface="virtual", channel=channel)
        try:
            for cob, data in frames:
                rogue.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
            net.cycle({})  # the rogue frames are read (and judged) here
            events = net.events()
            # a heartbeat that says boot-up, stopped or pre-operational is a drive that no
            # longer takes RPDOs (no frame tells it from one): disabled by SDO, a fault
            told_off = {
                cob & 0x7F
                for cob, data in frames
                if cob & 0x780 == 0x700 and len(data) == 1 and data[0] & 0x7F in (0, 4, 0x7F)
            }
            assert {e.node for e in events if e.kind == "nmt"} <= told_off
            # a TPDO2 read outside its SYNC's collection (late, or forged: no frame
            # tells them apart) that says the drive left Operation enabled: disabled
            left = {
                cob & 0x7F
                for cob, data in frames
                if cob & 0x780 == 0x280
                and len(data) == 4
                and cia402.state_from_statusword(struct.unpack_from("<H", data)[0])
                != cia402.OPERATION_ENABLED
            }
            assert {e.node for e in events if e.kind == "drive"} <= left
            told_off |= left
            allowed = ("emcy", "bus", "state", "heartbeat_lost", "nmt", "drive")
            assert all(e.kind in allowed for e in events)
            wrong_length = [(c, d) for c, d in frames if (c & 0x780) == 0x180 and len(d) != 8] + [
                (c, d) for c, d in frames if (c & 0x780) == 0x280 and len(d) != 4
            ]
            malformed = [e for e in events if e.kind == "bus" and "TPDO" in e.message]
            assert len(malformed) == len(wrong_length)
            fb = net.cycle({})
            for node, name in ((1, "hip_right"), (2, "hip_left")):
                # frames queued before a SYNC are stale by definition: the feedback is
                # what the drives sent, the held link reads as before
                assert fb[name] is not None and fb[name].fresh
                assert abs(fb[name].q - good[name].q) < 1e-9
                if node not in told_off:
                    assert fb[name].state == cia402.OPERATION_ENABLED
        finally:
            rogue.shutdown()
            net.close()
