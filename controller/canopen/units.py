"""Unit conversions between the drive's integers and SI (rad, Nm motor side).

Signs and offsets come from controller.config.JointParams:
    q        = output_sign * wrap(2π counts_2 / output_counts_per_rev - output_offset)
    q_motor  = motor_sign * 2π counts_1 / (motor_counts_per_rev * gear_ratio) - motor_offset
    0x6071   = motor_sign * tau / rated_torque * 1000   (per mille, rounded, clipped)
motor_offset aligns the incremental encoder (zero at power-up) with the absolute one at
bring-up (network.py); it is not a config value.
"""

from __future__ import annotations

import math

from controller.canopen.od import TARGET_TORQUE_LIMIT
from controller.config import JointParams

TWO_PI = 2.0 * math.pi


def wrap_angle(x: float) -> float:
    """Into [-π, π)."""
    return (x + math.pi) % TWO_PI - math.pi


def torque_to_permille(tau: float, joint: JointParams, limit: float) -> int:
    """Nm (joint direction, motor side) -> 0x6071 per mille; saturated to ±limit first.

    Anything that is not a finite number becomes zero torque.
    """
    if not isinstance(tau, int | float) or not math.isfinite(tau):
        return 0
    tau = limit if tau > limit else -limit if tau < -limit else tau
    value = round(joint.motor_sign * tau / joint.rated_torque * 1000.0)
    # clipped to ±TARGET_TORQUE_LIMIT (conditionals: this runs per drive per cycle)
    if value > TARGET_TORQUE_LIMIT:
        return TARGET_TORQUE_LIMIT
    return -TARGET_TORQUE_LIMIT if value < -TARGET_TORQUE_LIMIT else value


def permille_to_torque(value: int, joint: JointParams) -> float:
    """0x6071 / 0x6077 per mille -> Nm in the joint direction."""
    return joint.motor_sign * value * joint.rated_torque / 1000.0


def motor_counts_to_rad(counts: int, joint: JointParams, offset: float = 0.0) -> float:
    """0x60E4:01 (incremental, quad counts at the motor) -> q_M, rad at the gear output."""
    scale = TWO_PI / (joint.motor_counts_per_rev * joint.gear_ratio)
    return joint.motor_sign * counts * scale - offset


def rad_to_motor_counts(motor_angle: float, joint: JointParams) -> int:
    """Motor shaft angle (rad, before the gear, joint direction) -> 0x60E4:01 counts."""
    return round(joint.motor_sign * motor_angle / TWO_PI * joint.motor_counts_per_rev)


def output_counts_to_rad(counts: int, joint: JointParams) -> float:
    """0x60E4:02 (absolute, single turn at the output) -> q, rad in [-π, π)."""
    raw = TWO_PI * counts / joint.output_counts_per_rev
    return joint.output_sign * wrap_angle(raw - joint.output_offset)


def rad_to_output_counts(q: float, joint: JointParams) -> int:
    """Joint angle q (rad) -> the absolute encoder's counts in [0, output_counts_per_rev)."""
    raw = joint.output_sign * q + joint.output_offset
    n = joint.output_counts_per_rev
    return round(raw / TWO_PI * n) % n


def interpolation_period(period_s: float) -> tuple[int, int]:
    """Control period -> (0x60C2:01 value, 0x60C2:02 index): value * 10^index s.

    Whole milliseconds use index -3 (the EPOS4 default), otherwise 100 µs units (-4).
    """
    for index in (-3, -4):
        value = period_s / 10.0**index
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 100:
            return round(value), index
    raise ValueError(f"control period {period_s * 1e6:.1f} µs is not a multiple of 100 µs")
