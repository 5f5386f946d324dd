"""SimVirtualBus (controller/sim/bus.py): the simulator's master bus takes a
direct path through python-can's `virtual` interface, and must be indistinguishable
from a plain VirtualBus for everything else on the channel."""

from __future__ import annotations

import copy
import logging
import math
import struct
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest
from can.interfaces.virtual import VirtualBus
from canopen_rig import ROUND_UNIT, RigidLink

from controller.canopen import od
from controller.canopen.frames import frame
from controller.config import Params
from controller.sim.bus import SimVirtualBus, open_virtual
from controller.sim.channel import SimulatedBus

FIELDS = sorted(set(can.Message.__slots__) - {"__weakref__", "timestamp"})


def _channel() -> str:
    return f"test-sim-bus-{uuid.uuid4()}"


def _fields(msg: can.Message, *but: str) -> tuple:
    return tuple(getattr(msg, f) for f in FIELDS if f not in but)


def _traffic() -> list[can.Message]:
    """Frames and plain messages, standard and extended, data and remote."""
    return [
        frame(0x201, b"\x0f\x00\xc8\x00"),
        frame(od.SYNC_COB_ID),
        can.Message(arbitration_id=0x181, data=b"12345678", is_extended_id=False),
        can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True),
        frame(0x77F, bytearray(b"\x05")),
        can.Message(arbitration_id=0x202, is_remote_frame=True, is_extended_id=False, dlc=4),
    ]


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


@pytest.fixture
def pair() -> Iterator[tuple[SimVirtualBus, VirtualBus, VirtualBus]]:
    """A lean bus, a plain VirtualBus peer and a plain sniffer on one channel."""
    channel = _channel()
    lean = open_virtual(channel)
    peer = can.Bus(interface="virtual", channel=channel)
    sniffer = can.Bus(interface="virtual", channel=channel)
    yield lean, peer, sniffer
    for bus in (lean, peer, sniffer):
        bus.shutdown()


def test_open_virtual_is_a_virtual_bus_on_the_channel(pair) -> None:
    lean, peer, _ = pair
    assert isinstance(lean, VirtualBus) and type(lean) is SimVirtualBus
    assert lean.channel is peer.channel  # python-can's own registry of the channel
    assert lean.queue in peer.channel


def test_sent_frames_reach_every_listener_as_from_a_plain_virtual_bus(pair) -> None:
    lean, peer, sniffer = pair
    for msg in _traffic():
        lean.send(msg)
    got_peer, got_sniffer = _drain(peer), _drain(sniffer)

    # the same traffic from a plain VirtualBus, to a plain listener
    channel = _channel()
    plain, listener = (can.Bus(interface="virtual", channel=channel) for _ in range(2))
    before = time.time()
    for msg in _traffic():
        plain.send(msg)
    want = _drain(listener)
    plain.shutdown()
    listener.shutdown()

    for got in (got_peer, got_sniffer):
        assert [_fields(m, "channel") for m in got] == [_fields(m, "channel") for m in want]
        assert all(m.channel == lean.channel_id for m in got)
        assert all(m.is_rx for m in got)
        assert all(abs(m.timestamp - before) < 60 for m in got)  # stamped at the send
        # a Frame is delivered as itself (its deep copy), a plain Message as a copy
        assert [type(m) for m in got] == [type(m) for m in want]
    assert got_peer[0] is got_sniffer[0]  # one Frame object, as VirtualBus delivers it
    assert got_peer[2] is not got_sniffer[2]  # plain messages: a deep copy each
    assert _drain(lean) == []  # not its own messages


def test_received_frames_come_in_order_and_unchanged(pair) -> None:
    lean, peer, sniffer = pair
    sent = _traffic()
    for msg in sent:
        peer.send(msg)
    got = _drain(lean)
    assert [_fields(m) for m in got] == [_fields(m) for m in _drain(sniffer)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]
    assert lean.recv(timeout=0.0) is None
    assert lean.recv(timeout=0) is None


def test_filters_are_honoured_through_the_base_class(pair) -> None:
    lean, peer, _ = pair
    plain = can.Bus(interface="virtual", channel=lean.channel_id)
    accept = [{"can_id": 0x180, "can_mask": 0x780, "extended": False}]
    for bus in (lean, plain):
        bus.set_filters(accept)
    for msg in _traffic():
        peer.send(msg)

    def polled(bus: can.BusABC) -> list[int | None]:
        # BusABC.recv(0) gives up at the first frame the filters reject: as python-can
        out = []
        for _ in range(len(_traffic()) + 1):
            msg = bus.recv(timeout=0.0)
            out.append(None if msg is None else msg.arbitration_id)
        return out

    got = polled(lean)
    assert got == polled(plain)
    assert 0x181 in got and not {0x201, 0x080, 0x1ABCDE, 0x77F, 0x202} & set(got)
    for bus in (lean, plain):
        bus.set_filters(None)
    peer.send(frame(0x202, b"\x00"))
    assert [m.arbitration_id for m in _drain(lean)] == [0x202]
    plain.shutdown()


def test_recv_with_a_timeout_still_waits(pair) -> None:
    lean, peer, _ = pair
    threading.Timer(0.05, lambda: peer.send(frame(0x181, b"late"))).start()
    t0 = time.monotonic()
    msg = lean.recv(timeout=2.0)
    assert msg is not None and bytes(msg.data) == b"late"
    assert time.monotonic() - t0 >= 0.04  # it waited for the frame
    t0 = time.monotonic()
    assert lean.recv(timeout=0.05) is None  # and times out as python-can does
    assert time.monotonic() - t0 >= 0.04


def test_a_waiting_reader_is_woken_by_a_lean_send() -> None:
    channel = _channel()
    lean = open_virtual(channel)
    waiting = can.Bus(interface="virtual", channel=channel)
    got: list[can.Message | None] = []
    reader = threading.Thread(target=lambda: got.append(waiting.recv(timeout=5.0)))
    reader.start()
    time.sleep(0.05)  # the reader waits in Queue.get()
    t0 = time.monotonic()
    lean.send(frame(0x080))
    reader.join(timeout=5.0)
    assert got and got[0] is not None and got[0].arbitration_id == 0x080
    assert time.monotonic() - t0 < 1.0  # woken, not timed out
    lean.shutdown()
    waiting.shutdown()


def test_closed_bus_raises_as_python_can_does(pair) -> None:
    lean, _, _ = pair
    lean.shutdown()
    with pytest.raises(can.CanOperationError):
        lean.send(frame(0x080))
    with pytest.raises(can.CanOperationError):
        lean.recv(timeout=0.0)


def test_own_messages_and_bounded_queues_take_the_base_class() -> None:
    channel = _channel()
    own = SimVirtualBus(channel, receive_own_messages=True)
    bounded = SimVirtualBus(channel, rx_queue_size=1)
    try:
        f = frame(0x181, b"1")
        own.send(f)
        assert own.recv(timeout=0.0) is f  # its own message, as VirtualBus echoes it
        assert bounded.recv(timeout=0.0) is f
        own.send(frame(0x182, b"2"))
        with pytest.raises(can.CanOperationError):
            own.send(frame(0x183, b"3"), timeout=0.01)  # the bounded queue is full
        assert bounded.recv(timeout=0.0).arbitration_id == 0x182
    finally:
        own.shutdown()
        bounded.shutdown()


def test_receive_logging_as_in_python_can(pair, caplog) -> None:
    lean, peer, _ = pair
    peer.send(frame(0x181, b"\x01"))
    with caplog.at_level(1, logger="can.bus"):
        msg = lean.recv(timeout=0.0)
    assert msg is not None
    assert [r.getMessage() for r in caplog.records if r.name == "can.bus"] == [f"Received: {msg}"]
    caplog.clear()
    logging.getLogger("can.bus").setLevel(logging.WARNING)
    peer.send(frame(0x181, b"\x02"))
    assert lean.recv(timeout=0.0) is not None
    assert not [r for r in caplog.records if r.name == "can.bus"]
    logging.getLogger("can.bus").setLevel(logging.NOTSET)


def test_frames_are_not_copied_and_plain_messages_are(pair) -> None:
    lean, peer, _ = pair
    f = frame(0x201, b"\x00\x00\x00\x00")
    lean.send(f)
    assert peer.recv(timeout=0.0) is f and copy.deepcopy(f) is f
    m = can.Message(arbitration_id=0x201, data=b"\x00", is_extended_id=False)
    lean.send(m)
    got = peer.recv(timeout=0.0)
    assert got is not m and got.equals(m, timestamp_delta=None, check_channel=False)


# --- the master and the simulator on it --------------------------------------------


def test_master_network_on_the_lean_bus_and_a_sniffer_sees_everything() -> None:
    channel = _channel()
    params = Params()
    plants = {"hip_right": RigidLink(0.2), "hip_left": RigidLink(-0.1)}
    with SimulatedBus(params, channel=channel, plants=plants) as sim:
        sniffer = can.Bus(interface="virtual", channel=channel)
        net = sim.master_network()
        assert type(net.bus) is SimVirtualBus
        net.bring_up()
        _drain(sniffer)
        for _ in range(3):
            net.cycle({"hip_right": 0.1, "hip_left": -0.1})
        ids = [m.arbitration_id for m in _drain(sniffer)]
        cycle = [0x201, 0x202, 0x080, 0x181, 0x281, 0x182, 0x282]
        assert [i for i in ids if i != 0x77F] == cycle * 3  # host heartbeat aside
        sniffer.shutdown()


@pytest.mark.parametrize(
    ("tau", "permille"),
    [(0.0, 0), (0.1, 200), (-0.1, -200), (0.0004, 0), (-0.00025, 0), (0.27, 540), (0.3, 600),
     (0.275, 550), (0.5, 1000), (-7.0, -2000), (1e300, 2000), (-1e-300, 0), (3, 2000),
     (-2, -2000), (True, 0), (math.nan, 0), (math.inf, 0), (-math.inf, 0), (None, 0),
     ("0.1", 0), (10**400, 0)],
)  # fmt: skip
def test_rpdo_torque_is_per_mille_of_rated_torque_clipped_to_the_object(tau, permille) -> None:
    # rated torque 0.5 Nm: 0x6071 = tau / 0.5 Nm * 1000 toward zero (0.8 per mille is
    # 0), within ±2000 (the object's range); no torque limit on this layer (the loop
    # saturates once, before it), and anything that is not a number is zero torque
    channel = _channel()
    params = Params()
    plants = {"hip_right": RigidLink(0.0), "hip_left": RigidLink(0.0)}
    with SimulatedBus(params, channel=channel, plants=plants, factory=ROUND_UNIT) as sim:
        sniffer = can.Bus(interface="virtual", channel=channel)
        net = sim.master_network()
        net.bring_up()
        _drain(sniffer)
        net.cycle({"hip_right": tau})
        rpdo = {m.arbitration_id: bytes(m.data) for m in _drain(sniffer)}[0x201]
        assert struct.unpack("<Hh", rpdo)[1] == permille
        sniffer.shutdown()
