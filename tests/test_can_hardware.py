"""`--hardware can`: the master on a python-can bus it opened itself, the simulated drives
answering from a thread of their own (as real drives would), on a `virtual` channel."""

from __future__ import annotations

import itertools
import json
import uuid

import can
import pytest
from canopen_rig import drives_on_a_bus

from app.cli import main
from controller.config import Params, apply_patch, load_params
from controller.hardware import HardwareError, open_can_bus

# the code path, not the timing of a shared machine
LENIENT = ["--set", "safety.stale_cycles=50", "--set", "safety.overrun_streak=10000"]


def test_run_on_a_can_bus_is_always_paced(tmp_path) -> None:
    channel = f"test-run-can-{uuid.uuid4()}"
    met = tmp_path / "m.json"
    with drives_on_a_bus(Params(), channel):
        rc = main(["run", "--hardware", "can", "--set", "hardware.can.interface=virtual",
                   "--set", f"hardware.can.channel={channel}", *LENIENT,
                   "--duration", "0.3", "--metrics", str(met)])  # fmt: skip
    m = json.loads(met.read_text())
    # no --realtime: SYNC still follows 0x60C2's period on a real bus
    assert m["loop"]["paced"] is True and m["loop"]["cycles"] == 300
    assert rc == (1 if m["faults"] else 0)
    # nothing measures the cuff on real drives: not measured, rather than a perfect 0
    assert m["interaction_rms"] is None
    assert all(v is None for v in m["interaction_rms_by_leg"].values())


def test_python_can_environment_chooses_the_bus_when_the_config_does_not(monkeypatch) -> None:
    channel = f"test-env-{uuid.uuid4()}"
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", channel)
    params = load_params(None, ["hardware.kind=can"])
    assert params.hardware.can.interface is None and params.hardware.can.channel is None
    bus = open_can_bus(params)
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        bus.send(can.Message(arbitration_id=0x77F, data=b"\x05", is_extended_id=False))
        got = peer.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x77F
    finally:
        bus.shutdown()
        peer.shutdown()


def test_python_can_config_file_is_honoured(monkeypatch, tmp_path) -> None:
    channel = f"test-canrc-{uuid.uuid4()}"
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    (tmp_path / ".canrc").write_text(f"[default]\ninterface = virtual\nchannel = {channel}\n")
    bus = open_can_bus(apply_patch(Params(), {"hardware": {"kind": "can"}}))
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        peer.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))
        got = bus.recv(timeout=1.0)
        assert got is not None and got.arbitration_id == 0x181
    finally:
        bus.shutdown()
        peer.shutdown()


def test_an_interface_given_in_the_config_wins_over_python_cans(monkeypatch) -> None:
    monkeypatch.setenv("CAN_INTERFACE", "no-such-interface")
    channel = f"test-given-{uuid.uuid4()}"
    p = load_params(
        None,
        ["hardware.kind=can", "hardware.can.interface=virtual", f"hardware.can.channel={channel}"],
    )
    bus = open_can_bus(p)
    try:
        assert bus.channel_info.endswith(channel) or channel in str(bus.channel_info)
    finally:
        bus.shutdown()


@pytest.mark.parametrize("interface", [None, "config"])
def test_no_python_can_configuration_is_an_error_not_a_silent_virtual_bus(
    monkeypatch, tmp_path, interface
) -> None:
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    patch = {"hardware": {"kind": "can", "can": {"interface": interface}}}
    # one line naming where an interface can be given, not python-can's traceback
    with pytest.raises(HardwareError, match="no CAN interface is configured: set hardware"):
        open_can_bus(apply_patch(Params(), patch))


@pytest.mark.parametrize("command", [["run", "--duration", "0.5"], ["drives"]])
def test_run_and_drives_without_a_bus_say_so_in_one_line(
    monkeypatch, tmp_path, capsys, command
) -> None:
    # serve said it in one line; run and drives printed python-can's traceback
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    rc = main([*command, "--hardware", "can"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.strip().splitlines() == [
        f"exoassist {command[0]}: error: no CAN interface is configured: set "
        "hardware.can.interface and hardware.can.channel (e.g. --set "
        "hardware.can.interface=socketcan --set hardware.can.channel=can0) or python-can's "
        "own configuration (~/.canrc, /etc/can.conf, CAN_INTERFACE / CAN_CHANNEL)"
    ]


def test_the_host_heartbeat_keeps_real_time_when_cycles_run_late() -> None:
    """A real drive's 0x1016 watch times our heartbeat in real time (3 x 100 ms). The
    master counted it in cycles: with cycles running late (1.47 ms instead of 1 ms, seen
    on a loaded machine) the gaps reached 308 ms and both drives tripped (EMCY 0x8130)."""
    import time

    from controller.canopen import od
    from controller.canopen.network import DriveNetwork, NetworkSettings

    channel = f"test-hb-{uuid.uuid4()}"
    p = apply_patch(Params(), {"hardware": {"kind": "can", "can": {
        "interface": "virtual", "channel": channel}}})  # fmt: skip
    host = od.heartbeat_cob_id(p.hardware.can.host_node_id)
    with drives_on_a_bus(p, channel):
        bus = can.Bus(interface="virtual", channel=channel)
        sniffer = can.Bus(interface="virtual", channel=channel)
        net = DriveNetwork(bus, p.hardware.joints, NetworkSettings.of(p), clock=time.monotonic)
        try:
            net.bring_up()
            while sniffer.recv(timeout=0.0) is not None:
                pass
            t_end = time.monotonic() + 1.0
            while time.monotonic() < t_end:
                net.cycle({})
                time.sleep(0.004)  # every cycle late: ~4-5 ms instead of 1 ms
            beats = []
            while (msg := sniffer.recv(timeout=0.0)) is not None:
                if msg.arbitration_id == host:
                    beats.append(msg.timestamp)
        finally:
            net.close()
            sniffer.shutdown()
            bus.shutdown()
    gaps = [b - a for a, b in itertools.pairwise(beats)]
    assert len(beats) >= 8, beats
    assert max(gaps) < 0.1 + 0.02, gaps  # a heartbeat period, and a late cycle at most


def test_a_drive_that_boots_after_the_host_is_waited_for() -> None:
    """Switched on with the host, a drive may still boot when bring-up first asks: the
    request is lost and it answers only the next one. Bring-up used to stop at the
    first unanswered SDO ("no answer within 0.500 s")."""
    import threading
    import time

    from controller.canopen import cia402
    from controller.canopen.network import DriveNetwork, NetworkSettings

    channel = f"test-boot-{uuid.uuid4()}"
    p = apply_patch(Params(), {"hardware": {"kind": "can", "can": {
        "interface": "virtual", "channel": channel}}})  # fmt: skip

    def booting(sim) -> None:
        drive = sim.drive("hip_left")
        drive.bus_off = True  # not on the bus yet: nothing answered
        threading.Timer(1.2, lambda: setattr(drive, "bus_off", False)).start()

    with drives_on_a_bus(p, channel, prepare=booting):
        bus = can.Bus(interface="virtual", channel=channel)
        net = DriveNetwork(bus, p.hardware.joints, NetworkSettings.of(p), clock=time.monotonic)
        try:
            t0 = time.monotonic()
            net.bring_up()
            assert time.monotonic() - t0 > 1.0  # it waited for the late drive
            assert net.state_of("hip_left") == cia402.OPERATION_ENABLED
            assert net.state_of("hip_right") == cia402.OPERATION_ENABLED
        finally:
            net.close()
            bus.shutdown()


def test_the_host_heartbeat_goes_on_while_an_sdo_answer_is_awaited() -> None:
    """Configuring a rebooted drive again takes some fifty SDO requests, each waited for;
    no host heartbeat went out meanwhile, and the other drive's 0x1016 watch tripped."""
    import time

    from controller.canopen import od
    from controller.canopen.network import DriveNetwork, NetworkSettings
    from controller.canopen.sdo import SdoError

    channel = f"test-hb-sdo-{uuid.uuid4()}"
    p = apply_patch(Params(), {"hardware": {"kind": "can", "can": {
        "interface": "virtual", "channel": channel, "sdo_timeout_s": 0.6}}})  # fmt: skip
    host = od.heartbeat_cob_id(p.hardware.can.host_node_id)
    with drives_on_a_bus(p, channel) as sim:
        bus = can.Bus(interface="virtual", channel=channel)
        sniffer = can.Bus(interface="virtual", channel=channel)
        net = DriveNetwork(bus, p.hardware.joints, NetworkSettings.of(p), clock=time.monotonic)
        try:
            net.bring_up()
            net.cycle({})
            sim.drive(1).sdo_server.answer = lambda data: None  # it answers no SDO
            while sniffer.recv(timeout=0.0) is not None:
                pass
            with pytest.raises(SdoError, match=r"no answer within 0\.600 s"):
                net.sdo(1).upload_int(od.DEVICE_TYPE)
            beats = []
            while (msg := sniffer.recv(timeout=0.0)) is not None:
                if msg.arbitration_id == host:
                    beats.append(msg.timestamp)
            # the other drive's watch saw the host all along
            assert sim.drive(2).error_code == 0
        finally:
            net.close()
            sniffer.shutdown()
            bus.shutdown()
    gaps = [b - a for a, b in itertools.pairwise(beats)]
    assert len(beats) >= 5, beats
    assert max(gaps) < 0.1 + 0.02, gaps
