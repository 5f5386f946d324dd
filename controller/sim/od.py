"""The simulated drive's own object dictionary: a small table written for this project.

It holds the objects an EPOS4 offers that the master uses (controller/canopen/od.py),
with CiA 301 types and access rights, and answers reads and writes with the SDO abort
codes a real drive gives. Values are Python ints (strings for VISIBLE_STRING).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from controller.canopen import od
from controller.canopen.od import DataType, Obj

Access = Literal["ro", "rw", "rww", "const"]

SIM_PRODUCT_CODE = 0x0E10_0001  # not a maxon product code: this is the simulator
SIM_REVISION = 0x0001_0000
SIM_DEVICE_NAME = "exoassist simulated EPOS4"
SIM_SUPPORTED_MODES = 0x0000_03A5  # pp, pv, hm, csp, csv, cst (as an EPOS4)


@dataclass(frozen=True)
class FactoryConfiguration:
    """The motor, sensor and gear objects of an EPOS4 commissioned for this project's
    actuation unit, as the simulated drive powers up with them (and as the physics of
    its encoders are). Values from maxon's EPOS4 Module 50/15 DCF (docs/canopen.md,
    "Simulated drive"): an EC 90 flat motor, a MILE 800-pulse encoder and a 13-bit SSI
    encoder; the gear is this unit's 448:3 (the DCF's drive has a 26:1 gearhead)."""

    motor_rated_torque: int = 512_347  # 0x6076, µNm (= 0x3001:05 x 0x3001:01)
    motor_type: int = 11  # 0x6402: trapezoidal PM BL motor (block commutation)
    nominal_current: int = 4_760  # 0x3001:01, mA
    output_current_limit: int = 9_520  # 0x3001:02, mA
    number_of_pole_pairs: int = 12  # 0x3001:03
    thermal_time_constant_winding: int = 460  # 0x3001:04, 0.1 s
    torque_constant: int = 107_636  # 0x3001:05, µNm/A
    # 0x3000:01 sensor 1 digital incremental encoder 1, sensor 2 SSI absolute encoder,
    # sensor 3 digital Hall sensors (the DCF's drive: 0x00100001, no sensor 2)
    sensors_configuration: int = 0x0010_0301
    control_structure: int = 0x0001_1111  # 0x3000:02 (the DCF's)
    commutation_sensors: int = 0x0000_0030  # 0x3000:03 (the DCF's)
    main_sensor_resolution: int = 3_200  # 0x3000:05, increments per turn of sensor 1
    gear_reduction_numerator: int = 448  # 0x3003:01
    gear_reduction_denominator: int = 3  # 0x3003:02
    incremental_encoder_pulses: int = 800  # 0x3010:01 (MILE 800)
    incremental_encoder_type: int = 0x0000  # 0x3010:02 (the DCF's)
    ssi_data_rate: int = 500  # 0x3012:01, kbit/s (the DCF's)
    ssi_number_of_data_bits: int = 0x000C_0D00  # 0x3012:02: 13 single-turn, 12 multi-turn
    ssi_encoding_type: int = 0x0000  # 0x3012:03: binary

    def values(self) -> dict[Obj, int]:
        """The values of controller/canopen/drive_config.py's OBJECTS."""
        return {
            od.MOTOR_RATED_TORQUE: self.motor_rated_torque,
            od.MOTOR_TYPE: self.motor_type,
            od.NOMINAL_CURRENT: self.nominal_current,
            od.OUTPUT_CURRENT_LIMIT: self.output_current_limit,
            od.NUMBER_OF_POLE_PAIRS: self.number_of_pole_pairs,
            od.THERMAL_TIME_CONSTANT_WINDING: self.thermal_time_constant_winding,
            od.TORQUE_CONSTANT: self.torque_constant,
            od.SENSORS_CONFIGURATION: self.sensors_configuration,
            od.CONTROL_STRUCTURE: self.control_structure,
            od.COMMUTATION_SENSORS: self.commutation_sensors,
            od.MAIN_SENSOR_RESOLUTION: self.main_sensor_resolution,
            od.GEAR_REDUCTION_NUMERATOR: self.gear_reduction_numerator,
            od.GEAR_REDUCTION_DENOMINATOR: self.gear_reduction_denominator,
            od.INCREMENTAL_ENCODER_1_PULSES: self.incremental_encoder_pulses,
            od.SSI_NUMBER_OF_DATA_BITS: self.ssi_number_of_data_bits,
        }

    @property
    def gear_ratio(self) -> float:
        return self.gear_reduction_numerator / self.gear_reduction_denominator


FACTORY = FactoryConfiguration()


class SdoAbort(Exception):
    """A request the object dictionary refuses, with its CiA 301 abort code."""

    def __init__(self, code: int) -> None:
        super().__init__(f"SDO abort 0x{code:08X}")
        self.code = code


ABORT_NO_OBJECT = 0x0602_0000
ABORT_NO_SUBINDEX = 0x0609_0011
ABORT_READ_ONLY = 0x0601_0002
ABORT_LENGTH = 0x0607_0010
ABORT_RANGE_HIGH = 0x0609_0031
ABORT_RANGE_LOW = 0x0609_0032
ABORT_CANNOT_MAP = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
ABORT_INCOMPATIBLE = 0x0604_0043
ABORT_DEVICE_STATE = 0x0800_0022
ABORT_COMMAND = 0x0504_0001


@dataclass
class Entry:
    dtype: DataType
    access: Access
    value: int | str
    low: int | None = None
    high: int | None = None
    mappable: bool = False

    @property
    def writable(self) -> bool:
        return self.access in ("rw", "rww")


def _table(node: int, f: FactoryConfiguration) -> dict[tuple[int, int], Entry]:
    U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
    I8, I16, I32 = DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32
    t: dict[tuple[int, int], Entry] = {
        (0x1000, 0): Entry(U32, "ro", 0x0002_0192),  # servo drive, CiA 402
        (0x1001, 0): Entry(U8, "ro", 0),
        (0x1003, 0): Entry(U8, "rw", 0, 0, 0),  # writing 0 clears the history
        (0x1005, 0): Entry(U32, "const", od.SYNC_COB_ID),
        (0x1008, 0): Entry(DataType.VISIBLE_STRING, "ro", SIM_DEVICE_NAME),
        (0x1014, 0): Entry(U32, "ro", od.emcy_cob_id(node)),
        (0x1016, 0): Entry(U8, "ro", 2),
        (0x1016, 1): Entry(U32, "rw", 0),
        (0x1016, 2): Entry(U32, "rw", 0),
        (0x1017, 0): Entry(U16, "rw", 0),
        # communication error behaviour (the host's heartbeat lost, bus-off): 0 to
        # pre-operational (maxon's DCF), 1 no change, 2 to stopped
        (0x1029, 0): Entry(U8, "ro", 1),
        (0x1029, 1): Entry(U8, "rw", 0, 0, 2),
        (0x1018, 0): Entry(U8, "ro", 4),
        (0x1018, 1): Entry(U32, "ro", od.VENDOR_ID_MAXON),  # it stands in for an EPOS4
        (0x1018, 2): Entry(U32, "ro", SIM_PRODUCT_CODE),
        (0x1018, 3): Entry(U32, "ro", SIM_REVISION),
        (0x1018, 4): Entry(U32, "ro", 0x5100_0000 + node),
        (0x603F, 0): Entry(U16, "ro", 0, mappable=True),
        (0x6040, 0): Entry(U16, "rw", 0, mappable=True),
        (0x6041, 0): Entry(U16, "ro", 0x0240, mappable=True),
        # fault reaction (maxon's DCF): 2 a quick stop at 0x6085 rpm/s, 0 motor free
        (0x605E, 0): Entry(I16, "rw", 2, -32768, 32767),
        (0x6060, 0): Entry(I8, "rww", 0, -128, 127, mappable=True),
        (0x6061, 0): Entry(I8, "ro", 0, mappable=True),
        (0x6071, 0): Entry(I16, "rww", 0, -od.TARGET_TORQUE_LIMIT, od.TARGET_TORQUE_LIMIT, True),
        (0x6085, 0): Entry(U32, "rww", 10_000, 1, 0xFFFF_FFFF),  # quick stop deceleration
        (0x6076, 0): Entry(U32, "rw", f.motor_rated_torque),
        (0x6077, 0): Entry(I16, "ro", 0, mappable=True),
        (0x60C2, 0): Entry(U8, "const", 2),
        (0x60C2, 1): Entry(U8, "rww", 0, 0, 100, mappable=True),
        (0x60C2, 2): Entry(I8, "rww", -3, -6, 0, mappable=True),
        (0x60E4, 0): Entry(U8, "const", 3),
        (0x60E4, 1): Entry(I32, "ro", 0, mappable=True),
        (0x60E4, 2): Entry(I32, "ro", 0, mappable=True),
        (0x60E4, 3): Entry(I32, "ro", 0, mappable=True),
        (0x6502, 0): Entry(U32, "ro", SIM_SUPPORTED_MODES, mappable=True),
        (0x6402, 0): Entry(U16, "rw", f.motor_type),
        # motor, sensors and gear: types, access and limits as in the DCF
        (0x3000, 0): Entry(U8, "ro", 5),
        (0x3000, 1): Entry(U32, "rw", f.sensors_configuration),
        (0x3000, 2): Entry(U32, "rw", f.control_structure),
        (0x3000, 3): Entry(U32, "rw", f.commutation_sensors),
        (0x3000, 4): Entry(U32, "rw", 0),
        (0x3000, 5): Entry(U32, "ro", f.main_sensor_resolution),
        (0x3001, 0): Entry(U8, "ro", 5),
        (0x3001, 1): Entry(U32, "rww", f.nominal_current, 0, 15_000),
        (0x3001, 2): Entry(U32, "rww", f.output_current_limit, 0, 30_000),
        (0x3001, 3): Entry(U8, "rw", f.number_of_pole_pairs, 1, 255),
        (0x3001, 4): Entry(U16, "rw", f.thermal_time_constant_winding, 1, 10_000),
        (0x3001, 5): Entry(U32, "rw", f.torque_constant, 0, 10_000_000),
        (0x3003, 0): Entry(U8, "ro", 2),
        (0x3003, 1): Entry(U32, "rw", f.gear_reduction_numerator, 1),
        (0x3003, 2): Entry(U32, "rw", f.gear_reduction_denominator, 1),
        (0x3010, 0): Entry(U8, "ro", 2),
        (0x3010, 1): Entry(U32, "rw", f.incremental_encoder_pulses, 16, 2_500_000),
        (0x3010, 2): Entry(U16, "rw", f.incremental_encoder_type),
        (0x3012, 0): Entry(U8, "ro", 3),
        (0x3012, 1): Entry(U16, "rw", f.ssi_data_rate, 400, 2000),
        (0x3012, 2): Entry(U32, "rw", f.ssi_number_of_data_bits),
        (0x3012, 3): Entry(U16, "rw", f.ssi_encoding_type),
    }
    for i in range(1, 6):
        t[(0x1003, i)] = Entry(U32, "ro", 0)
    # Power-on PDO configuration like an EPOS4 out of the box: RPDO1/TPDO1 valid,
    # controlword / statusword mapped; the master remaps them at bring-up.
    for n in range(1, od.PDO_COUNT + 1):
        rx, tx = od.rpdo_cob_id(n, node), od.tpdo_cob_id(n, node)
        valid = 0 if n == 1 else od.PDO_COB_ID_INVALID
        t[(od.RPDO_COMMUNICATION + n - 1, 0)] = Entry(U8, "ro", 2)
        t[(od.RPDO_COMMUNICATION + n - 1, 1)] = Entry(U32, "rw", valid | rx)
        t[(od.RPDO_COMMUNICATION + n - 1, 2)] = Entry(U8, "rw", 255)
        t[(od.TPDO_COMMUNICATION + n - 1, 0)] = Entry(U8, "ro", 3)
        t[(od.TPDO_COMMUNICATION + n - 1, 1)] = Entry(U32, "rw", valid | tx)
        t[(od.TPDO_COMMUNICATION + n - 1, 2)] = Entry(U8, "rw", 255)
        t[(od.TPDO_COMMUNICATION + n - 1, 3)] = Entry(U16, "rw", 0)
        for base, first in ((od.RPDO_MAPPING, od.CONTROLWORD), (od.TPDO_MAPPING, od.STATUSWORD)):
            t[(base + n - 1, 0)] = Entry(U8, "rw", 1, 0, od.PDO_MAX_ENTRIES)
            for k in range(1, od.PDO_MAX_ENTRIES + 1):
                t[(base + n - 1, k)] = Entry(U32, "rw", first.mapping if k == 1 else 0)
    return t


class SimObjectDictionary:
    """Typed storage with CiA 301 access checks; the drive adds the side effects."""

    def __init__(self, node: int, factory: FactoryConfiguration = FACTORY) -> None:
        self.node = node
        self.entries = _table(node, factory)

    def entry(self, index: int, subindex: int) -> Entry:
        e = self.entries.get((index, subindex))
        if e is None:
            if any(i == index for i, _ in self.entries):
                raise SdoAbort(ABORT_NO_SUBINDEX)
            raise SdoAbort(ABORT_NO_OBJECT)
        return e

    def __getitem__(self, key: tuple[int, int]) -> int:
        value = self.entries[key].value
        assert isinstance(value, int)
        return value

    def __setitem__(self, key: tuple[int, int], value: int) -> None:
        """Internal update by the drive itself (no access check)."""
        self.entries[key].value = value

    def read_bytes(self, index: int, subindex: int) -> bytes:
        e = self.entry(index, subindex)
        if e.dtype == DataType.VISIBLE_STRING:
            return str(e.value).encode("ascii")
        return od.encode(e.dtype, int(e.value))

    def decode_write(self, index: int, subindex: int, data: bytes) -> int:
        """Check access, length and range of an SDO write; the value it would store."""
        e = self.entry(index, subindex)
        if not e.writable:
            raise SdoAbort(ABORT_READ_ONLY)
        if e.dtype == DataType.VISIBLE_STRING or len(data) != od.size_of(e.dtype):
            raise SdoAbort(ABORT_LENGTH)
        value = od.decode(e.dtype, data)
        if e.high is not None and value > e.high:
            raise SdoAbort(ABORT_RANGE_HIGH)
        if e.low is not None and value < e.low:
            raise SdoAbort(ABORT_RANGE_LOW)
        return value

    def mappable_obj(self, mapping: int, receive: bool) -> tuple[int, int, int]:
        """A PDO mapping entry -> (index, subindex, bits); aborts if it cannot be mapped."""
        index, subindex, bits = mapping >> 16, (mapping >> 8) & 0xFF, mapping & 0xFF
        e = self.entries.get((index, subindex))
        if e is None or not e.mappable or e.dtype == DataType.VISIBLE_STRING:
            raise SdoAbort(ABORT_CANNOT_MAP)
        if receive and not e.writable:
            raise SdoAbort(ABORT_CANNOT_MAP)
        if bits != 8 * od.size_of(e.dtype):
            raise SdoAbort(ABORT_LENGTH)
        return index, subindex, bits
