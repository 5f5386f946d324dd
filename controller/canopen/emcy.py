"""EMCY (CiA 301 emergency) frames: decoding into readable messages.

Frame on 0x080 + node, 8 bytes: error code (u16 LE), error register 0x1001 (u8),
5 manufacturer-specific bytes. Error code 0x0000 means "error reset / no error".
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

# 0x1001 error register bits (CiA 301)
ERROR_REGISTER_BITS = (
    (0x01, "generic"),
    (0x02, "current"),
    (0x04, "voltage"),
    (0x08, "temperature"),
    (0x10, "communication"),
    (0x20, "device profile specific"),
    (0x40, "reserved"),
    (0x80, "manufacturer specific"),
)

# EPOS4 error codes (maxon EPOS4 firmware specification, "Error code definition").
EPOS4_ERROR_CODES: dict[int, str] = {
    0x0000: "no error",
    0x1000: "generic error",
    0x1080: "generic initialization error",
    0x1081: "generic initialization error",
    0x1082: "generic initialization error",
    0x1083: "generic initialization error",
    0x1090: "firmware incompatibility error",
    0x2310: "overcurrent error",
    0x2320: "power stage protection error",
    0x3210: "overvoltage error",
    0x3220: "undervoltage error",
    0x4210: "thermal overload error",
    0x4380: "thermal motor overload error",
    0x5113: "logic supply voltage too low error",
    0x5280: "hardware defect error",
    0x5281: "hardware incompatibility error",
    0x6080: "sign of life error",
    0x6081: "extension 1 watchdog error",
    0x6320: "software parameter error",
    0x7320: "position sensor error",
    0x7380: "position sensor breach error",
    0x7381: "position sensor resolution error",
    0x7382: "position sensor index error",
    0x7388: "hall sensor error",
    0x7389: "hall sensor not found error",
    0x738A: "hall angle detection error",
    0x738C: "SSI sensor error",
    0x738D: "SSI sensor frame error",
    0x7390: "missing main sensor error",
    0x7391: "missing commutation sensor error",
    0x7392: "main sensor direction error",
    0x8110: "CAN overrun error (object lost)",
    0x8111: "CAN overrun error",
    0x8120: "CAN passive mode error",
    0x8130: "CAN heartbeat error (host heartbeat lost)",
    0x8150: "CAN PDO COB-ID collision",
    0x81FD: "CAN bus turned off",
    0x81FE: "CAN Rx queue overflow",
    0x81FF: "CAN Tx queue overflow",
    0x8210: "CAN PDO length error",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0x8A80: "negative limit switch error",
    0x8A81: "positive limit switch error",
    0x8A82: "software position limit error",
    0x8A88: "STO error",
    0xFF01: "system overloaded error",
    0xFF02: "watchdog error",
    0xFF0B: "system peak overloaded error",
    0xFF10: "controller gain error",
}

# CiA 301 error code classes (high byte), for codes the table above does not name.
ERROR_CODE_CLASSES: dict[int, str] = {
    0x10: "generic error",
    0x20: "current error",
    0x21: "current error, device input side",
    0x22: "current error inside the device",
    0x23: "current error, device output side",
    0x30: "voltage error",
    0x31: "mains voltage error",
    0x32: "voltage error inside the device",
    0x33: "output voltage error",
    0x40: "temperature error",
    0x41: "ambient temperature error",
    0x42: "device temperature error",
    0x50: "device hardware error",
    0x60: "device software error",
    0x61: "internal software error",
    0x62: "user software error",
    0x63: "data set error",
    0x70: "additional modules error",
    0x80: "monitoring error",
    0x81: "communication error",
    0x82: "protocol error",
    0x90: "external error",
    0xF0: "additional functions error",
    0xFF: "device specific error",
}


@dataclass(frozen=True)
class Emergency:
    code: int
    register: int
    manufacturer: bytes

    @property
    def is_reset(self) -> bool:
        return self.code == 0x0000

    def describe(self) -> str:
        return describe_error_code(self.code)

    def register_text(self) -> str:
        return describe_error_register(self.register)


class EmcyFormatError(ValueError):
    """An EMCY frame that is not 8 bytes long."""


def parse_emcy(data: bytes | bytearray) -> Emergency:
    if len(data) != 8:
        raise EmcyFormatError(f"EMCY frame has {len(data)} bytes, expected 8")
    code, register = struct.unpack_from("<HB", data)
    return Emergency(code, register, bytes(data[3:8]))


def build_emcy(code: int, register: int, manufacturer: bytes = b"\x00" * 5) -> bytes:
    return struct.pack("<HB", code, register) + manufacturer.ljust(5, b"\x00")[:5]


def describe_error_code(code: int) -> str:
    """'0x8130 CAN heartbeat error (host heartbeat lost)' and the like."""
    name = EPOS4_ERROR_CODES.get(code)
    if name is None:
        name = ERROR_CODE_CLASSES.get(code >> 8) or ERROR_CODE_CLASSES.get(
            (code >> 12) << 4, "unknown error code"
        )
    return f"0x{code:04X} {name}"


def describe_error_register(register: int) -> str:
    names = [name for bit, name in ERROR_REGISTER_BITS if register & bit]
    return ", ".join(names) if names else "no error"


def error_register_for(code: int) -> int:
    """The 0x1001 bits a drive sets for an error code (generic bit + the code's class)."""
    if code == 0:
        return 0
    by_class = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}
    return 0x01 | by_class.get(code >> 12, 0x80 if code >> 8 == 0xFF else 0)
