"""Frame-level tests: what the master and the simulated drives put on a virtual bus.

A third Bus on the same `virtual` channel sniffs every frame (COB-ID and payload).
"""

from __future__ import annotations

import copy
import math
import struct
import uuid
from collections.abc import Iterator

import can
import pytest
from canopen_rig import ROUND_UNIT, RigidLink, frames

from controller.canopen import od
from controller.canopen.network import DriveError, DriveNetwork, NetworkSettings
from controller.canopen.sdo import SdoClient, SdoError
from controller.config import Params, apply_patch
from controller.sim.channel import SimulatedBus


@pytest.fixture
def params() -> Params:
    return Params()


@pytest.fixture
def rig(params: Params) -> Iterator[tuple[SimulatedBus, DriveNetwork, can.BusABC, dict]]:
    channel = f"test-{uuid.uuid4()}"
    plants = {"hip_right": RigidLink(0.2), "hip_left": RigidLink(-0.1)}
    sim = SimulatedBus(params, channel=channel, plants=plants, factory=ROUND_UNIT)
    sniffer = can.Bus(interface="virtual", channel=channel)
    net = sim.master_network()
    yield sim, net, sniffer, plants
    sniffer.shutdown()
    sim.close()


def sdo_write(node: int, index: int, sub: int, value: int, size: int) -> tuple[int, bytes]:
    cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
    fmt = {1: "<B", 2: "<H", 4: "<I"}[size]
    payload = struct.pack(fmt, value & ((1 << (8 * size)) - 1)).ljust(4, b"\x00")
    return 0x600 + node, struct.pack("<BHB", cmd, index, sub) + payload


def sdo_write_ok(node: int, index: int, sub: int) -> tuple[int, bytes]:
    return 0x580 + node, struct.pack("<BHB4x", 0x60, index, sub)


def test_bring_up_sdo_frames(rig) -> None:
    _sim, net, sniffer, _ = rig
    net.bring_up()
    log = frames(sniffer)
    node1 = [f for f in log if f[0] in (0x000, 0x601, 0x581)]
    expected = [
        (0x000, bytes([0x80, 0x01])),  # NMT enter pre-operational, node 1
        (0x601, bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])),  # read 0x1000
        (0x581, bytes([0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00])),  # 0x00020192
        (0x601, bytes([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0])),  # read 0x1018:01
        (0x581, bytes([0x43, 0x18, 0x10, 0x01, 0xFB, 0, 0, 0])),  # maxon
        (0x601, bytes([0x40, 0x02, 0x65, 0x00, 0, 0, 0, 0])),  # read 0x6502
        (0x581, bytes([0x43, 0x02, 0x65, 0x00, 0xA5, 0x03, 0, 0])),  # bit 9: CST
        (0x601, bytes([0x40, 0x76, 0x60, 0x00, 0, 0, 0, 0])),  # read 0x6076
        (0x581, bytes([0x43, 0x76, 0x60, 0x00, 0x20, 0xA1, 0x07, 0x00])),  # 500000 µNm
        sdo_write(1, 0x6040, 0, 0x0000, 2),  # disable voltage
        sdo_write_ok(1, 0x6040, 0),
        sdo_write(1, 0x6071, 0, 0, 2),  # zero target torque
        sdo_write_ok(1, 0x6071, 0),
        sdo_write(1, 0x6060, 0, 10, 1),  # CST
        sdo_write_ok(1, 0x6060, 0),
        sdo_write(1, 0x60C2, 1, 1, 1),  # 1 ...
        sdo_write_ok(1, 0x60C2, 1),
        sdo_write(1, 0x60C2, 2, -3, 1),  # ... x 10^-3 s
        sdo_write_ok(1, 0x60C2, 2),
        # RPDO1: invalidate, transmission type 1, clear, map 0x6040 + 0x6071, count, valid
        sdo_write(1, 0x1400, 1, 0x8000_0201, 4),
        sdo_write_ok(1, 0x1400, 1),
        sdo_write(1, 0x1400, 2, 1, 1),
        sdo_write_ok(1, 0x1400, 2),
        sdo_write(1, 0x1600, 0, 0, 1),
        sdo_write_ok(1, 0x1600, 0),
        (0x601, bytes([0x23, 0x00, 0x16, 0x01, 0x10, 0x00, 0x40, 0x60])),  # 0x60400010
        sdo_write_ok(1, 0x1600, 1),
        (0x601, bytes([0x23, 0x00, 0x16, 0x02, 0x10, 0x00, 0x71, 0x60])),  # 0x60710010
        sdo_write_ok(1, 0x1600, 2),
        sdo_write(1, 0x1600, 0, 2, 1),
        sdo_write_ok(1, 0x1600, 0),
        sdo_write(1, 0x1400, 1, 0x0000_0201, 4),
        sdo_write_ok(1, 0x1400, 1),
        # TPDO1: both encoders; TPDO2: statusword + torque actual
        (0x601, bytes([0x23, 0x00, 0x1A, 0x01, 0x20, 0x01, 0xE4, 0x60])),  # 0x60E40120
        sdo_write_ok(1, 0x1A00, 1),
        (0x601, bytes([0x23, 0x00, 0x1A, 0x02, 0x20, 0x02, 0xE4, 0x60])),  # 0x60E40220
        sdo_write_ok(1, 0x1A00, 2),
        sdo_write(1, 0x1800, 1, 0x0000_0181, 4),
        sdo_write_ok(1, 0x1800, 1),
        (0x601, bytes([0x23, 0x01, 0x1A, 0x01, 0x10, 0x00, 0x41, 0x60])),  # 0x60410010
        sdo_write_ok(1, 0x1A01, 1),
        (0x601, bytes([0x23, 0x01, 0x1A, 0x02, 0x10, 0x00, 0x77, 0x60])),  # 0x60770010
        sdo_write_ok(1, 0x1A01, 2),
        sdo_write(1, 0x1801, 1, 0x0000_0281, 4),
        sdo_write_ok(1, 0x1801, 1),
        sdo_write(1, 0x1802, 1, 0x8000_0381, 4),  # TPDO3 and 4 stay off the bus
        sdo_write_ok(1, 0x1802, 1),
        sdo_write(1, 0x1017, 0, 100, 2),  # drive heartbeat every 100 ms
        sdo_write_ok(1, 0x1017, 0),
        sdo_write(1, 0x1016, 1, (127 << 16) | 300, 4),  # watch host 127, 300 ms
        sdo_write_ok(1, 0x1016, 1),
        (0x601, bytes([0x40, 0x61, 0x60, 0x00, 0, 0, 0, 0])),  # read back 0x6061
        (0x581, bytes([0x4F, 0x61, 0x60, 0x00, 0x0A, 0, 0, 0])),  # 1 byte: 10
        (0x000, bytes([0x01, 0x01])),  # NMT start node 1
    ]
    it = iter(node1)
    for want in expected:  # in this order, other frames may come in between
        assert want in it, f"missing or out of order: 0x{want[0]:03X} {want[1].hex()}"
    # every request got exactly one answer, and no abort
    requests = [f for f in log if f[0] == 0x601]
    answers = [f for f in log if f[0] == 0x581]
    assert len(requests) == len(answers)
    assert all(a[1][0] != 0x80 for a in answers)
    for (_, req), (_, ans) in zip(requests, answers, strict=True):
        assert req[1:4] == ans[1:4]  # same index and sub-index


def test_cyclic_pdo_frames_and_decoding(rig, params) -> None:
    _sim, net, sniffer, plants = rig
    net.bring_up()
    # the drive reports the torque of the period before the SYNC (EPOS4 timing): the
    # second cycle's TPDOs carry the first one's command
    net.cycle({"hip_right": 0.1, "hip_left": -0.3})
    frames(sniffer)
    fb = net.cycle({"hip_right": 0.1, "hip_left": -0.3})
    log = frames(sniffer)
    ids = [cob for cob, _ in log]
    # RPDO1 of both nodes before SYNC, the four TPDOs after it
    assert ids.index(0x201) < ids.index(0x080) and ids.index(0x202) < ids.index(0x080)
    assert dict(log)[0x201] == bytes([0x0F, 0x00, 0xC8, 0x00])  # 0x000F, 200 ‰ = 0.1 Nm
    # -0.3 Nm = -600 ‰ as asked: the torque limit is the loop's one saturation, not this
    # layer's (a stale copy here once kept a raised limit from reaching the drives)
    assert dict(log)[0x202] == struct.pack("<Hh", 0x000F, -600)
    assert dict(log)[0x080] == b""
    for cob in (0x181, 0x281, 0x182, 0x282):
        assert ids.index(cob) > ids.index(0x080)
    assert len(dict(log)[0x181]) == 8 and len(dict(log)[0x281]) == 4

    # decode the TPDOs by hand and compare with the feedback and the plant
    _motor, output = struct.unpack("<ii", dict(log)[0x181])
    statusword, torque = struct.unpack("<Hh", dict(log)[0x281])
    assert statusword == 0x1237  # Operation enabled, remote, CST: follows the target
    assert torque == 200
    right = fb["hip_right"]
    assert right is not None and right.fresh and right.state == "Operation enabled"
    assert right.statusword == 0x1237
    assert right.torque_actual == pytest.approx(0.1)
    assert output == round(plants["hip_right"].output_angle / (2 * math.pi) * 16384) % 16384
    assert right.q == pytest.approx(output * 2 * math.pi / 16384)
    assert right.q == pytest.approx(plants["hip_right"].output_angle, abs=2 * math.pi / 16384)
    # the incremental encoder was aligned with the absolute one at bring-up
    assert right.q_motor == pytest.approx(plants["hip_right"].output_angle, abs=1e-3)
    left = fb["hip_left"]
    assert left is not None and left.torque_actual == pytest.approx(-0.3)


def test_feedback_follows_the_plant_with_signs_and_offsets(params) -> None:
    patch = {
        "hardware": {
            "joints": [
                {"name": "hip_right", "side": "right", "node_id": 3, "motor_sign": -1,
                 "output_sign": -1, "output_offset": 1.0},
            ]
        }
    }  # fmt: skip
    p = apply_patch(params, patch)
    channel = f"test-{uuid.uuid4()}"
    link = RigidLink(0.3)
    with SimulatedBus(p, channel=channel, plants={"hip_right": link}, factory=ROUND_UNIT) as sim:
        sniffer = can.Bus(interface="virtual", channel=channel)
        net = sim.master_network()
        net.bring_up()
        net.cycle({"hip_right": 0.05})  # applied from this SYNC on, reported at the next
        frames(sniffer)
        fb = net.cycle({"hip_right": 0.05})
        log = dict(frames(sniffer))
        # joint-positive torque is motor-negative on this drive
        assert log[0x203] == struct.pack("<Hh", 0x000F, -100)
        # the plant saw +0.05 Nm in the joint direction
        assert link.torque_actual == pytest.approx(0.05)
        f = fb["hip_right"]
        assert f is not None
        assert f.q == pytest.approx(link.output_angle, abs=1e-3)
        assert f.q_motor == pytest.approx(link.output_angle, abs=1e-3)
        assert f.torque_actual == pytest.approx(0.05)
        # the raw absolute reading is the mounted one: -q + offset
        raw = struct.unpack("<ii", log[0x183])[1]
        assert raw * 2 * math.pi / 16384 == pytest.approx(-link.output_angle + 1.0, abs=1e-3)
        sniffer.shutdown()


def test_host_heartbeat_on_the_bus(rig, params) -> None:
    _sim, net, sniffer, _ = rig
    net.bring_up()
    frames(sniffer)
    beats = 0
    for _ in range(300):
        net.cycle({})
        beats += sum(1 for cob, data in frames(sniffer) if cob == 0x77F and data == b"\x05")
    assert beats == 3  # every 100 ms over 300 ms


def test_segmented_upload_and_aborts(rig) -> None:
    sim, net, sniffer, _ = rig
    client = SdoClient(net.bus, 1, service=sim.pump)
    assert client.upload(od.MANUFACTURER_DEVICE_NAME) == "exoassist simulated EPOS4"
    log = frames(sniffer)
    answers = [data for cob, data in log if cob == 0x581]
    assert answers[0][:4] == bytes([0x41, 0x08, 0x10, 0x00])  # segmented, size indicated
    assert struct.unpack_from("<I", answers[0], 4)[0] == 25
    requests = [data[0] for cob, data in log if cob == 0x601]
    assert requests == [0x40, 0x60, 0x70, 0x60, 0x70]  # toggle bit alternates
    assert answers[-1][0] & 0x01  # last segment

    with pytest.raises(SdoError, match="0x06020000 Object does not exist"):
        client.upload_bytes(0x2345, 0, "0x2345")
    with pytest.raises(SdoError, match="0x06010002 Attempt to write a read only object"):
        client.download(od.STATUSWORD, 0)
    log = frames(sniffer)
    assert (0x581, bytes([0x80, 0x41, 0x60, 0x00, 0x02, 0x00, 0x01, 0x06])) in log
    # mapping a PDO that is still valid is refused (CiA 301: invalidate first)
    with pytest.raises(SdoError, match="General parameter incompatibility"):
        client.download(od.Obj(0x1600, 1, od.U32, "RPDO1 entry 1"), 0x60710010)
    frames(sniffer)
    # a malformed request (4 bytes) is ignored and changes nothing
    net.bus.send(can.Message(arbitration_id=0x601, data=b"\x2b\x17\x10\x00", is_extended_id=False))
    sim.pump()
    assert not [f for f in frames(sniffer) if f[0] == 0x581]
    assert client.upload(od.PRODUCER_HEARTBEAT_TIME) == 0


def test_bring_up_errors_name_the_node(params) -> None:
    channel = f"test-{uuid.uuid4()}"
    plants = {"hip_right": RigidLink(), "hip_left": RigidLink()}
    # the config gives hip_right's rated torque: it must agree with the drive's
    params = apply_patch(params, {"hardware": {"joints": {"hip_right": {"rated_torque": 0.5}}}})
    with SimulatedBus(params, channel=channel, plants=plants, factory=ROUND_UNIT) as sim:
        # node 2 reports another vendor
        sim.drive(2).od[(0x1018, 1)] = 0x1234
        net = sim.master_network()
        with pytest.raises(DriveError, match=r"node 2: hip_left: 0x1018:01 vendor 0x00001234"):
            net.bring_up()
        sim.drive(2).od[(0x1018, 1)] = od.VENDOR_ID_MAXON
        # the drive's rated torque disagrees with the config
        sim.drive(1).od[(0x6076, 0)] = 300_000
        with pytest.raises(
            DriveError,
            match=r"node 1: .*0x6076:00 Motor rated torque is 0.3000 Nm on the drive, 0.5000 Nm in",
        ):
            net.bring_up()
        sim.drive(1).od[(0x6076, 0)] = 500_000
        net.bring_up()
        assert all(net.state_of(n) == "Operation enabled" for n in net.joint_names())

    # a node nobody answers for
    p = apply_patch(
        params, {"hardware": {"joints": [{"name": "hip_right", "side": "right", "node_id": 9}]}}
    )
    sim = SimulatedBus(p, channel=f"test-{uuid.uuid4()}", plants={"hip_right": RigidLink()})
    lonely = DriveNetwork(
        sim.master_network().bus,
        [p.hardware.joints[0].model_copy(update={"node_id": 5})],
        NetworkSettings.of(p),
        after_sync=sim.pump,
    )
    with pytest.raises(
        DriveError, match=r"node 5: hip_right: SDO read 0x1000:00 Device type: no answer"
    ):
        lonely.bring_up()
    sim.close()


def test_segmented_download_on_the_simulated_drive(rig) -> None:
    sim, net, sniffer, _ = rig

    def request(data: bytes) -> bytes:
        net.bus.send(can.Message(arbitration_id=0x601, data=data, is_extended_id=False))
        sim.pump()
        answers = [d for cob, d in frames(sniffer) if cob == 0x581]
        assert len(answers) == 1
        return answers[0]

    frames(sniffer)
    # initiate (segmented, size 2) 0x1017, then one last segment with 2 bytes: 250 ms
    assert request(bytes([0x21, 0x17, 0x10, 0x00, 2, 0, 0, 0])) == bytes(
        [0x60, 0x17, 0x10, 0x00, 0, 0, 0, 0]
    )
    assert request(bytes([0x0B, 0xFA, 0x00, 0, 0, 0, 0, 0])) == bytes([0x20]) + bytes(7)
    assert SdoClient(net.bus, 1, service=sim.pump).upload(od.PRODUCER_HEARTBEAT_TIME) == 250
    frames(sniffer)
    # a segment with the wrong toggle bit aborts the transfer, naming its object
    request(bytes([0x21, 0x17, 0x10, 0x00, 2, 0, 0, 0]))
    assert request(bytes([0x1B, 0x64, 0x00, 0, 0, 0, 0, 0])) == bytes(
        [0x80, 0x17, 0x10, 0x00, 0x00, 0x00, 0x03, 0x05]
    )
    assert SdoClient(net.bus, 1, service=sim.pump).upload(od.PRODUCER_HEARTBEAT_TIME) == 250


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_trace_file_with_python_can_writers(params, tmp_path, suffix) -> None:
    path = tmp_path / f"trace{suffix}"
    p = apply_patch(params, {"hardware": {"can": {"trace": str(path)}}})
    plants = {"hip_right": RigidLink(), "hip_left": RigidLink()}
    with (
        # a channel name ending in a large number: BLF cannot store it as a channel
        SimulatedBus(
            p, channel=f"test-{uuid.uuid4()}-123456789", plants=plants, factory=ROUND_UNIT
        ) as sim,
        sim.master_network() as net,
    ):
        net.bring_up()
        for _ in range(5):
            net.cycle({"hip_right": 0.1})
        assert net.trace_error is None  # the writer refused nothing it could not retry
    logged = [(m.arbitration_id, m.is_rx, bytes(m.data)) for m in can.LogReader(str(path))]
    assert (0x601, False, bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])) in logged
    assert (0x581, True, bytes([0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00])) in logged
    assert (0x201, False, struct.pack("<Hh", 0x000F, 200)) in logged
    assert sum(1 for cob, rx, _ in logged if cob == 0x080 and not rx) >= 5
    assert sum(1 for cob, rx, _ in logged if cob == 0x181 and rx) >= 5


def test_bring_up_on_a_closed_bus_is_a_drive_error(rig) -> None:
    _sim, net, _, _ = rig
    net.bus.shutdown()
    with pytest.raises(
        DriveError, match=r"node 1: hip_right: SDO read 0x1000:00 Device type: CAN bus"
    ):
        net.bring_up()


def test_the_simulated_exchange_is_deterministic(params) -> None:
    def run() -> list[tuple]:
        with SimulatedBus(params, channel=f"test-{uuid.uuid4()}") as sim:  # JointPlant
            net = sim.master_network()
            net.bring_up()
            out = []
            for i in range(300):
                tau = 0.2 * math.sin(i / 20.0)
                fb = net.cycle({"hip_right": tau, "hip_left": -tau})
                out.append(tuple((f.q, f.q_motor, f.torque_actual) for f in fb.values()))
            net.close()
            return out

    first, second = run(), run()
    assert first == second
    assert len({row[0][0] for row in first}) > 10  # and the joints did move


@pytest.mark.parametrize("data", [b"", b"\x01", b"12345678", bytearray(b"\x0f\x00\x14\x00")])
def test_frame_has_the_fields_of_a_message_built_by_python_can(data) -> None:
    # frame() fills the fields in directly (the 1 kHz path): it must build exactly what
    # can.Message's own constructor builds, on whatever python-can is installed
    from controller.canopen.frames import Frame, frame

    made = frame(0x181, data)
    ref = Frame(arbitration_id=0x181, data=data, is_extended_id=False)
    assert type(made) is Frame
    for field in set(can.Message.__slots__) - {"__weakref__"}:
        assert getattr(made, field) == getattr(ref, field), field
    assert made.equals(ref, timestamp_delta=None)
    assert copy.deepcopy(made) is made


def test_a_late_answer_to_an_earlier_request_is_not_taken_for_this_one(rig) -> None:
    sim, net, sniffer, _ = rig
    frames(sniffer)
    # a read of 0x1000 that the client gave up on: its answer comes in with the next one's
    request = bytes([0x40, 0, 0x10, 0, 0, 0, 0, 0])
    net.bus.send(can.Message(arbitration_id=0x601, data=request, is_extended_id=False))
    client = SdoClient(net.bus, 1, service=sim.pump)
    assert client.upload_int(od.VENDOR_ID) == od.VENDOR_ID_MAXON
    answers = [d[1:4] for cob, d in frames(sniffer) if cob == 0x581]
    assert answers == [bytes([0x00, 0x10, 0x00]), bytes([0x18, 0x10, 0x01])]


def test_a_late_segment_of_a_transfer_given_up_on_is_not_taken_for_the_next_answer() -> None:
    # the answer to a segment request of a read given up on (it has no multiplexer)
    # comes in just before the next read's own answer (seen under load: "SDO read
    # 0x6502:00 Supported drive modes: unexpected answer 0x10")
    channel = f"test-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel)
    node = can.Bus(interface="virtual", channel=channel)

    def answer() -> None:
        late_segment = bytes([0x10]) + b"exoassi"
        vendor = bytes([0x43, 0x18, 0x10, 0x01]) + od.VENDOR_ID_MAXON.to_bytes(4, "little")
        for data in (late_segment, vendor):
            node.send(can.Message(arbitration_id=0x587, data=data, is_extended_id=False))

    try:
        client = SdoClient(bus, 7, timeout=0.5, service=answer)
        assert client.upload_int(od.VENDOR_ID) == od.VENDOR_ID_MAXON
    finally:
        bus.shutdown()
        node.shutdown()


def test_a_request_that_times_out_is_aborted() -> None:
    # a node that never answers: the client aborts the transfer (CiA 301) before giving up
    channel = f"test-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    try:
        client = SdoClient(bus, 7, timeout=0.02)
        with pytest.raises(SdoError, match=r"node 7: SDO read 0x1018:01 Vendor ID: no answer"):
            client.upload_int(od.VENDOR_ID)
        log = frames(sniffer)
        assert log == [
            (0x607, bytes([0x40, 0x18, 0x10, 0x01, 0, 0, 0, 0])),
            (0x607, bytes([0x80, 0x18, 0x10, 0x01, 0x00, 0x00, 0x04, 0x05])),  # 0x05040000
        ]
    finally:
        bus.shutdown()
        sniffer.shutdown()


def test_a_segment_that_times_out_aborts_its_transfer() -> None:
    # a node that starts a segmented read (0x1008, the device name) and then goes silent
    channel = f"test-{uuid.uuid4()}"
    bus = can.Bus(interface="virtual", channel=channel)
    node = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    started = [False]

    def answer_the_initiate_only() -> None:
        if not started[0]:
            started[0] = True
            data = bytes([0x41, 0x08, 0x10, 0x00, 25, 0, 0, 0])
            node.send(can.Message(arbitration_id=0x587, data=data, is_extended_id=False))

    try:
        client = SdoClient(bus, 7, timeout=0.02, service=answer_the_initiate_only)
        with pytest.raises(SdoError, match="no answer"):
            client.upload(od.MANUFACTURER_DEVICE_NAME)
        sent = [d for cob, d in frames(sniffer) if cob == 0x607]
        assert sent == [
            bytes([0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0]),
            bytes([0x60, 0, 0, 0, 0, 0, 0, 0]),
            bytes([0x80, 0x08, 0x10, 0x00, 0x00, 0x00, 0x04, 0x05]),  # 0x05040000
        ]
    finally:
        for b in (bus, node, sniffer):
            b.shutdown()
