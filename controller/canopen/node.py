"""What the master knows about each drive node, and what it hands the control loop.

`DriveNode` is the master's picture of one CiA 402 node (its PDO COB-IDs, the last
TPDO values, its CiA 402 and NMT states, its heartbeat); `JointFeedback` is one
cycle's feedback of a joint and `DriveEvent` one piece of news (EMCY, heartbeat, state
change, bus trouble). network.py, heartbeat.py and bringup.py share them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from controller.canopen import cia402, od
from controller.canopen.drive_config import DriveConfiguration
from controller.canopen.units import JointScale
from controller.config import JointParams

EventKind = Literal["emcy", "heartbeat_lost", "state", "bus", "nmt", "drive"]


@dataclass(slots=True)
class JointFeedback:
    q: float  # rad at the gear output (absolute encoder)
    q_motor: float  # rad: motor angle / gear ratio (incremental encoder, aligned)
    torque_actual: float  # Nm motor side, joint direction (0x6077)
    statusword: int  # 0x6041
    state: str  # CiA 402 state name (controller.canopen.cia402)
    fresh: bool  # both TPDOs answered this cycle's SYNC


@dataclass(frozen=True, slots=True)
class DriveEvent:
    node: int
    kind: EventKind
    message: str
    code: int | None = None


class DriveNode:
    """What the master knows about one node."""

    def __init__(self, joint: JointParams) -> None:
        self.joint = joint
        self.node = joint.node_id
        self.tpdo1_id = od.tpdo_cob_id(1, self.node)
        self.tpdo2_id = od.tpdo_cob_id(2, self.node)
        self.rpdo1_id = od.rpdo_cob_id(1, self.node)
        self.controlword = cia402.CW_DISABLE_VOLTAGE
        self.motor_offset = 0.0  # rad, set by the alignment at bring-up
        self.aligned = False
        self.counts: tuple[int, int] | None = None  # last TPDO1 (motor, output)
        self.status: tuple[int, int] | None = None  # last TPDO2 (statusword, torque)
        self.got1 = False
        self.got2 = False
        # the master disabled it by its RPDOs after it left Operation enabled unasked
        self.disabled_unasked = False
        # an SDO write of disable voltage went out unconfirmed (network._disable_by_sdo)
        self.sdo_disable_pending = False
        self.seen1 = 0  # TPDO1s since the last SYNC was sent, late ones included
        self.doubled = 0  # SYNCs in a row that got two or more
        self.state = cia402.NOT_READY_TO_SWITCH_ON
        self.last_heartbeat: float | None = None
        self.heartbeat_lost = False
        self.nmt_state: int | None = None
        self.name = joint.name
        # the conversions, from the drive's own configuration once bring-up read it
        self.drive_config: DriveConfiguration | None = None
        self.scale: JointScale | None = None
        # the last statusword and its CiA 402 state (decoded again only when it changes)
        self.decoded_statusword: int | None = None
        self.decoded_state = ""
