"""The master's heartbeat consumer: each drive's 0x1017 producer, watched in network time.

A drive whose heartbeat is silent for HEARTBEAT_TOLERANCE periods is reported once
(`heartbeat_lost`) and stays lost, a persistent fault, until it beats again; a boot-up
heartbeat from a drive that was running means it rebooted and lost its configuration.
Time is network time: control periods since start on the simulator (so headless runs
are deterministic), the drives' real time on real drives (DriveNetwork's `clock`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from controller.canopen.nmt import NmtState, nmt_state_name
from controller.canopen.node import DriveEvent, DriveNode, EventKind

# The consumers (the drive's 0x1016 for the host, ours for each drive's 0x1017) allow
# this many heartbeat periods of silence: one lost frame is not a fault.
HEARTBEAT_TOLERANCE = 3
# cycle() calls check() only from this long before the earliest timeout on: far more
# than the rounding of `time - last_heartbeat` (1e-13 s after hours of network time),
# so skipping the exact check never hides a timeout it would see.
_HEARTBEAT_MARGIN_S = 1e-6

Event = Callable[[int, EventKind, str], None]


class HeartbeatWatch:
    """Heartbeat consumer for `drives`, reporting through `event(node, kind, message)`."""

    def __init__(self, drives: list[DriveNode], timeout: float, event: Event) -> None:
        self.drives = drives
        self.timeout = timeout  # s of network time
        self._event = event
        self.lost = 0  # drives with heartbeat_lost set
        # cycle() calls check() only once network time passes this (see rewatch)
        self.quiet_until = math.inf

    def on_heartbeat(self, drive: DriveNode, data: bytes | bytearray, now: float) -> None:
        if len(data) != 1:
            self._event(drive.node, "bus", f"{drive.joint.name}: malformed heartbeat ignored")
            return
        state = data[0] & 0x7F
        if state == NmtState.BOOT_UP and drive.nmt_state is not None:
            # A reboot resets the incremental encoder and the whole configuration.
            drive.aligned = False
            self._event(drive.node, "state", f"{drive.joint.name}: drive rebooted (boot-up)")
        if drive.heartbeat_lost:
            self.lost -= 1
            self._event(drive.node, "state", f"{drive.joint.name}: heartbeat back")
        if drive.nmt_state not in (None, state, NmtState.BOOT_UP) and state != NmtState.BOOT_UP:
            self._event(
                drive.node,
                "state",
                f"{drive.joint.name}: NMT {nmt_state_name(drive.nmt_state)} -> "
                f"{nmt_state_name(state)}",
            )
        drive.heartbeat_lost = False
        drive.nmt_state = state
        # A rebooted drive beats again only once configured (its factory 0x1017 is 0):
        # not watched until started() again, so that it reads as rebooted, not as lost.
        rebooted = state == NmtState.BOOT_UP and not drive.aligned
        drive.last_heartbeat = None if rebooted else now
        self.rewatch()

    def started(self, drives: list[DriveNode], now: float) -> None:
        """After NMT start: a drive that never beats is lost too; any state but
        Operational from now on is news."""
        for d in drives:
            if d.heartbeat_lost:  # configured again: its heartbeat starts anew from now
                d.heartbeat_lost = False
                self.lost -= 1
            if d.last_heartbeat is None or d.last_heartbeat < now - self.timeout:
                d.last_heartbeat = now
            d.nmt_state = NmtState.OPERATIONAL
        self.rewatch()

    def check(self, now: float) -> None:
        for d in self.drives:
            if d.last_heartbeat is None or d.heartbeat_lost:
                continue
            if now - d.last_heartbeat > self.timeout:
                d.heartbeat_lost = True
                self.lost += 1
                self._event(
                    d.node,
                    "heartbeat_lost",
                    f"{d.joint.name}: no heartbeat for {now - d.last_heartbeat:.3f} s "
                    f"(timeout {self.timeout:.3f} s)",
                )
        self.rewatch()

    def rewatch(self) -> None:
        """After any change of a drive's last_heartbeat or heartbeat_lost: cycle() calls
        check() only from shortly before the earliest timeout on (the exact check
        decides), not on every cycle."""
        watched = [
            d.last_heartbeat
            for d in self.drives
            if d.last_heartbeat is not None and not d.heartbeat_lost
        ]
        self.quiet_until = (
            min(watched) + self.timeout - _HEARTBEAT_MARGIN_S if watched else math.inf
        )

    def still_missing(self) -> list[DriveEvent]:
        """The drives whose heartbeat is missing now (a persistent fault, not news)."""
        return [
            DriveEvent(d.node, "heartbeat_lost", f"{d.name}: heartbeat still missing")
            for d in self.drives
            if d.heartbeat_lost
        ]
