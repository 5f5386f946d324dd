"""Bring-up configuration of one drive over SDO (docs/canopen.md, "Bring-up sequence").

Identity checks, the drive's own motor/sensor/gear configuration (read and checked
against the config, drive_config.py), CST mode, cycle period, the project's PDO mapping
and both heartbeat directions. Run in NMT pre-operational (the EPOS4 refuses PDO changes otherwise).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from functools import partial
from typing import TypeVar

from controller.canopen import cia402, od
from controller.canopen.drive_config import OBJECTS, DriveConfiguration, mismatches
from controller.canopen.errors import DriveError
from controller.canopen.sdo import SdoClient, SdoError
from controller.canopen.units import interpolation_period
from controller.config import JointParams

T = TypeVar("T")

log = logging.getLogger("exoassist.canopen")


def configure_drive(
    sdo: SdoClient,
    joint: JointParams,
    period: float,
    heartbeat_ms: int,
    host_node_id: int,
    host_timeout_ms: int,
    first_answer_s: float = 0.0,
) -> DriveConfiguration:
    """Check and configure one drive; DriveError names the step and the reason.
    `first_answer_s`: how long the first request is repeated while the drive does not
    answer at all (a drive switched on with the host is still booting).

    Returns the drive's own motor, sensor and gear configuration (read, never written)."""
    node, name = joint.node_id, joint.name

    def step(fn: Callable[[], T]) -> T:
        try:
            return fn()
        except SdoError as exc:
            raise DriveError(node, f"{name}: {exc.detail}") from exc

    def first_answer() -> int:
        until = time.monotonic() + first_answer_s
        while True:
            try:
                return sdo.upload_int(od.DEVICE_TYPE)
            except SdoError as exc:
                # no answer (an abort is an answer): asked again, until the deadline
                if exc.abort_code is not None or time.monotonic() >= until:
                    raise

    device_type = step(first_answer)
    if device_type & 0xFFFF != od.DEVICE_PROFILE_402:
        raise DriveError(node, f"{name}: 0x1000 device type 0x{device_type:08X} is not CiA 402")
    vendor = step(lambda: sdo.upload_int(od.VENDOR_ID))
    if vendor != od.VENDOR_ID_MAXON:
        raise DriveError(node, f"{name}: 0x1018:01 vendor 0x{vendor:08X} is not maxon (0xFB)")
    modes = step(lambda: sdo.upload_int(od.SUPPORTED_DRIVE_MODES))
    if not modes & od.SUPPORTED_MODE_CST_BIT:
        raise DriveError(node, f"{name}: 0x6502 = 0x{modes:08X}: no cyclic synchronous torque")
    drive = DriveConfiguration({obj: step(partial(sdo.upload_int, obj)) for obj in OBJECTS})
    if problems := drive.problems():
        raise DriveError(node, f"{name}: {problems[0]} (commission the drive with EPOS Studio)")
    if disagree := mismatches(joint, drive):  # one line: the first; `exoassist drives` lists all
        raise DriveError(node, f"{name}: {disagree[0]}")
    for warning in drive.warnings():  # at every bring-up, not only in `exoassist drives`
        log.warning(
            "%s: %s (the loop's encoder check faults if it streams no position)", name, warning
        )
    try:
        value, index = interpolation_period(period)
    except ValueError as exc:
        raise DriveError(node, f"{name}: 0x60C2: {exc} (control.rate_hz)") from None
    writes: list[tuple[od.Obj, int]] = [
        (od.CONTROLWORD, cia402.CW_DISABLE_VOLTAGE),
        (od.TARGET_TORQUE, 0),
        (od.MODES_OF_OPERATION, od.MODE_CST),
        (od.INTERPOLATION_TIME_PERIOD_VALUE, value),
        (od.INTERPOLATION_TIME_INDEX, index),
        *pdo_mapping_writes(node),
        (od.PRODUCER_HEARTBEAT_TIME, heartbeat_ms),
        # 0x1016 entry: producer node id in bits 16..23, timeout in ms in bits 0..15
        (od.CONSUMER_HEARTBEAT_TIME_1, (host_node_id << 16) | host_timeout_ms),
    ]
    for obj, v in writes:
        step(partial(sdo.download, obj, v))
    mode = step(lambda: sdo.upload_int(od.MODES_OF_OPERATION_DISPLAY))
    if mode != od.MODE_CST:
        raise DriveError(node, f"{name}: 0x6061 mode display is {mode}, expected 10 (CST)")
    return drive


def pdo_mapping_writes(node: int) -> list[tuple[od.Obj, int]]:
    """CiA 301 PDO (re)mapping: invalidate, transmission type, clear, map, count, validate.

    RPDO1 and TPDO1/TPDO2 are the project's layout; every other PDO is invalidated so
    that nothing else loads the bus.
    """
    layouts = {("RPDO", 1): od.RPDO1_MAP, ("TPDO", 1): od.TPDO1_MAP, ("TPDO", 2): od.TPDO2_MAP}
    writes: list[tuple[od.Obj, int]] = []
    for kind, comm, mapping in (
        ("RPDO", od.RPDO_COMMUNICATION, od.RPDO_MAPPING),
        ("TPDO", od.TPDO_COMMUNICATION, od.TPDO_MAPPING),
    ):
        for n in range(1, od.PDO_COUNT + 1):
            cob = od.rpdo_cob_id(n, node) if kind == "RPDO" else od.tpdo_cob_id(n, node)
            cob_obj = od.Obj(comm + n - 1, 1, od.U32, f"{kind}{n} COB-ID")
            writes.append((cob_obj, od.PDO_COB_ID_INVALID | cob))
            entries = layouts.get((kind, n))
            if entries is None:
                continue
            ttype = od.Obj(comm + n - 1, 2, od.U8, f"{kind}{n} transmission type")
            count = od.Obj(mapping + n - 1, 0, od.U8, f"{kind}{n} number of mapped objects")
            writes += [(ttype, od.TRANSMISSION_SYNC_EVERY), (count, 0)]
            for i, obj in enumerate(entries, start=1):
                entry = od.Obj(mapping + n - 1, i, od.U32, f"{kind}{n} mapped object {i}")
                writes.append((entry, obj.mapping))
            writes += [(count, len(entries)), (cob_obj, cob)]
    return writes
