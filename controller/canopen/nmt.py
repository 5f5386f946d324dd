"""CiA 301 NMT commands and heartbeat states."""

from __future__ import annotations

from enum import IntEnum


class NmtCommand(IntEnum):
    """Byte 0 of an NMT frame (COB-ID 0x000); byte 1 is the node id (0 = all)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """Byte 0 of a heartbeat frame (COB-ID 0x700 + node)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


def nmt_state_name(value: int) -> str:
    try:
        return NmtState(value).name.replace("_", "-").lower()
    except ValueError:
        return f"unknown NMT state 0x{value:02X}"


def nmt_command_name(command: NmtCommand) -> str:
    """'enter pre-operational', 'reset node', ... as CiA 301 names them."""
    return command.name.lower().replace("_", " ").replace("pre operational", "pre-operational")
