"""Bring-up reads the drive's own motor, sensor and gear configuration and uses it.

The simulated EPOS4s power up with maxon's values for this actuation unit
(controller/sim/od.py FACTORY); the default config gives none of them, so the master
must take them from the drive, over SDO, on the virtual bus.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
import uuid
from collections.abc import Iterator

import can
import pytest
from canopen_rig import RigidLink, frames

from controller.canopen.errors import DriveError
from controller.canopen.network import DriveNetwork
from controller.config import GEAR_RATIO, ConfigError, Params, apply_patch
from controller.sim.channel import SimulatedBus
from controller.sim.od import FACTORY, FactoryConfiguration


@pytest.fixture
def rig() -> Iterator[tuple[SimulatedBus, DriveNetwork, can.BusABC, dict[str, RigidLink]]]:
    channel = f"test-{uuid.uuid4()}"
    plants = {"hip_right": RigidLink(0.3), "hip_left": RigidLink(-0.2)}
    sim = SimulatedBus(Params(), channel=channel, plants=plants)
    sniffer = can.Bus(interface="virtual", channel=channel)
    net = sim.master_network()
    yield sim, net, sniffer, plants
    net.close()
    sniffer.shutdown()
    sim.close()


def upload(node: int, index: int, sub: int) -> tuple[int, bytes]:
    return 0x600 + node, struct.pack("<BHB4x", 0x40, index, sub)


def answer_u32(node: int, index: int, sub: int, value: int) -> tuple[int, bytes]:
    return 0x580 + node, struct.pack("<BHBI", 0x43, index, sub, value)


def test_bring_up_reads_the_drives_motor_sensor_and_gear_objects(rig) -> None:
    _sim, net, sniffer, _ = rig
    net.bring_up()
    log = frames(sniffer)
    expected = [
        upload(1, 0x6076, 0),
        answer_u32(1, 0x6076, 0, 512_347),  # 5B D1 07 00: 0.512347 Nm
        upload(1, 0x6402, 0),
        (0x581, bytes([0x4B, 0x02, 0x64, 0x00, 0x0B, 0x00, 0, 0])),  # u16: 11
        upload(1, 0x3001, 1),
        answer_u32(1, 0x3001, 1, 4760),  # mA
        upload(1, 0x3000, 1),
        answer_u32(1, 0x3000, 1, 0x0010_0301),
        upload(1, 0x3003, 1),
        answer_u32(1, 0x3003, 1, 448),
        upload(1, 0x3003, 2),
        answer_u32(1, 0x3003, 2, 3),
        upload(1, 0x3010, 1),
        answer_u32(1, 0x3010, 1, 800),
        upload(1, 0x3012, 2),
        (0x581, bytes([0x43, 0x12, 0x30, 0x02, 0x00, 0x0D, 0x0C, 0x00])),  # 13 + 12 bits
        (0x601, bytes([0x2F, 0x60, 0x60, 0x00, 0x0A, 0, 0, 0])),  # then: write 0x6060 = 10
    ]
    it = iter(f for f in log if f[0] in (0x601, 0x581))
    for want in expected:  # in this order, other frames may come in between
        assert want in it, f"missing or out of order: 0x{want[0]:03X} {want[1].hex()}"
    # read, never written: no SDO download to 0x3000..0x3012, 0x6076 or 0x6402
    writes = [d for cob, d in log if 0x601 <= cob <= 0x602 and d[0] >> 5 == 1]
    touched = {struct.unpack_from("<H", d, 1)[0] for d in writes}
    assert not touched & {0x3000, 0x3001, 0x3003, 0x3010, 0x3012, 0x6076, 0x6402}


def test_torque_is_per_mille_of_the_drives_rated_torque(rig) -> None:
    _sim, net, sniffer, plants = rig
    net.bring_up()
    frames(sniffer)
    net.cycle({"hip_right": 0.1, "hip_left": -0.1})
    log = dict(frames(sniffer))
    # 0.1 Nm / 0.512347 Nm * 1000 = 195.2 -> 195 (the old fixed 0.5 Nm gave 200)
    assert log[0x201] == struct.pack("<Hh", 0x000F, 195)
    assert log[0x202] == struct.pack("<Hh", 0x000F, -195)
    fb = net.cycle({"hip_right": 0.1})["hip_right"]
    assert fb is not None
    assert plants["hip_right"].torque_actual == pytest.approx(195 * 0.512347e-3)
    assert fb.torque_actual == pytest.approx(195 * 0.512347e-3)


def test_feedback_is_read_in_the_drives_encoder_resolutions(rig) -> None:
    _sim, net, _, plants = rig
    net.bring_up()
    for q in (0.3, 1.7, -2.9):
        plants["hip_right"].output_angle = q
        plants["hip_right"].motor_angle = q * GEAR_RATIO
        fb = net.cycle({})["hip_right"]
        assert fb is not None
        # 13-bit SSI: 8192 counts per turn (the old fixed 16384 read this as q / 2)
        assert fb.q == pytest.approx(q, abs=math.pi / 8192)
        # 800 pulses = 3200 counts per motor turn, through 448/3, aligned to q at 0.3 rad
        # (within a count of each encoder)
        assert fb.q_motor == pytest.approx(q, abs=math.pi / 8192 + 2 * math.pi / 3200 / GEAR_RATIO)


@pytest.mark.parametrize(
    ("key", "value", "line"),
    [
        (
            "rated_torque",
            0.5,
            "node 1: hip_right: 0x6076:00 Motor rated torque is 0.5123 Nm on the drive, "
            "0.5000 Nm in the config (hardware.joints.hip_right.rated_torque: set it to "
            "the drive's value or remove it)",
        ),
        (
            "output_counts_per_rev",
            16384,
            "node 1: hip_right: 0x3012:02 SSI number of data bits has 13 single-turn bits "
            "= 8192 counts per turn on the drive, 16384 in the config "
            "(hardware.joints.hip_right.output_counts_per_rev: set it to the drive's value "
            "or remove it)",
        ),
        (
            "motor_counts_per_rev",
            4096,
            "node 1: hip_right: 0x3010:01 Digital incremental encoder 1 number of pulses is "
            "800 pulses = 3200 counts per turn on the drive, 4096 in the config "
            "(hardware.joints.hip_right.motor_counts_per_rev: set it to the drive's value "
            "or remove it)",
        ),
        (
            "gear_ratio",
            100.0,
            "node 1: hip_right: 0x3003 gear reduction is 448/3 = 149.3333 on the drive, "
            "100.0000 in the config (hardware.joints.hip_right.gear_ratio: set it to the "
            "drive's value or remove it)",
        ),
    ],
)
def test_a_config_value_that_disagrees_stops_bring_up_with_one_line(key, value, line) -> None:
    params = apply_patch(Params(), {"hardware": {"joints": {"hip_right": {key: value}}}})
    channel = f"test-{uuid.uuid4()}"
    plants = {"hip_right": RigidLink(), "hip_left": RigidLink()}
    with SimulatedBus(params, channel=channel, plants=plants) as sim:
        sniffer = can.Bus(interface="virtual", channel=channel)
        net = sim.master_network()
        with pytest.raises(DriveError) as err:
            net.bring_up()
        assert str(err.value) == line
        # stopped before any configuration: no PDO mapping written, nothing enabled
        log = frames(sniffer)
        assert not [
            d for cob, d in log if cob == 0x601 and d[0] >> 5 == 1 and d[1:3] == b"\x00\x16"
        ]
        assert all(d.state != "Operation enabled" for d in sim.drives.values())
        sniffer.shutdown()


def test_config_values_that_agree_with_the_drive_are_accepted() -> None:
    agree = {"rated_torque": 0.5125, "gear_ratio": 149.3333333, "motor_counts_per_rev": 3200,
             "output_counts_per_rev": 8192}  # fmt: skip
    params = apply_patch(Params(), {"hardware": {"joints": {"hip_left": agree}}})
    with SimulatedBus(params, channel=f"test-{uuid.uuid4()}") as sim:
        net = sim.master_network()
        net.bring_up()
        assert net.state_of("hip_left") == "Operation enabled"
        net.close()


def test_a_drive_without_motor_data_is_refused() -> None:
    with SimulatedBus(Params(), channel=f"test-{uuid.uuid4()}") as sim:
        sim.drive(2).od[(0x6076, 0)] = 0  # maxon's default before commissioning
        net = sim.master_network()
        with pytest.raises(DriveError, match=r"^node 2: hip_left: 0x6076:00 Motor rated torque"
                           r" is 0: the drive has no motor data \(commission"):  # fmt: skip
            net.bring_up()


def test_what_the_drive_reported_is_in_the_network_state_and_the_sidecar(tmp_path) -> None:
    from controller.hardware import build_controller

    loop, _hw = build_controller(Params(), scenario="walk", duration=1.0)
    try:
        assert loop.status()["drives"] == {}  # nothing read yet
        loop.bring_up()
        drives = loop.status()["drives"]
        assert set(drives) == {"hip_right", "hip_left"}
        right = drives["hip_right"]
        assert right["node"] == 1
        assert right["rated_torque_nm"] == pytest.approx(0.512347)
        assert right["motor_type"] == {"code": 11, "name": "trapezoidal PM BL motor"}
        assert right["motor_data"]["nominal_current_a"] == pytest.approx(4.76)
        assert right["motor_data"]["pole_pairs"] == 12
        assert right["gear"] == {"numerator": 448, "denominator": 3, "ratio": 448 / 3}
        assert right["motor_encoder"] == {"pulses": 800, "counts_per_rev": 3200}
        assert right["output_encoder"]["counts_per_rev"] == 8192
        assert right["axis"]["sensor_2"] == "SSI absolute encoder"
        assert right["warnings"] == []
        json.dumps(drives)  # plain values
        loop.start_recording(tmp_path / "r.csv", {"source": "test"})
        loop.run_for(0.05)
        loop.stop_recording()
        meta = json.loads((tmp_path / "r.meta.json").read_text())
        assert meta["drives"]["hip_left"]["rated_torque_nm"] == pytest.approx(0.512347)
    finally:
        loop.close()


def test_the_simulated_drive_powers_up_with_the_factory_values() -> None:
    with SimulatedBus(Params(), channel=f"test-{uuid.uuid4()}") as sim:
        od = sim.drive(1).od
        for obj, value in FACTORY.values().items():
            assert od[(obj.index, obj.subindex)] == value, str(obj)
        assert FACTORY.torque_constant * FACTORY.nominal_current == pytest.approx(
            FACTORY.motor_rated_torque * 1000, rel=1e-5
        )  # 0x6076 is the torque constant times the nominal current


def _weak(current_ma: int) -> FactoryConfiguration:
    """maxon's commissioning with a lower output current limit (0x3001:02)."""
    return dataclasses.replace(FACTORY, output_current_limit=current_ma)


def test_the_simulated_drive_delivers_no_more_than_its_current_limit() -> None:
    # 2 A x 107.636 mNm/A = 0.2153 Nm: a command of 0.4 Nm reaches the motor clipped
    plants = {"hip_right": RigidLink(), "hip_left": RigidLink()}
    with SimulatedBus(Params(), channel=f"test-{uuid.uuid4()}", plants=plants,
                      factory=_weak(2000)) as sim:  # fmt: skip
        net = sim.master_network()
        net.bring_up()
        for _ in range(3):
            fb = net.cycle({"hip_right": 0.4, "hip_left": -0.1})
        assert plants["hip_right"].torque_actual == pytest.approx(2.0 * 0.107636)
        assert plants["hip_left"].torque_actual == pytest.approx(-0.1, abs=1e-3)
        assert fb["hip_right"].torque_actual == pytest.approx(0.2153, abs=1e-3)  # 0x6077 says so
        net.close()


def test_a_drive_that_cannot_deliver_the_torque_limit_is_refused_at_bring_up() -> None:
    from controller.loop import ControlLoop

    # control.torque_limit 0.275 Nm; the right drive gives at most 0.2153 Nm
    params = Params()
    with SimulatedBus(params, channel=f"test-{uuid.uuid4()}",
                      factories={"hip_right": _weak(2000)}) as sim:  # fmt: skip
        loop = ControlLoop(params, sim.master_network())
        with pytest.raises(DriveError) as err:
            loop.bring_up()
        assert str(err.value) == (
            "node 1: control.torque_limit 0.2750 Nm is above what hip_right's drive "
            "delivers, 0.2153 Nm (0x3001:02 Output current limit 2000 mA x 0x3001:05 "
            "Torque constant 107636 µNm/A, or 2000 per mille of 0x6076:00 Motor rated "
            "torque): lower control.torque_limit"
        )
        assert all(d.state != "Operation enabled" for d in sim.drives.values())
        loop.close()
    # the same drive with a limit it can deliver comes up
    low = apply_patch(params, {"control": {"torque_limit": 0.2}})
    with SimulatedBus(low, channel=f"test-{uuid.uuid4()}",
                      factories={"hip_right": _weak(2000)}) as sim:  # fmt: skip
        loop = ControlLoop(low, sim.master_network())
        loop.bring_up()
        assert all(d.state == "Operation enabled" for d in sim.drives.values())
        loop.close()


def test_raising_the_torque_limit_beyond_a_drive_is_refused_and_changes_nothing() -> None:
    from controller.loop import ControlLoop

    # 4 A: 0.4305 Nm on the left drive
    params = Params()
    with SimulatedBus(params, channel=f"test-{uuid.uuid4()}",
                      factories={"hip_left": _weak(4000)}) as sim:  # fmt: skip
        loop = ControlLoop(params, sim.master_network())
        loop.bring_up()
        loop.run_for(0.01)
        with pytest.raises(ConfigError, match=r"^node 2: control.torque_limit 0.5000 Nm is "
                           r"above what hip_left's drive delivers, 0.4305 Nm"):  # fmt: skip
            loop.update_params({"control": {"torque_limit": 0.5}}, "test")
        assert loop.params().control.torque_limit == 0.275
        assert not [c for c in loop.changes() if c.key == "control.torque_limit"]
        assert (
            loop.update_params({"control": {"torque_limit": 0.43}}, "test").control.torque_limit
            == 0.43
        )
        loop.close()


def test_drives_names_a_torque_limit_that_a_drive_cannot_deliver() -> None:
    from controller.canopen import scan
    from controller.sim.bus import open_virtual

    with SimulatedBus(Params(), channel=f"test-{uuid.uuid4()}",
                      factories={"hip_left": _weak(2000)}) as sim:  # fmt: skip
        bus = open_virtual(sim.channel)
        try:
            reports = scan.scan(bus, Params().hardware.joints, sdo_timeout_s=0.2,
                                service=sim.pump)  # fmt: skip
        finally:
            bus.shutdown()
    scan.check(reports, Params().hardware.joints, torque_limit=0.275)
    by_node = {r.node: r for r in reports}
    assert by_node[1].problems == []
    assert by_node[2].problems == [
        "control.torque_limit 0.2750 Nm is above what hip_left's drive delivers, 0.2153 Nm "
        "(0x3001:02 Output current limit 2000 mA x 0x3001:05 Torque constant 107636 µNm/A, "
        "or 2000 per mille of 0x6076:00 Motor rated torque): lower control.torque_limit"
    ]


def test_a_drive_not_set_up_to_read_the_output_encoder_is_named_at_bring_up(caplog) -> None:
    # maxon's DCF has no sensor 2: a drive left so streams 0 as the output position,
    # and only `exoassist drives` said why the encoder check then faulted
    factory = dataclasses.replace(FACTORY, sensors_configuration=0x0010_0001)
    with SimulatedBus(Params(), channel=f"test-{uuid.uuid4()}", factory=factory) as sim:
        net = sim.master_network()
        with caplog.at_level("WARNING", logger="exoassist.canopen"):
            net.bring_up()
        net.close()
    named = [r.getMessage() for r in caplog.records if r.name == "exoassist.canopen"]
    assert len(named) == 2 and all("sensor 2 is none" in m for m in named)
    assert named[0].startswith("hip_right: 0x3000:01 Sensors configuration 0x00100001")
