"""The torque limit has one owner: a runtime change reaches the frames on the bus, the
drive's reported torque and the recording alike (what is recorded is what goes out)."""

from __future__ import annotations

import itertools
import struct

import can
import numpy as np
import pytest

from controller.canopen import od
from controller.config import Params, apply_patch
from controller.hardware import build_controller
from controller.recording import read_recording
from controller.sim.od import FACTORY

_channels = itertools.count()
# the simulated drives' own 0x6076 (read at bring-up): 0x6071 is per mille of it
RATED_NM = FACTORY.motor_rated_torque * 1e-6


def _sent_permille(sniffer: can.BusABC) -> list[int]:
    out = []
    while (msg := sniffer.recv(timeout=0.0)) is not None:
        if msg.arbitration_id in (od.rpdo_cob_id(1, 1), od.rpdo_cob_id(1, 2)):
            out.append(struct.unpack(od.RPDO1_FORMAT, msg.data)[1])
    return out


def test_a_runtime_torque_limit_reaches_the_wire_and_tau_actual(tmp_path) -> None:
    channel = f"test-limit-{next(_channels)}"
    # a stiff transparency saturates the command whenever the leg moves in the play; the
    # robust variant's assistance is on from the second stride, so the command also
    # saturates through 3.5-6 s long enough for the drive's reported torque to follow
    params = apply_patch(
        Params(),
        {
            "hardware": {"can": {"channel": channel}},
            "transparency": {"k_t": 200.0},
            "oscillator": {"variant": "robust"},
        },
    )
    loop, _hw = build_controller(params, scenario="walk", duration=30.0)
    sniffer = can.Bus(interface="virtual", channel=channel)
    rec = tmp_path / "limit.csv"
    try:
        loop.start_recording(rec, {"source": "test"})
        phases: dict[str, list[int]] = {"0.275": [], "0.45": [], "0.1": []}
        current = ["0.275"]

        def on_cycle(k: int) -> None:
            phases[current[0]].extend(_sent_permille(sniffer))
            if k == 3000:
                loop.update_params({"control": {"torque_limit": 0.45}}, "test")
                current[0] = "0.45"
            elif k == 6000:
                loop.update_params({"control": {"torque_limit": 0.1}}, "test")
                current[0] = "0.1"

        loop.run_for(9.0, on_cycle=on_cycle)
        loop.stop_recording()
    finally:
        loop.close()
        sniffer.shutdown()
    # on the wire: never beyond the limit in effect, and the raised limit is used
    for limit, sent in (
        ("0.275", phases["0.275"]),
        ("0.45", phases["0.45"]),
        ("0.1", phases["0.1"]),
    ):
        bound = round(float(limit) / RATED_NM * 1000)
        assert sent and max(abs(v) for v in sent) <= bound, limit
    # saturated at the raised limit, then at the lowered one
    assert max(abs(v) for v in phases["0.45"]) == round(0.45 / RATED_NM * 1000)  # 878
    assert max(abs(v) for v in phases["0.1"][10:]) == round(0.1 / RATED_NM * 1000)  # 195
    # in the recording: tau as sent, and the drive's reported torque follows it
    data, _ = read_recording(rec)
    t = data["t"]
    for leg in ("right", "left"):
        tau, actual = data[f"tau_{leg}"], data[f"tau_actual_{leg}"]
        raised = (t > 3.5) & (t < 6.0)
        lowered = t > 6.5
        # (the simulated motor delivers up to the drive's current limit, 1.025 Nm)
        assert np.nanmax(np.abs(actual[raised])) == pytest.approx(0.45, abs=0.0005)
        assert np.nanmax(np.abs(tau[raised])) == pytest.approx(0.45)
        assert np.nanmax(np.abs(actual[lowered])) <= 0.1 + 0.0005  # one per mille
        assert np.nanmax(np.abs(tau[lowered])) <= 0.1
