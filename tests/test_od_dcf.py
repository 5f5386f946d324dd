"""controller/canopen/od.py against maxon's own object dictionary (the EPOS4 DCF).

The DCF is a vendor file kept beside the repository, not in it (../shared/reference/);
canopen.import_od reads it. Where it is absent these tests skip and say so.
"""

from __future__ import annotations

import json
from pathlib import Path

import canopen
import pytest

from controller.canopen import drive_config, od

DCF = Path(__file__).resolve().parent.parent.parent / "shared" / "reference"
DCF_FILE = DCF / "epos4_50_15_node2.dcf"
pytestmark = pytest.mark.skipif(
    not DCF_FILE.exists(), reason=f"maxon's EPOS4 DCF is not at {DCF_FILE} on this machine"
)

OBJECTS = [v for v in vars(od).values() if isinstance(v, od.Obj)]
# what the master does with each object it names: the drive must allow it
READ_ONLY_USE = {
    od.DEVICE_TYPE, od.ERROR_REGISTER, od.COB_ID_SYNC, od.MANUFACTURER_DEVICE_NAME,
    od.COB_ID_EMCY, od.VENDOR_ID, od.PRODUCT_CODE, od.REVISION_NUMBER, od.SERIAL_NUMBER,
    od.ERROR_CODE, od.STATUSWORD, od.MODES_OF_OPERATION_DISPLAY, od.TORQUE_ACTUAL_VALUE,
    od.POSITION_SENSOR_1, od.POSITION_SENSOR_2, od.SUPPORTED_DRIVE_MODES,
    od.MOTOR_RATED_TORQUE,
}  # fmt: skip
READ_ONLY_USE |= set(drive_config.OBJECTS)  # the drive's own configuration: read, never written


@pytest.fixture(scope="module")
def dictionary() -> canopen.ObjectDictionary:
    return canopen.import_od(str(DCF_FILE), 2)


def _var(dictionary: canopen.ObjectDictionary, obj: od.Obj) -> canopen.objectdictionary.ODVariable:
    entry = dictionary[obj.index]
    if isinstance(entry, canopen.objectdictionary.ODVariable):
        assert obj.subindex == 0, f"{obj}: the DCF has no sub-indices here"
        return entry
    return entry[obj.subindex]


def test_every_object_the_master_names_exists_with_its_type(dictionary) -> None:
    assert len(OBJECTS) > 20
    for obj in OBJECTS:
        assert obj.index in dictionary, f"{obj} is not in maxon's DCF"
        var = _var(dictionary, obj)
        assert var.data_type == int(obj.dtype), f"{obj}: DCF type 0x{var.data_type:02X}"


def test_what_the_master_writes_is_writable_and_what_it_reads_readable(dictionary) -> None:
    for obj in OBJECTS:
        access = _var(dictionary, obj).access_type
        assert "r" in access or access == "const", f"{obj}: {access}"
        if obj not in READ_ONLY_USE:
            assert "w" in access, f"{obj} is written at bring-up or cyclically, DCF: {access}"


def test_the_pdo_layout_is_mappable_and_the_torque_range_is_the_drives(dictionary) -> None:
    for obj in (*od.RPDO1_MAP, *od.TPDO1_MAP, *od.TPDO2_MAP):
        assert _var(dictionary, obj).pdo_mappable, f"{obj} is not PDO-mappable on EPOS4"
    target = _var(dictionary, od.TARGET_TORQUE)
    assert (target.min, target.max) == (-od.TARGET_TORQUE_LIMIT, od.TARGET_TORQUE_LIMIT)
    for base in (od.RPDO_COMMUNICATION, od.RPDO_MAPPING, od.TPDO_COMMUNICATION, od.TPDO_MAPPING):
        for n in range(od.PDO_COUNT):
            assert base + n in dictionary, f"0x{base + n:04X}"
        assert base + od.PDO_COUNT not in dictionary  # EPOS4 has exactly four of each
    assert len(dictionary[od.RPDO_MAPPING]) - 1 == od.PDO_MAX_ENTRIES


def test_the_simulated_drive_carries_the_dcf_values_it_claims(dictionary) -> None:
    """controller/sim/od.py FACTORY: maxon's values from this DCF, except the gear (this
    unit's 448:3; the DCF's drive has a 26:1 gearhead) and sensor 2 (an SSI encoder at
    the output, configured in 0x3000:01; the DCF's drive has none)."""
    from controller.sim.od import FACTORY

    differ = {od.GEAR_REDUCTION_NUMERATOR, od.GEAR_REDUCTION_DENOMINATOR,
              od.SENSORS_CONFIGURATION}  # fmt: skip
    for obj, value in FACTORY.values().items():
        dcf_value = _var(dictionary, obj).value
        if obj in differ:
            assert value != dcf_value, obj
        else:
            assert value == dcf_value, f"{obj}: {value} here, {dcf_value} in the DCF"


def test_the_simulated_drive_reacts_to_faults_as_the_dcf_says(dictionary) -> None:
    """How the drive reacts, as maxon configures it: to a communication error by going
    pre-operational (0x1029:01 = 0), to a fault with a quick stop (0x605E = 2) at the
    quick stop deceleration (0x6085, rpm/s). The simulator's drive does the same."""
    from controller.sim.od import FACTORY, SimObjectDictionary

    sim = SimObjectDictionary(2, FACTORY)
    for index, sub in ((0x1029, 1), (0x605E, 0), (0x6085, 0)):
        obj = od.Obj(index, sub, od.U32, f"0x{index:04X}:{sub:02X}")
        assert sim[(index, sub)] == _var(dictionary, obj).value, obj


def test_exoassist_drives_checks_the_drives_against_the_dcf(capsys) -> None:
    from app.cli import main

    rc = main(["drives", "--listen", "0", "--dcf", str(DCF_FILE), "--json"])
    nodes = json.loads(capsys.readouterr().out)["nodes"]
    assert rc == 1  # the simulated unit's gear and sensor 2 are not the DCF drive's
    problems = nodes[0]["problems"]
    assert "0x3003:01 Gear reduction numerator: 448 (0x1C0) on the drive, 26 (0x1A) in the DCF" in (
        problems
    )
    assert not any("0x6076" in p or "0x3012" in p or "0x3010" in p for p in problems)


def test_the_axis_configuration_layout_reads_maxons_factory_value(dictionary) -> None:
    """drive_config's 0x3000:01 layout (one byte per sensor) on the DCF's factory value
    0x00100001, against what the rest of the DCF says about that drive: its main sensor
    (0x3000:05, 3200 increments) is the 800-pulse incremental encoder 1 (0x3010:01) in
    quadrature, and it commutates on Hall sensors (a trapezoidal BLDC, 0x6402 = 11)."""
    factory = _var(dictionary, od.SENSORS_CONFIGURATION).default
    assert factory == _var(dictionary, od.SENSORS_CONFIGURATION).value == 0x0010_0001
    values = {obj: _var(dictionary, obj).value for obj in drive_config.OBJECTS}
    config = drive_config.DriveConfiguration(values)
    assert config.sensor(1) == "digital incremental encoder 1"
    assert config.sensor(2) == "none"
    assert config.sensor(3) == "digital Hall sensor"
    assert values[od.MAIN_SENSOR_RESOLUTION] == config.motor_counts_per_rev == 4 * 800
    assert values[od.MOTOR_TYPE] == 11
    # what the master warns about for this project's layout: no SSI encoder as sensor 2
    assert config.warnings() == [
        "0x3000:01 Sensors configuration 0x00100001: sensor 2 is none, "
        "expected the SSI absolute encoder at the gear output"
    ]
