"""The safety supervisor: every fault ends in zero torque.

Composed onto the control loop, not woven through it: each cycle the loop hands the
supervisor what came back from the drives (feedback and events) and what the law wants
to command; the supervisor answers with the torques that may go out. Once tripped it
stays tripped (mode `fault` or `estop`, with the reasons) until an explicit enable().

Checks, per cycle:
- stale or missing feedback: a joint without a fresh TPDO gets zero torque at once;
  `stale_cycles` such cycles in a row are a fault
- drive fault: an EMCY, a lost heartbeat, a bus error, the statusword's fault bit
- encoder disagreement: |q - q_M| > encoder_disagreement (the backlash bounds it)
- NaN (or infinity) anywhere: feedback, the law's estimates, the command
- overrun streak: `overrun_streak` late cycles in a row
- e-stop (mode `estop`)
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Protocol

from controller.canopen.cia402 import OPERATION_ENABLED
from controller.config import ConfigError, SafetyParams

STATUSWORD_FAULT = 1 << 3  # CiA 402 statusword bit 3: Fault


class Feedback(Protocol):
    q: float
    q_motor: float
    torque_actual: float
    statusword: int
    fresh: bool


@dataclass(frozen=True)
class Fault:
    t: float
    kind: str  # "stale", "drive", "emcy", "heartbeat", "bus", "encoder", "nan", "overrun", "estop"
    joint: str | None
    reason: str

    def to_dict(self) -> dict[str, Any]:
        return {"t": self.t, "kind": self.kind, "joint": self.joint, "reason": self.reason}


_EVENT_KINDS = {"emcy": "emcy", "heartbeat_lost": "heartbeat", "bus": "bus", "state": "drive",
                "nmt": "drive"}  # fmt: skip


class EnableRefused(RuntimeError):
    """enable() found a fault's cause still present: the faults stay latched."""


class AssistanceRefused(ConfigError):
    """A change that switches assistance on during an e-stop or a fault: refused whole
    (a trip holds assistance off, and the change was accepted, then undone a cycle
    later without a word). A ConfigError: every path that says why a change was not
    applied says this too."""


class SafetySupervisor:
    """Decides, each cycle, whether torque may flow; latches faults until enable()."""

    def __init__(self, params: SafetyParams, joints: list[str], node_names: dict[int, str]):
        self.params = params
        self.joints = list(joints)
        self.node_names = dict(node_names)  # CANopen node id -> joint name
        self._stale = dict.fromkeys(self.joints, 0)
        self._late_streak = 0
        self.faults: list[Fault] = []  # active (latched) faults, oldest first
        self.history: list[Fault] = []  # every fault since start
        self.estopped = False

    # ---- state ----
    @property
    def tripped(self) -> bool:
        return self.estopped or bool(self.faults)

    @property
    def mode(self) -> str:
        """ "estop", "fault" or "running" (the loop adds "stopped")."""
        if self.estopped:
            return "estop"
        return "fault" if self.faults else "running"

    def reasons(self) -> list[str]:
        return [f.reason for f in self.faults]

    def set_params(self, params: SafetyParams) -> None:
        self.params = params

    def trip(self, t: float, kind: str, joint: str | None, reason: str) -> Fault:
        fault = Fault(t, kind, joint, reason)
        # one entry per (kind, joint) while latched: a fault that persists does not
        # flood the list every cycle
        if not any(f.kind == kind and f.joint == joint for f in self.faults):
            self.faults.append(fault)
            self.history.append(fault)
        return fault

    def estop(self, t: float, source: str) -> None:
        if not self.estopped:
            self.estopped = True
            self.history.append(Fault(t, "estop", None, f"emergency stop ({source})"))

    def enable(self) -> None:
        """Clear every latched fault and the e-stop (the caller re-enables the drives)."""
        self.faults.clear()
        self.estopped = False
        self._stale = dict.fromkeys(self.joints, 0)
        self._late_streak = 0

    # ---- the per-cycle checks ----
    def check_inputs(
        self, t: float, feedback: dict[str, Feedback | None], events: list[Any], late: bool
    ) -> set[str]:
        """Check what came back from the drives; returns the joints with usable feedback."""
        p = self.params
        usable: set[str] = set()
        for kind, joint, reason in _event_findings(events, self.node_names):
            self.trip(t, kind, joint, reason)
        for name in self.joints:
            fb = feedback.get(name)
            if fb is None or not fb.fresh:
                self._stale[name] += 1
                if self._stale[name] >= p.stale_cycles:
                    self.trip(
                        t, "stale", name,
                        f"stale feedback: {name} has no fresh TPDO for {self._stale[name]} cycles",
                    )  # fmt: skip
                continue
            self._stale[name] = 0
            # a drive out of operation while already tripped is what the trip did
            finding = _feedback_finding(name, fb, p, require_enabled=not self.tripped)
            if finding is not None:
                self.trip(t, finding[0], name, finding[1])
                continue
            usable.add(name)
        self._late_streak = self._late_streak + 1 if late else 0
        if self._late_streak >= p.overrun_streak:
            self.trip(t, "overrun", None, f"overrun: {self._late_streak} late cycles in a row")
        return usable

    def blockers(self, feedback: dict[str, Feedback | None], events: list[Any]) -> list[str]:
        """Why torque may not flow again right now, from one cycle after a fault reset:
        every cause that is still present (a lost heartbeat, an error the drive reports
        again, a drive that does not answer, encoders that disagree, NaN). Empty: enable
        may clear the latched faults. Nothing is latched or counted here."""
        reasons = [reason for _, _, reason in _event_findings(events, self.node_names)]
        for name in self.joints:
            fb = feedback.get(name)
            if fb is None or not fb.fresh:
                reasons.append(f"stale feedback: {name} does not answer SYNC")
                continue
            finding = _feedback_finding(name, fb, self.params, require_enabled=True)
            if finding is not None:
                reasons.append(finding[1])
        return reasons

    def check_outputs(self, t: float, outputs: dict[str, Any]) -> None:
        """NaN anywhere in what the law computed (a poisoned estimator state shows up in
        qhat, qpred, w or omega before it reaches the torque)."""
        isfinite = math.isfinite
        for name, o in outputs.items():
            if not isfinite(o.qhat + o.qpred + o.p + o.w + o.omega + o.tau_t + o.tau_a + o.tau):
                self.trip(t, "nan", name, f"NaN in the control law's output: {name}")

    def gate(self, t: float, torques: dict[str, float], usable: set[str]) -> dict[str, float]:
        """The torques that may go out: zero for everything once tripped."""
        out = {}
        for name, tau in torques.items():
            if not math.isfinite(tau):
                self.trip(t, "nan", name, f"NaN in the torque command: {name}")
        if self.tripped:
            return dict.fromkeys(torques, 0.0)
        for name, tau in torques.items():
            out[name] = tau if name in usable else 0.0
        return out


def reset_reports(events: list[Any]) -> list[Any]:
    """The reports a fault reset (an Enable's) gathered that still count against it.
    Its own (EMCY 0x0000, state changes) are no fault anyway (`_event_findings`);
    whatever else came in meanwhile (another drive's EMCY) is. A heartbeat lost
    meanwhile counts only if it still is (the network's persistent faults say so): a
    reconfiguration's second of SDO is no lost heartbeat of a drive heard since."""
    return [e for e in events if getattr(e, "kind", "") != "heartbeat_lost"]


def _event_findings(
    events: list[Any], node_names: dict[int, str]
) -> Iterator[tuple[str, str | None, str]]:
    """(kind, joint, reason) for each drive event that is a fault."""
    for ev in events:
        raw = getattr(ev, "kind", "")
        if raw == "state":
            continue  # state changes are reported; the statusword check decides
        kind = _EVENT_KINDS.get(raw, "drive")
        code = getattr(ev, "code", None)
        if kind == "emcy" and code == 0:
            continue  # EMCY 0x0000: "error reset / no error", sent after a fault reset
        joint = node_names.get(getattr(ev, "node", -1))
        code_txt = f" 0x{code:04X}" if isinstance(code, int) else ""
        who = joint or f"node {getattr(ev, 'node', '?')}"
        yield kind, joint, f"{kind}: {who}{code_txt} {getattr(ev, 'message', '')}"


def _feedback_finding(
    name: str, fb: Feedback, p: SafetyParams, require_enabled: bool
) -> tuple[str, str] | None:
    """(kind, reason) if a joint's fresh feedback shows a fault, else None."""
    if not (math.isfinite(fb.q) and math.isfinite(fb.q_motor) and math.isfinite(fb.torque_actual)):
        return "nan", f"NaN in feedback: {name}"
    if fb.statusword & STATUSWORD_FAULT:
        return "drive", f"drive fault: {name} statusword 0x{fb.statusword:04X}"
    state = getattr(fb, "state", OPERATION_ENABLED)
    if require_enabled and state != OPERATION_ENABLED:
        # the drive dropped out of operation by itself (its heartbeat consumer, a quick
        # stop, a power cut): torque is no longer under our control
        return "drive", f"drive left operation: {name} is in {state!r}"
    gap = abs(fb.q - fb.q_motor)
    if gap > p.encoder_disagreement:
        return "encoder", (
            f"encoder disagreement: {name} |q - q_M| = {math.degrees(gap):.2f}° "
            f"> {math.degrees(p.encoder_disagreement):.2f}°"
        )
    return None
