"""The drive's own motor, sensor and gear configuration, read over SDO at bring-up.

An EPOS4 is commissioned once (EPOS Studio) with its motor, sensors and gear; the master
takes them from the drive rather than from values copied by hand into the config:

    0x6076            motor rated torque      the unit of 0x6071 / 0x6077 (per mille)
    0x6402            motor type
    0x3001:01..05     motor data              nominal current, current limit, pole pairs,
                                              thermal time constant, torque constant
    0x3000:01..03, 05 axis configuration      which sensor is where
    0x3003:01 / 02    gear reduction          gear ratio = numerator / denominator
    0x3010:01         incremental encoder 1   pulses per turn (4 quadrature counts each)
    0x3012:02         SSI absolute encoder    single-turn bits: 2^n counts per turn

A JointParams value left at None takes the drive's; one that is given must agree with
it (`mismatches`), or bring-up stops with one line naming the object, both values and
the config key. Nothing here is written to the drive.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from controller.canopen import od
from controller.canopen.od import Obj
from controller.config import JointParams

# In the order bring-up reads them (docs/canopen.md, "Bring-up sequence").
OBJECTS: tuple[Obj, ...] = (
    od.MOTOR_RATED_TORQUE,
    od.MOTOR_TYPE,
    od.NOMINAL_CURRENT,
    od.OUTPUT_CURRENT_LIMIT,
    od.NUMBER_OF_POLE_PAIRS,
    od.THERMAL_TIME_CONSTANT_WINDING,
    od.TORQUE_CONSTANT,
    od.SENSORS_CONFIGURATION,
    od.CONTROL_STRUCTURE,
    od.COMMUTATION_SENSORS,
    od.MAIN_SENSOR_RESOLUTION,
    od.GEAR_REDUCTION_NUMERATOR,
    od.GEAR_REDUCTION_DENOMINATOR,
    od.INCREMENTAL_ENCODER_1_PULSES,
    od.SSI_NUMBER_OF_DATA_BITS,
)

# 0x6402 (CiA 402 motor type), the values an EPOS4 accepts
MOTOR_TYPES = {
    1: "phase modulated DC motor",
    10: "sinusoidal PM BL motor",
    11: "trapezoidal PM BL motor",
}
# 0x3000:01, one byte per sensor: sensor 1 in bits 0..7, sensor 2 in 8..15, sensor 3 in
# 16..23 (maxon's default 0x00100001: incremental encoder 1 and Hall sensors). Checked
# against maxon's EPOS4 DCF (tests/test_od_dcf.py): its factory 0x00100001 reads as
# encoder 1 + Hall, which the rest of that DCF confirms (0x3000:05 = 4 x 0x3010:01, a
# Hall-commutated motor); the codes of sensor 2 (2: analog incremental, 3: SSI) follow
# the EPOS4 firmware specification and are not in the DCF, which has no sensor 2. Only
# the layout warnings use them: the scaling comes from 0x3010 and 0x3012 themselves.
SENSOR_TYPES = {
    1: {0x00: "none", 0x01: "digital incremental encoder 1"},
    2: {
        0x00: "none",
        0x01: "digital incremental encoder 2",
        0x02: "analog incremental encoder",
        0x03: "SSI absolute encoder",
    },
    3: {0x00: "none", 0x10: "digital Hall sensor"},
}
SENSOR_1_INCREMENTAL = 0x01  # the motor encoder this project reads as 0x60E4:01
SENSOR_2_SSI = 0x03  # the absolute encoder at the gear output, read as 0x60E4:02

# Relative mismatch between 0x6076 on the drive and JointParams.rated_torque refused at
# bring-up: the per-mille conversion of every torque depends on it.
RATED_TORQUE_TOLERANCE = 0.01
GEAR_RATIO_TOLERANCE = 1e-6  # relative: 448/3 written as 149.3333 in a TOML file agrees


@dataclass(frozen=True)
class DriveConfiguration:
    """The raw values of OBJECTS as one drive reported them, and what they mean."""

    values: Mapping[Obj, int]

    @property
    def rated_torque(self) -> float:
        """Nm: 0x6076 (µNm on EPOS4)."""
        return self.values[od.MOTOR_RATED_TORQUE] * od.RATED_TORQUE_UNIT

    @property
    def torque_ceiling(self) -> float:
        """Nm motor side: the most this drive delivers. The EPOS4 limits the motor's
        current to 0x3001:02 (times the torque constant 0x3001:05), and 0x6071 reaches
        at most TARGET_TORQUE_LIMIT per mille of 0x6076."""
        v = self.values
        current = v[od.OUTPUT_CURRENT_LIMIT] * od.CURRENT_UNIT
        by_current = current * v[od.TORQUE_CONSTANT] * od.TORQUE_CONSTANT_UNIT
        return min(by_current, od.TARGET_TORQUE_LIMIT / 1000.0 * self.rated_torque)

    @property
    def gear_ratio(self) -> float:
        den = self.values[od.GEAR_REDUCTION_DENOMINATOR]
        return self.values[od.GEAR_REDUCTION_NUMERATOR] / den if den else 0.0

    @property
    def motor_counts_per_rev(self) -> int:
        """Quadrature counts per motor turn: 4 x 0x3010:01 pulses."""
        return 4 * self.values[od.INCREMENTAL_ENCODER_1_PULSES]

    @property
    def single_turn_bits(self) -> int:
        return (self.values[od.SSI_NUMBER_OF_DATA_BITS] >> 8) & 0xFF

    @property
    def multi_turn_bits(self) -> int:
        return (self.values[od.SSI_NUMBER_OF_DATA_BITS] >> 16) & 0xFF

    @property
    def output_counts_per_rev(self) -> int:
        """Counts per output turn of the SSI encoder: 2^single-turn bits."""
        return 1 << self.single_turn_bits

    def sensor(self, n: int) -> str:
        code = (self.values[od.SENSORS_CONFIGURATION] >> (8 * (n - 1))) & 0xFF
        return SENSOR_TYPES[n].get(code, f"unknown (0x{code:02X})")

    def problems(self) -> list[str]:
        """Values the master cannot work with, whatever the config says."""
        out = []
        if self.values[od.MOTOR_RATED_TORQUE] == 0:
            out.append(f"{od.MOTOR_RATED_TORQUE} is 0: the drive has no motor data")
        if self.gear_ratio <= 0:
            out.append(
                f"0x3003 gear reduction {self.values[od.GEAR_REDUCTION_NUMERATOR]}/"
                f"{self.values[od.GEAR_REDUCTION_DENOMINATOR]} is not a gear ratio"
            )
        if self.values[od.INCREMENTAL_ENCODER_1_PULSES] == 0:
            out.append(f"{od.INCREMENTAL_ENCODER_1_PULSES} is 0: no motor encoder resolution")
        if not 1 <= self.single_turn_bits <= 30:
            out.append(
                f"{od.SSI_NUMBER_OF_DATA_BITS} 0x{self.values[od.SSI_NUMBER_OF_DATA_BITS]:08X}: "
                f"{self.single_turn_bits} single-turn bits"
            )
        return out

    def warnings(self) -> list[str]:
        """Sensor layout other than this project's (sensor 1 the motor's incremental
        encoder, sensor 2 the SSI encoder at the output): reported, not refused, since
        the drive may still stream both positions; the encoder check of the loop decides."""
        raw = self.values[od.SENSORS_CONFIGURATION]
        out = []
        if raw & 0xFF != SENSOR_1_INCREMENTAL:
            out.append(
                f"{od.SENSORS_CONFIGURATION} 0x{raw:08X}: sensor 1 is {self.sensor(1)}, "
                "expected the motor's digital incremental encoder"
            )
        if (raw >> 8) & 0xFF != SENSOR_2_SSI:
            out.append(
                f"{od.SENSORS_CONFIGURATION} 0x{raw:08X}: sensor 2 is {self.sensor(2)}, "
                "expected the SSI absolute encoder at the gear output"
            )
        return out

    def as_dict(self) -> dict[str, Any]:
        """Plain JSON-able values: what /api/state, the recording sidecar and
        `exoassist drives` report."""
        v = self.values
        motor_type = v[od.MOTOR_TYPE]
        return {
            "rated_torque_nm": self.rated_torque,
            "torque_ceiling_nm": self.torque_ceiling,
            "motor_type": {"code": motor_type, "name": MOTOR_TYPES.get(motor_type, "unknown")},
            "motor_data": {
                "nominal_current_a": v[od.NOMINAL_CURRENT] * od.CURRENT_UNIT,
                "output_current_limit_a": v[od.OUTPUT_CURRENT_LIMIT] * od.CURRENT_UNIT,
                "pole_pairs": v[od.NUMBER_OF_POLE_PAIRS],
                "thermal_time_constant_winding_s": v[od.THERMAL_TIME_CONSTANT_WINDING]
                * od.THERMAL_TIME_CONSTANT_UNIT,
                "torque_constant_nm_per_a": v[od.TORQUE_CONSTANT] * od.TORQUE_CONSTANT_UNIT,
            },
            "axis": {
                "sensors_configuration": f"0x{v[od.SENSORS_CONFIGURATION]:08X}",
                "sensor_1": self.sensor(1),
                "sensor_2": self.sensor(2),
                "sensor_3": self.sensor(3),
                "control_structure": f"0x{v[od.CONTROL_STRUCTURE]:08X}",
                "commutation_sensors": f"0x{v[od.COMMUTATION_SENSORS]:08X}",
                "main_sensor_resolution": v[od.MAIN_SENSOR_RESOLUTION],
            },
            "gear": {
                "numerator": v[od.GEAR_REDUCTION_NUMERATOR],
                "denominator": v[od.GEAR_REDUCTION_DENOMINATOR],
                "ratio": self.gear_ratio,
            },
            "motor_encoder": {
                "pulses": v[od.INCREMENTAL_ENCODER_1_PULSES],
                "counts_per_rev": self.motor_counts_per_rev,
            },
            "output_encoder": {
                "ssi_data_bits": f"0x{v[od.SSI_NUMBER_OF_DATA_BITS]:08X}",
                "single_turn_bits": self.single_turn_bits,
                "multi_turn_bits": self.multi_turn_bits,
                "counts_per_rev": self.output_counts_per_rev,
            },
            "objects": {f"0x{o.index:04X}:{o.subindex:02X}": v[o] for o in OBJECTS},
            "warnings": self.warnings(),
        }


def torque_limit_problem(torque_limit: float, name: str, drive: DriveConfiguration) -> str | None:
    """Why control.torque_limit cannot hold on this drive (None: it can). The law
    saturates once, at torque_limit; a drive that clips below it would be a second,
    silent limit (the recorded tau is no longer what the motor gave)."""
    ceiling = drive.torque_ceiling
    if torque_limit <= ceiling:
        return None
    v = drive.values
    return (
        f"control.torque_limit {torque_limit:.4f} Nm is above what {name}'s drive delivers, "
        f"{ceiling:.4f} Nm ({od.OUTPUT_CURRENT_LIMIT} {v[od.OUTPUT_CURRENT_LIMIT]} mA x "
        f"{od.TORQUE_CONSTANT} {v[od.TORQUE_CONSTANT]} µNm/A, or {od.TARGET_TORQUE_LIMIT} "
        f"per mille of {od.MOTOR_RATED_TORQUE}): lower control.torque_limit"
    )


def mismatches(joint: JointParams, drive: DriveConfiguration) -> list[str]:
    """One line per config value that disagrees with the drive: the object, both
    values and the config key (None in the config: the drive's value, no check)."""
    key = f"hardware.joints.{joint.name}"
    remedy = "set it to the drive's value or remove it"
    v = drive.values
    # (config key, the drive's value, relative tolerance (0: exact), what the drive
    # says, how the config's value reads)
    checks: tuple[tuple[str, float, float, str, str], ...] = (
        ("rated_torque", drive.rated_torque, RATED_TORQUE_TOLERANCE,
         f"{od.MOTOR_RATED_TORQUE} is {drive.rated_torque:.4f} Nm", "{:.4f} Nm"),
        ("gear_ratio", drive.gear_ratio, GEAR_RATIO_TOLERANCE,
         f"0x3003 gear reduction is {v[od.GEAR_REDUCTION_NUMERATOR]}/"
         f"{v[od.GEAR_REDUCTION_DENOMINATOR]} = {drive.gear_ratio:.4f}", "{:.4f}"),
        ("motor_counts_per_rev", drive.motor_counts_per_rev, 0.0,
         f"{od.INCREMENTAL_ENCODER_1_PULSES} is {v[od.INCREMENTAL_ENCODER_1_PULSES]} pulses"
         f" = {drive.motor_counts_per_rev} counts per turn", "{}"),
        ("output_counts_per_rev", drive.output_counts_per_rev, 0.0,
         f"{od.SSI_NUMBER_OF_DATA_BITS} has {drive.single_turn_bits} single-turn bits = "
         f"{drive.output_counts_per_rev} counts per turn", "{}"),
    )  # fmt: skip
    out = []
    for name, on_drive, tolerance, says, reads in checks:
        mine = getattr(joint, name)
        if mine is None or abs(on_drive - mine) <= tolerance * max(abs(mine), abs(on_drive)):
            continue
        out.append(
            f"{says} on the drive, {reads.format(mine)} in the config ({key}.{name}: {remedy})"
        )
    return out
