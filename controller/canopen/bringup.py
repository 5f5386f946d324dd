"""Bring-up of the network: SDO configuration, NMT start, encoder alignment, CiA 402.

`configuration.py` configures one drive over SDO; this module does it for the network
and then works the drives through zero-torque cycles: NMT start, the first sample of
both encoders (q_M := q), fault reset where needed and the CiA 402 walk to Operation
enabled. DriveNetwork's bring_up(), enable() and fault_reset() call these under its
lock (docs/canopen.md, "Bring-up sequence").
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from controller.canopen import cia402, od
from controller.canopen.configuration import configure_drive
from controller.canopen.drive_config import DriveConfiguration
from controller.canopen.errors import DriveError
from controller.canopen.nmt import NmtCommand, NmtState, nmt_state_name
from controller.canopen.node import DriveNode, JointFeedback
from controller.canopen.sdo import SdoError
from controller.canopen.units import JointScale

if TYPE_CHECKING:
    from controller.canopen.network import DriveNetwork

STATE_TIMEOUT_S = 0.5  # per CiA 402 transition
# Real drives switched on with the host may still boot when the master first asks (an
# SDO sent before the boot-up is lost): their first answer is waited for this long
BOOT_WAIT_S = 5.0
FAULT_STATES = (cia402.FAULT, cia402.FAULT_REACTION_ACTIVE)
# The longest fault reaction waited for before the fault reset: the EPOS4's is a quick
# stop (0x605E = 2 in maxon's DCF) at 0x6085 = 10000 rpm/s, 0.43 s from the 4280 rpm of a
# hip swung at 3 rad/s through the 448/3 gear. A reset only acts on a drive in Fault.
FAULT_REACTION_TIMEOUT_S = 2.0
# NMT states from which a drive that kept its configuration is started again: an EPOS4
# leaves Operational on a communication error (0x1029:01 = 0 in maxon's DCF: to
# pre-operational, on its heartbeat watch of the host timing out, or after bus-off)
NOT_STARTED = (NmtState.PRE_OPERATIONAL, NmtState.STOPPED)


def bring_up(net: DriveNetwork) -> None:
    """Configure and start every drive, then fault reset or enable; on DriveError the
    drives are left disabled."""
    net.disable_requested = False
    try:
        for d in net.drives:
            d.aligned = False
        configure_and_start(net, net.drives)
        faulted = [d for d in net.drives if d.state in FAULT_STATES]
        for d in faulted:
            net.report(d.node, "state", f"{d.joint.name}: in {d.state} at bring-up; fault reset")
        if faulted:
            fault_reset(net)
        else:
            enable(net)
    except DriveError:
        net.disable_all()
        raise


def configure_and_start(net: DriveNetwork, drives: list[DriveNode]) -> None:
    """SDO configuration in pre-operational, NMT start, encoder alignment."""
    for d in drives:
        net.nmt(NmtCommand.ENTER_PRE_OPERATIONAL, d.node)
        adopt(
            d,
            configure_drive(
                net.sdo(d.node),
                d.joint,
                net.period,
                round(net.heartbeat_period * 1000),
                net.host_node_id,
                round(net.heartbeat_timeout * 1000),
                # the synchronous simulator answers at once, or never
                BOOT_WAIT_S if net.after_sync is None else 0.0,
            ),
        )
    start(net, drives)


def start(net: DriveNetwork, drives: list[DriveNode]) -> None:
    """NMT start (zero torque: each drive's controlword disables the voltage), encoder
    alignment, the heartbeat watch from now on."""
    for d in drives:
        d.controlword = cia402.CW_DISABLE_VOLTAGE
        d.aligned = False  # its first TPDOs after the start align it (replay.py's too)
        net.nmt(NmtCommand.START, d.node)
    align_encoders(net, drives)
    net.heartbeats.started(drives, net.time)


def adopt(d: DriveNode, config: DriveConfiguration) -> None:
    """Every conversion from here on is in the drive's own units (also replay.py's,
    with the configuration a trace's SDO answers give)."""
    d.drive_config = config
    d.scale = JointScale.of(d.joint, config)


def align(d: DriveNode) -> bool:
    """q_M := q at the drive's first cycle with both TPDOs after NMT start (also
    replay.py's); True once aligned."""
    scale = d.scale
    if not d.aligned and d.got1 and d.got2 and d.counts is not None and scale:
        motor, output = d.counts
        d.motor_offset = scale.q_motor(motor) - scale.q(output)
        d.aligned = True
    return d.aligned


def align_encoders(net: DriveNetwork, drives: list[DriveNode]) -> None:
    """Zero-torque cycles until each drive answered; then q_M := q (within the play).

    The incremental encoder counts from wherever the motor stood at power-up, so the
    first simultaneous sample of both encoders sets the motor offset.
    """
    for _ in range(poll_cycles(net)):
        zero_cycle(net)
        if all([align(d) for d in drives]):  # a list: every drive aligns in this cycle
            return
    d = next(d for d in drives if not d.aligned)
    raise DriveError(d.node, f"{d.joint.name}: no TPDOs after NMT start")


def zero_cycle(net: DriveNetwork) -> dict[str, JointFeedback | None]:
    fb = net.cycle({})
    if net.after_sync is None:
        time.sleep(net.period)  # real drives: keep SYNC near its period
    return fb


def poll_cycles(net: DriveNetwork) -> int:
    """Cycles to wait for a drive's answer: up to STATE_TIMEOUT_S on real drives;
    the synchronous simulator shows a transition at the next SYNC."""
    if net.after_sync is not None:
        return 10
    return max(10, round(STATE_TIMEOUT_S / net.period))


def walk(net: DriveNetwork, drives: list[DriveNode], target: str) -> None:
    """Controlword commands in zero-torque cycles until every drive is in `target`."""
    limit = poll_cycles(net)
    silent = dict.fromkeys((d.node for d in drives), 0)
    drives = list(drives)
    for _ in range(4 * limit):
        if net.disable_requested:
            raise DriveError(drives[0].node if drives else 0, "disabled while enabling")
        fb = zero_cycle(net)
        done = True
        for d in list(drives):
            f = fb[d.joint.name]
            silent[d.node] = 0 if f is not None else silent[d.node] + 1
            if silent[d.node] > limit:
                # Nothing to enable: the loop's stale-feedback check owns this case.
                net.report(d.node, "bus", f"{d.joint.name}: no TPDOs; not enabled")
                drives.remove(d)
                continue
            if f is None:
                done = False  # a silent drive is never where we want it
                continue
            state = f.state
            if state == target:
                continue
            done = False
            if state in FAULT_STATES:
                raise DriveError(d.node, f"{d.joint.name}: in {state}; call fault_reset()")
            d.controlword = cia402.COMMAND_TOWARDS_ENABLED.get(state, cia402.CW_SHUTDOWN)
        if done:
            return
    d = next(d for d in drives if d.state != target)
    raise DriveError(d.node, f"{d.joint.name}: stuck in {d.state}, wanted {target}")


def enable(net: DriveNetwork) -> None:
    """Walk every drive to Operation enabled (zero torque meanwhile)."""
    net.enabled = False
    net.disable_requested = False
    confirmed = False
    for d in net.drives:
        if d.sdo_disable_pending:
            # the disable sent unconfirmed (a drive that left Operation enabled or NMT
            # Operational unasked) is done once this one's answer is back (SDO requests
            # are served in order): it cannot land after the walk and undo it
            try:
                net.sdo(d.node).download(od.CONTROLWORD, cia402.CW_DISABLE_VOLTAGE)
            except SdoError as exc:
                raise DriveError(d.node, f"{d.joint.name}: {exc}") from None
            d.sdo_disable_pending = False
            confirmed = True
    if net.disable_requested:  # a disable_all() while those answers were awaited
        raise DriveError(net.drives[0].node if net.drives else 0, "disabled while enabling")
    if confirmed:
        # what the drives said before those answers is stale (milliseconds without a
        # cycle): the walk starts from what they say now
        zero_cycle(net)
    for d in net.drives:
        d.disabled_unasked = False
        if d.state not in FAULT_STATES:
            d.controlword = cia402.COMMAND_TOWARDS_ENABLED.get(d.state, cia402.CW_SHUTDOWN)
    walk(net, net.drives, cia402.OPERATION_ENABLED)
    net.enabled = True


def fault_reset(net: DriveNetwork) -> None:
    """Fault reset (rising edge of 0x6040 bit 7) on every drive in Fault, then
    Operation enabled for all; a drive that rebooted is configured again first."""
    net.enabled = False
    net.disable_requested = False
    rebooted = [d for d in net.drives if not d.aligned]
    if rebooted:
        # a drive that rebooted lost its configuration and its encoder zero
        configure_and_start(net, rebooted)
    faulted = [d for d in net.drives if d.state in FAULT_STATES]
    for d in faulted:
        d.controlword = cia402.CW_DISABLE_VOLTAGE  # bit 7 low: the edge follows
    zero_cycle(net)
    # A drive that does not answer SYNC may have left Operational (an EPOS4 does on a
    # communication error): its next heartbeat says so, within a heartbeat period.
    # Started again, it kept its configuration; its TPDOs, and so its state, come back.
    since = net.time
    for _ in range(round(1.5 * net.heartbeat_period / net.period)):
        if not any(_silent(d, since) for d in net.drives):
            break
        zero_cycle(net)
    stopped = [d for d in net.drives if d.aligned and d.nmt_state in NOT_STARTED]
    if stopped:
        for d in stopped:
            state = nmt_state_name(d.nmt_state or 0)
            net.report(d.node, "state", f"{d.joint.name}: NMT {state}; started again")
        start(net, stopped)  # zero-torque cycles with bit 7 low
        faulted = [d for d in net.drives if d.state in FAULT_STATES]
    # the edge acts only in Fault: a drive still reacting (a quick stop) would lose it
    for _ in range(round(FAULT_REACTION_TIMEOUT_S / net.period)):
        if not any(d.state == cia402.FAULT_REACTION_ACTIVE for d in faulted):
            break
        zero_cycle(net)
    for d in faulted:
        d.controlword = cia402.CW_FAULT_RESET
    pending = list(faulted)
    for _ in range(poll_cycles(net)):
        if not pending:
            break
        fb = zero_cycle(net)
        for d in list(pending):
            f = fb[d.joint.name]
            if f is not None and f.state not in FAULT_STATES:
                d.controlword = cia402.CW_SHUTDOWN
                pending.remove(d)
    for d in pending:
        if d.got1 or d.got2:  # it answers, and still in Fault
            raise DriveError(d.node, f"{d.joint.name}: fault reset did not clear the fault")
        net.report(d.node, "bus", f"{d.joint.name}: no TPDOs; fault not reset")
    enable(net)


def _silent(d: DriveNode, since: float) -> bool:
    """No TPDOs in the last cycle and no heartbeat since `since`, though not lost yet."""
    beat = d.last_heartbeat
    return (
        d.aligned and not (d.got1 or d.got2 or d.heartbeat_lost) and (beat is None or beat <= since)
    )
