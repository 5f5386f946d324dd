"""Unit conversions of the drive layer, CiA 402 state coding, EMCY decoding."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from controller.canopen import cia402
from controller.canopen.drive_config import DriveConfiguration
from controller.canopen.emcy import (
    EmcyFormatError,
    describe_error_code,
    describe_error_register,
    parse_emcy,
)
from controller.canopen.units import JointScale, interpolation_period
from controller.config import JointParams
from controller.sim.od import FactoryConfiguration

GEAR = 448.0 / 3.0


def joint(
    rated_torque: float = 0.5,
    motor_counts_per_rev: int = 4096,
    output_counts_per_rev: int = 16384,
    **kw: object,
) -> JointScale:
    """The scale of a joint (signs, offset: kw) on a drive that reports these values."""
    drive = DriveConfiguration(
        FactoryConfiguration(
            motor_rated_torque=round(rated_torque * 1e6),
            incremental_encoder_pulses=motor_counts_per_rev // 4,
            ssi_number_of_data_bits=(output_counts_per_rev.bit_length() - 1) << 8,
        ).values()
    )
    return JointScale.of(JointParams(name="hip_right", side="right", node_id=1, **kw), drive)


def test_torque_in_per_mille_of_rated_torque() -> None:
    j = joint(rated_torque=0.5)
    assert j.permille(0.1) == 200  # 0.1 / 0.5 * 1000
    assert j.permille(-0.0123) == -24  # -24.6 toward zero: never more than commanded
    assert j.torque(200) == pytest.approx(0.1)
    assert j.torque(-25) == pytest.approx(-0.0125)


@pytest.mark.parametrize("limit", [0.275, 0.2001, 0.0337, 0.05, 1.0, 0.3])
def test_what_the_drive_applies_never_exceeds_the_command(limit: float) -> None:
    # the loop saturates at control.torque_limit; the per mille sent must not round it
    # up (537 per mille of 0.512347 Nm was 0.275130 Nm for a 0.275 Nm limit)
    for sign in (1, -1):
        j = joint(rated_torque=0.512347, motor_sign=sign)
        for tau in (limit, -limit):
            applied = j.torque(j.permille(tau))
            assert abs(applied) <= limit + 1e-12, (limit, tau, applied)
            assert abs(applied) > limit - 0.512347 / 1000  # within one per mille of it
            assert applied * tau > 0


def test_torque_clips_to_the_object_range_and_non_finite_is_zero() -> None:
    j = joint(rated_torque=0.5)
    # never beyond the 0x6071 range (±2000 ‰); the torque limit is the loop's
    assert j.permille(10.0) == 2000
    assert j.permille(-10.0) == -2000
    assert j.permille(math.nan) == 0
    assert j.permille(math.inf) == 0


def test_motor_sign_reverses_torque_both_ways() -> None:
    j = joint(rated_torque=0.5, motor_sign=-1)
    assert j.permille(0.1) == -200
    assert j.torque(-200) == pytest.approx(0.1)


def test_motor_counts_to_rad_through_the_gear() -> None:
    j = joint(motor_counts_per_rev=4096)
    # one motor revolution is 1/(448/3) of an output revolution
    assert j.q_motor(4096) == pytest.approx(2 * math.pi / GEAR)
    # 448/3 motor revolutions make one output revolution
    assert j.q_motor(round(4096 * 448 / 3)) == pytest.approx(2 * math.pi, abs=1e-5)
    assert joint(motor_sign=-1).q_motor(1024) == pytest.approx(-math.pi / 2 / GEAR)
    assert j.q_motor(4096, offset=0.01) == pytest.approx(2 * math.pi / GEAR - 0.01)


def test_output_counts_with_sign_and_offset() -> None:
    j = joint(output_counts_per_rev=16384, output_offset=0.5)
    assert j.q(4096) == pytest.approx(math.pi / 2 - 0.5)
    jr = joint(output_counts_per_rev=16384, output_offset=0.5, output_sign=-1)
    assert jr.q(4096) == pytest.approx(-(math.pi / 2 - 0.5))
    # the single-turn reading wraps into [-π, π): 3/4 turn is -1/4 turn
    assert joint().q(12288) == pytest.approx(-math.pi / 2)


@given(
    q=st.floats(-3.0, 3.0),
    sign=st.sampled_from([-1, 1]),
    offset=st.floats(-3.1, 3.1),
)
def test_output_angle_round_trip(q: float, sign: int, offset: float) -> None:
    j = joint(output_sign=sign, output_offset=offset)
    back = j.q(j.output_counts(q))
    err = (back - q + math.pi) % (2 * math.pi) - math.pi
    assert abs(err) <= math.pi / 16384 + 1e-12  # half a count


@given(angle=st.floats(-2000.0, 2000.0), sign=st.sampled_from([-1, 1]))
def test_motor_angle_round_trip(angle: float, sign: int) -> None:
    j = joint(motor_sign=sign)
    q_motor = j.q_motor(j.motor_counts(angle))
    assert q_motor == pytest.approx(angle / GEAR, abs=math.pi / 4096 / GEAR + 1e-12)


def test_interpolation_period_encoding() -> None:
    assert interpolation_period(0.001) == (1, -3)
    assert interpolation_period(0.002) == (2, -3)
    assert interpolation_period(0.0005) == (5, -4)
    with pytest.raises(ValueError, match="not a multiple"):
        interpolation_period(0.00033)


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, cia402.NOT_READY_TO_SWITCH_ON),
        (0x0240, cia402.SWITCH_ON_DISABLED),
        (0x0221, cia402.READY_TO_SWITCH_ON),
        (0x0233, cia402.SWITCHED_ON),
        (0x1237, cia402.OPERATION_ENABLED),
        (0x0217, cia402.QUICK_STOP_ACTIVE),
        (0x021F, cia402.FAULT_REACTION_ACTIVE),
        (0x0208, cia402.FAULT),
        (0x0228, cia402.FAULT),  # bit 5 does not matter in Fault
    ],
)
def test_statusword_state_coding(statusword: int, state: str) -> None:
    assert cia402.state_from_statusword(statusword) == state


def test_device_state_machine_transitions() -> None:
    nxt = cia402.next_state
    assert nxt(cia402.SWITCH_ON_DISABLED, 0x0006, 0) == cia402.READY_TO_SWITCH_ON  # 2
    assert nxt(cia402.READY_TO_SWITCH_ON, 0x0007, 6) == cia402.SWITCHED_ON  # 3
    assert nxt(cia402.READY_TO_SWITCH_ON, 0x000F, 6) == cia402.OPERATION_ENABLED  # 3+4
    assert nxt(cia402.SWITCHED_ON, 0x000F, 7) == cia402.OPERATION_ENABLED  # 4
    assert nxt(cia402.OPERATION_ENABLED, 0x0007, 15) == cia402.SWITCHED_ON  # 5
    assert nxt(cia402.SWITCHED_ON, 0x0006, 7) == cia402.READY_TO_SWITCH_ON  # 6
    assert nxt(cia402.READY_TO_SWITCH_ON, 0x0000, 6) == cia402.SWITCH_ON_DISABLED  # 7
    assert nxt(cia402.OPERATION_ENABLED, 0x0006, 15) == cia402.READY_TO_SWITCH_ON  # 8
    assert nxt(cia402.OPERATION_ENABLED, 0x0000, 15) == cia402.SWITCH_ON_DISABLED  # 9
    assert nxt(cia402.SWITCHED_ON, 0x0000, 7) == cia402.SWITCH_ON_DISABLED  # 10
    assert nxt(cia402.OPERATION_ENABLED, 0x0002, 15) == cia402.QUICK_STOP_ACTIVE  # 11
    assert nxt(cia402.QUICK_STOP_ACTIVE, 0x0000, 2) == cia402.SWITCH_ON_DISABLED  # 12
    assert nxt(cia402.QUICK_STOP_ACTIVE, 0x000F, 2) == cia402.OPERATION_ENABLED  # 16
    # 15: fault reset on the rising edge of bit 7 only
    assert nxt(cia402.FAULT, 0x0080, 0x0000) == cia402.SWITCH_ON_DISABLED
    assert nxt(cia402.FAULT, 0x0080, 0x0080) == cia402.FAULT
    assert nxt(cia402.FAULT, 0x000F, 0x0000) == cia402.FAULT
    # a shutdown does not enable, enable does not skip Ready to switch on
    assert nxt(cia402.SWITCH_ON_DISABLED, 0x000F, 0) == cia402.SWITCH_ON_DISABLED


def test_emcy_decoding() -> None:
    e = parse_emcy(bytes([0x10, 0x23, 0x03, 0, 0, 0, 0, 0]))
    assert (e.code, e.register) == (0x2310, 0x03)
    assert e.describe() == "0x2310 overcurrent error"
    assert e.register_text() == "generic, current"
    assert parse_emcy(bytes(8)).is_reset
    assert describe_error_code(0x8130) == "0x8130 CAN heartbeat error (host heartbeat lost)"
    # codes without an EPOS4 name fall back to their CiA 301 class
    assert describe_error_code(0x4299) == "0x4299 device temperature error"
    assert describe_error_code(0x9001) == "0x9001 external error"
    assert describe_error_register(0x11) == "generic, communication"
    with pytest.raises(EmcyFormatError, match="3 bytes, expected 8"):
        parse_emcy(b"\x10\x23\x03")
