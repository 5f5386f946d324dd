"""Unit conversions between the drive's integers and SI (rad, Nm motor side).

Resolutions, gear ratio and rated torque are the drive's own (drive_config.py, read at
bring-up), signs and offsets the joint's (controller.config.JointParams), JointScale below:
    q        = output_sign * wrap(2π counts_2 / output_counts_per_rev - output_offset)
    q_motor  = motor_sign * 2π counts_1 / (motor_counts_per_rev * gear_ratio) - motor_offset
    0x6071   = motor_sign * tau / rated_torque * 1000   (per mille, rounded, clipped)
motor_offset aligns the incremental encoder (zero at power-up) with the absolute one at
bring-up (network.py); it is not a config value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

from controller.canopen.od import TARGET_TORQUE_LIMIT
from controller.config import JointParams

if TYPE_CHECKING:
    from controller.canopen.drive_config import DriveConfiguration

TWO_PI = 2.0 * math.pi
_PI = math.pi
_NUMBER = (int, float)  # isinstance(x, int | float) builds the union object on every call
_isfinite = math.isfinite
_WHOLE = 1e-9  # per mille: a float error below a whole one is that one


def wrap_angle(x: float) -> float:
    """Into [-π, π)."""
    return (x + math.pi) % TWO_PI - math.pi


@dataclass(frozen=True, slots=True)
class JointScale:
    """One joint's conversions between the drive's integers and SI, computed once.

    The master (network.py) reads feedback and writes torque with it, and the simulated
    drive (controller/sim/drive.py) uses the inverse conversions, so both sides of the bus share
    each formula. Build it with `JointScale.of(joint, drive)` from what the drive reports.
    """

    motor_sign: int
    output_sign: int
    output_offset: float  # rad
    output_counts_per_rev: int
    motor_counts_per_rev: int
    rated_torque: float  # Nm, 0x6076: the unit of 0x6071 / 0x6077 (per mille)
    motor_rad_per_count: float  # at the gear output

    @classmethod
    def of(cls, joint: JointParams, drive: DriveConfiguration) -> JointScale:
        """The joint's mounting (signs, offset) with the drive's motor, sensors and gear
        (bring-up has checked that any value the config gives agrees with them)."""
        return cls(
            motor_sign=joint.motor_sign,
            output_sign=joint.output_sign,
            output_offset=joint.output_offset,
            output_counts_per_rev=drive.output_counts_per_rev,
            motor_counts_per_rev=drive.motor_counts_per_rev,
            rated_torque=drive.rated_torque,
            motor_rad_per_count=TWO_PI / (drive.motor_counts_per_rev * drive.gear_ratio),
        )

    # ---- master side: counts -> SI, SI -> target torque

    def q(self, counts: int) -> float:
        """0x60E4:02 (absolute, single turn at the output) -> q, rad in [-π, π)."""
        raw = TWO_PI * counts / self.output_counts_per_rev
        return self.output_sign * ((raw - self.output_offset + _PI) % TWO_PI - _PI)

    def q_motor(self, counts: int, offset: float = 0.0) -> float:
        """0x60E4:01 (incremental, quad counts at the motor) -> q_M, rad at the output."""
        return self.motor_sign * counts * self.motor_rad_per_count - offset

    def permille(self, tau: float) -> int:
        """Nm (joint direction, motor side) -> 0x6071 per mille, rounded toward zero and
        clipped to the object's range. Anything that is not a finite number becomes zero torque.
        No torque limit here: the loop saturates once, before the bus."""
        if tau.__class__ is not float:  # the usual case is one identity test
            if isinstance(tau, bool) or not isinstance(tau, _NUMBER):
                return 0  # a flag, a string, None: a bug upstream, never a torque
            try:
                tau = float(tau)
            except OverflowError:
                return 0
        if not _isfinite(tau):
            return 0
        # Toward zero, not to the nearest: what the drive applies is never more than
        # the command, so never beyond the loop's saturation (0.275 Nm rounded to the
        # nearest 537 per mille of 0.512 Nm was 0.27513 Nm at the motor). A float error
        # just below a whole per mille (0.3 Nm of 0.5 as 599.99...) is that per mille.
        x = self.motor_sign * tau / self.rated_torque * 1000.0
        value = int(x + _WHOLE) if x >= 0.0 else int(x - _WHOLE)
        if value > TARGET_TORQUE_LIMIT:
            return TARGET_TORQUE_LIMIT
        return -TARGET_TORQUE_LIMIT if value < -TARGET_TORQUE_LIMIT else value

    def torque(self, permille: int) -> float:
        """0x6071 / 0x6077 per mille -> Nm in the joint direction."""
        return self.motor_sign * permille * self.rated_torque / 1000.0

    # ---- drive side (the simulator): SI -> counts

    def motor_counts(self, motor_angle: float) -> int:
        """Motor shaft angle (rad, before the gear, joint direction) -> 0x60E4:01."""
        return round(self.motor_sign * motor_angle / TWO_PI * self.motor_counts_per_rev)

    def output_counts(self, q: float) -> int:
        """Joint angle q (rad) -> the absolute encoder's counts in [0, counts per rev)."""
        n = self.output_counts_per_rev
        return round((self.output_sign * q + self.output_offset) / TWO_PI * n) % n


def interpolation_period(period_s: float) -> tuple[int, int]:
    """Control period -> (0x60C2:01 value, 0x60C2:02 index): value * 10^index s.

    Whole milliseconds use index -3 (the EPOS4 default), otherwise 100 µs units (-4).
    """
    for index in (-3, -4):
        value = period_s / 10.0**index
        if abs(value - round(value)) < 1e-6 and 1 <= round(value) <= 100:
            return round(value), index
    raise ValueError(f"control period {period_s * 1e6:.1f} µs is not a multiple of 100 µs")
