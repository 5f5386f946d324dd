"""A look at every drive on the bus without changing anything (`exoassist drives`).

It listens for heartbeats, boot-ups and EMCYs, then reads each node over SDO: identity
(0x1000, 0x1018, 0x1008, and 0x1009 / 0x100A / 0x2003 where the drive has them), CiA
402 state (0x6041, 0x6061), errors (0x1001, 0x603F, the 0x1003 history with EPOS4
texts), heartbeat settings (0x1017, 0x1016:01) and the motor, sensor and gear
configuration of drive_config.py. Nothing is written: no NMT command, no SDO download,
no SYNC. `check()` compares what it found with the config (and a vendor DCF).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import can

from controller.canopen import cia402, od
from controller.canopen.drive_config import (
    OBJECTS,
    DriveConfiguration,
    mismatches,
    torque_limit_problem,
)
from controller.canopen.emcy import EmcyFormatError, describe_error_code, describe_error_register
from controller.canopen.emcy import parse_emcy as parse_emcy_frame
from controller.canopen.nmt import NmtState, nmt_state_name
from controller.canopen.od import DataType, Obj
from controller.canopen.sdo import SdoClient, SdoError
from controller.config import JointParams

# Present on some CiA 301 devices, not on every EPOS4 firmware (not in maxon's DCF for
# 0x0170): read where the drive has them, an abort means "absent".
OPTIONAL_IDENTITY = (
    Obj(0x1009, 0, DataType.VISIBLE_STRING, "Manufacturer hardware version"),
    Obj(0x100A, 0, DataType.VISIBLE_STRING, "Manufacturer software version"),
    Obj(0x2003, 1, DataType.UNSIGNED16, "Software version"),
    Obj(0x2003, 2, DataType.UNSIGNED16, "Hardware version"),
)
_ABSENT = {0x0602_0000, 0x0609_0011}  # object / sub-index does not exist
_NUMBER_OF_ERRORS = Obj(od.PREDEFINED_ERROR_FIELD, 0, DataType.UNSIGNED8, "Number of errors")


@dataclass
class NodeReport:
    node: int
    joint: str | None  # the config's joint on this node id, if any
    answers: bool = False  # to SDO
    heard: list[str] = field(default_factory=list)  # heartbeats / EMCYs seen while listening
    nmt_state: str | None = None  # from its heartbeat
    identity: dict[str, Any] = field(default_factory=dict)
    state: str | None = None  # CiA 402, from 0x6041
    statusword: int | None = None
    mode_display: int | None = None
    error_register: int | None = None
    error_code: int | None = None
    error_history: list[int] = field(default_factory=list)
    heartbeat: dict[str, int] = field(default_factory=dict)
    config: DriveConfiguration | None = None
    unreadable: list[str] = field(default_factory=list)  # SDO failures, one line each
    problems: list[str] = field(default_factory=list)  # filled by check()
    warnings: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {
            "node": self.node,
            "joint": self.joint,
            "answers": self.answers,
            "heard": self.heard,
            "nmt_state": self.nmt_state,
            "identity": self.identity,
            "state": self.state,
            "statusword": None if self.statusword is None else f"0x{self.statusword:04X}",
            "mode_display": self.mode_display,
            "error_register": self.error_register,
            "error_register_text": None
            if self.error_register is None
            else describe_error_register(self.error_register),
            "error_code": None if self.error_code is None else describe_error_code(self.error_code),
            "error_history": [describe_error_code(c) for c in self.error_history],
            "heartbeat": self.heartbeat,
            "configuration": None if self.config is None else self.config.as_dict(),
            "unreadable": self.unreadable,
            "problems": self.problems,
            "warnings": self.warnings,
        }


def listen(bus: can.BusABC, seconds: float, service: Callable[[], None] | None) -> dict[int, list]:
    """Heartbeats, boot-ups and EMCYs per node for `seconds` (what the bus says unasked)."""
    heard: dict[int, list] = {}
    deadline = time.monotonic() + seconds
    while True:
        if service is not None:
            service()
        remaining = deadline - time.monotonic()
        msg = bus.recv(timeout=0.0 if service is not None else max(remaining, 0.0))
        if msg is None:
            if remaining <= 0:
                return heard
            if service is not None:
                time.sleep(min(0.01, remaining))
            continue
        cob, data = msg.arbitration_id, bytes(msg.data)
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            continue
        if 0x701 <= cob <= 0x77F and len(data) == 1:
            heard.setdefault(cob - 0x700, []).append(("heartbeat", data[0] & 0x7F))
        elif 0x081 <= cob <= 0x0FF and len(data) == 8:
            heard.setdefault(cob - 0x080, []).append(("emcy", data))


def read_node(sdo: SdoClient, report: NodeReport) -> None:
    """Everything this module reads from one node over SDO (uploads only)."""

    def read(obj: Obj, optional: bool = False) -> int | str | None:
        try:
            value = sdo.upload(obj)
        except SdoError as exc:
            if not (optional and exc.abort_code in _ABSENT):
                report.unreadable.append(exc.detail)
            return None
        report.answers = True
        return value

    device_type = read(od.DEVICE_TYPE)
    if device_type is None and not report.answers:
        return  # nobody there: one line is enough
    ident = report.identity
    ident["device_type"] = device_type
    for obj, key in ((od.VENDOR_ID, "vendor_id"), (od.PRODUCT_CODE, "product_code"),
                     (od.REVISION_NUMBER, "revision_number"), (od.SERIAL_NUMBER, "serial_number"),
                     (od.MANUFACTURER_DEVICE_NAME, "device_name"),
                     (od.SUPPORTED_DRIVE_MODES, "supported_drive_modes")):  # fmt: skip
        ident[key] = read(obj)
    for obj in OPTIONAL_IDENTITY:
        value = read(obj, optional=True)
        if value is not None:
            ident[obj.name.lower().replace(" ", "_")] = value
    sw = read(od.STATUSWORD)
    if isinstance(sw, int):
        report.statusword, report.state = sw, cia402.state_from_statusword(sw)
    mode = read(od.MODES_OF_OPERATION_DISPLAY)
    report.mode_display = mode if isinstance(mode, int) else None
    reg, code = read(od.ERROR_REGISTER), read(od.ERROR_CODE)
    report.error_register = reg if isinstance(reg, int) else None
    report.error_code = code if isinstance(code, int) else None
    count = read(_NUMBER_OF_ERRORS)
    for i in range(1, min(int(count or 0), 5) + 1):
        entry = read(Obj(od.PREDEFINED_ERROR_FIELD, i, DataType.UNSIGNED32, f"Error history {i}"))
        if isinstance(entry, int):
            report.error_history.append(entry & 0xFFFF)  # low word: the error code
    for obj, key in ((od.PRODUCER_HEARTBEAT_TIME, "producer_ms"),
                     (od.CONSUMER_HEARTBEAT_TIME_1, "consumer_1")):  # fmt: skip
        value = read(obj)
        if isinstance(value, int):
            report.heartbeat[key] = value
    values = {obj: read(obj) for obj in OBJECTS}
    if all(isinstance(v, int) for v in values.values()):
        report.config = DriveConfiguration({k: int(v) for k, v in values.items() if v is not None})


def scan(
    bus: can.BusABC,
    joints: list[JointParams],
    *,
    nodes: Iterable[int] = (),
    listen_s: float = 0.3,
    sdo_timeout_s: float = 0.2,
    service: Callable[[], None] | None = None,
) -> list[NodeReport]:
    """Reports for the config's present joints, the nodes heard and `nodes`, by node id."""
    heard = listen(bus, listen_s, service)
    by_node = {j.node_id: j for j in joints if j.present}
    wanted = sorted(set(by_node) | set(heard) | set(nodes))
    reports = []
    for node in wanted:
        joint = by_node.get(node)
        r = NodeReport(node, joint.name if joint else None)
        for kind, value in heard.get(node, []):
            if kind == "heartbeat":
                r.nmt_state = nmt_state_name(value)
                if value == NmtState.BOOT_UP:
                    r.heard.append("boot-up")
            else:
                try:
                    e = parse_emcy_frame(value)
                except EmcyFormatError:
                    continue
                r.heard.append(f"EMCY {e.describe()} (error register: {e.register_text()})")
        read_node(SdoClient(bus, node, sdo_timeout_s, service), r)
        if joint is not None or r.answers or node in heard:  # a probed empty id: nothing
            reports.append(r)
    return reports


def check(
    reports: list[NodeReport],
    joints: list[JointParams],
    dcf: Any | None = None,
    torque_limit: float | None = None,
) -> list[NodeReport]:
    """Fill each report's problems (a mismatch or an error: non-zero exit) and warnings.

    `torque_limit`: control.torque_limit, which every joint's drive must deliver (bring-up
    refuses it otherwise).

    `dcf`: a canopen.ObjectDictionary (canopen.import_od of the vendor's DCF); the drive's
    motor, sensor and gear objects must hold the DCF's values."""
    by_node = {j.node_id: j for j in joints if j.present}
    for r in reports:
        joint = by_node.get(r.node)
        if not r.answers:
            r.problems.append(
                "no SDO answer" + (f" ({r.unreadable[0]})" if r.unreadable else "")
                if joint
                else "heard on the bus but answers no SDO"
            )
            continue
        r.problems += [f"cannot read {line}" for line in r.unreadable]
        ident = r.identity
        if isinstance(ident.get("device_type"), int) and ident["device_type"] & 0xFFFF != 402:
            r.problems.append(f"0x1000 device type 0x{ident['device_type']:08X} is not CiA 402")
        if ident.get("vendor_id") not in (None, od.VENDOR_ID_MAXON):
            r.problems.append(f"0x1018:01 vendor 0x{ident['vendor_id']:08X} is not maxon")
        modes = ident.get("supported_drive_modes")
        if isinstance(modes, int) and not modes & od.SUPPORTED_MODE_CST_BIT:
            r.problems.append(f"0x6502 0x{modes:08X}: no cyclic synchronous torque")
        if r.state in (cia402.FAULT, cia402.FAULT_REACTION_ACTIVE):
            code = describe_error_code(r.error_code or 0)
            r.problems.append(f"in {r.state}: 0x603F {code}")
        if r.error_register:
            r.problems.append(
                f"0x1001 error register 0x{r.error_register:02X} "
                f"({describe_error_register(r.error_register)})"
            )
        if r.error_history:
            r.warnings.append(
                "0x1003 error history: "
                + ", ".join(describe_error_code(c) for c in r.error_history)
            )
        if joint is None:
            r.warnings.append("no joint of the config on this node")
        if r.config is not None:
            r.problems += r.config.problems()
            if joint is not None:
                r.problems += mismatches(joint, r.config)
                if torque_limit is not None and (
                    line := torque_limit_problem(torque_limit, joint.name, r.config)
                ):
                    r.problems.append(line)
            r.warnings += r.config.warnings()
            if dcf is not None:
                r.problems += dcf_mismatches(r.config, dcf)
    return reports


def dcf_mismatches(drive: DriveConfiguration, dcf: Any) -> list[str]:
    """The motor, sensor and gear objects whose value differs from the DCF's
    ParameterValue (canopen keeps it as ODVariable.value); objects it lacks are skipped."""
    out = []
    for obj, value in drive.values.items():
        try:
            entry = dcf[obj.index]
            record = hasattr(entry, "subindices")
            var = entry[obj.subindex] if record else entry
        except KeyError:
            continue
        expected = var.value if var.value is not None else var.default
        if expected is not None and int(expected) != value:
            out.append(f"{obj}: {value} (0x{value:X}) on the drive, {expected} "
                       f"(0x{int(expected):X}) in the DCF")  # fmt: skip
    return out
