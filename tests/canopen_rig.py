"""Shared pieces of the CANopen tests: a rigid plant and a frame sniffer reader."""

from __future__ import annotations

import can

from controller.config import GEAR_RATIO


class RigidLink:
    """The simplest honest plant: motor and link rigidly geared, no play, no gravity."""

    def __init__(self, q0: float = 0.0, inertia: float = 0.05) -> None:
        self.output_angle = q0
        self.motor_angle = q0 * GEAR_RATIO
        self.velocity = 0.0
        self.inertia = inertia  # kg m^2 at the output
        self.torque_actual = 0.0

    def step(self, torque_motor_nm: float, dt: float) -> None:
        self.torque_actual = torque_motor_nm
        self.velocity += torque_motor_nm * GEAR_RATIO / self.inertia * dt
        self.output_angle += self.velocity * dt
        self.motor_angle = self.output_angle * GEAR_RATIO


def frames(sniffer: can.BusABC) -> list[tuple[int, bytes]]:
    """Every frame waiting on the sniffer bus, as (COB-ID, payload)."""
    out = []
    while (msg := sniffer.recv(timeout=0.0)) is not None:
        out.append((msg.arbitration_id, bytes(msg.data)))
    return out
