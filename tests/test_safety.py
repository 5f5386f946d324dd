"""Every injected fault ends in zero torque on the bus within one cycle, named, latched.

The loop runs headless against the simulated drives on a private `virtual` channel; a
sniffer bus on the same channel reads the RPDO1 frames (0x200 + node: controlword,
target torque in per mille) the master really sent in each cycle.
"""

from __future__ import annotations

import itertools
import math
import struct
import time
from collections.abc import Callable

import can
import pytest

from controller.canopen import od
from controller.config import Params, apply_patch
from controller.hardware import build_controller
from controller.loop import ControlLoop
from controller.safety import EnableRefused

_channels = itertools.count()
NODES = {1: "hip_right", 2: "hip_left"}
WARMUP = 1500  # cycles of walking before the fault: transparency torque is flowing


class Bench:
    """A loop on the simulator plus a sniffer that sorts RPDO torques by cycle."""

    def __init__(self, patch: dict | None = None) -> None:
        channel = f"test-safety-{next(_channels)}"
        params = apply_patch(Params(), {"hardware": {"can": {"channel": channel}}, **(patch or {})})
        self.loop, self.hw = build_controller(params, scenario="walk", duration=10.0)
        self.sim = self.hw.sim
        self.sniffer = can.Bus(interface="virtual", channel=channel)
        self.loop.bring_up()
        self._drain()
        self.torques: list[dict[str, int]] = []  # per cycle: node name -> per mille sent
        self.tripped_at: int | None = None

    def _drain(self) -> dict[str, int]:
        sent: dict[str, int] = {}
        while (msg := self.sniffer.recv(timeout=0.0)) is not None:
            node = msg.arbitration_id - od.rpdo_cob_id(1, 0)
            if node in NODES and len(msg.data) == 4:
                _cw, permille = struct.unpack(od.RPDO1_FORMAT, msg.data)
                sent[NODES[node]] = permille
        return sent

    def run(
        self, cycles: int, at: dict[int, Callable[[], None]] | None = None, realtime=False
    ) -> None:
        """Run `cycles` cycles; at[k] runs after the k-th of them (0-based)."""
        at = at or {}
        start = len(self.torques)

        def on_cycle(k: int) -> None:
            self.torques.append(self._drain())
            if self.tripped_at is None and self.loop.safety.tripped:
                self.tripped_at = len(self.torques) - 1
            if k in at:
                at[k]()

        self.loop.run_for(cycles * self.loop.dt, realtime=realtime, on_cycle=on_cycle)
        assert len(self.torques) == start + cycles

    def close(self) -> None:
        self.loop.close()
        self.sniffer.shutdown()


@pytest.fixture
def bench():
    benches: list[Bench] = []

    def make(patch: dict | None = None) -> Bench:
        b = Bench(patch)
        benches.append(b)
        return b

    yield make
    for b in benches:
        b.close()


def _assert_zero_after(b: Bench, first: int) -> None:
    for k in range(first, len(b.torques)):
        assert b.torques[k], f"cycle {k}: no RPDO sent"
        assert all(v == 0 for v in b.torques[k].values()), f"cycle {k}: {b.torques[k]}"


def _assert_was_applying_torque(b: Bench) -> None:
    assert any(any(v != 0 for v in c.values()) for c in b.torques[:WARMUP])


def _check_fault(b: Bench, inject_after: int, kind: str, joint: str | None, max_delay: int):
    """Tripped within `max_delay` cycles of the injection, zero torque from the next
    cycle on, the fault named, assistance off."""
    _assert_was_applying_torque(b)
    assert b.tripped_at is not None, "no fault"
    assert inject_after < b.tripped_at <= inject_after + max_delay
    _assert_zero_after(b, b.tripped_at + 1)
    faults = [f for f in b.loop.safety.faults if f.kind == kind]
    assert faults, b.loop.safety.reasons()
    if joint is not None:
        assert any(f.joint == joint and joint in f.reason for f in faults)
    snap = b.loop.snapshot()
    assert snap["mode"] == "fault"
    assert snap["faults"]
    assert not snap["legs"]["right"]["assist"] and not snap["legs"]["left"]["assist"]
    p = b.loop.params()
    assert not p.assistance.right and not p.assistance.left
    assert any(c.source == "safety" and c.key.startswith("assistance.") for c in b.loop.changes())


def _enable_resumes_torque(b: Bench) -> None:
    b.run(200)  # latched: nothing until enable()
    _assert_zero_after(b, b.tripped_at + 1)
    b.loop.enable("test")
    assert b.loop.mode == "running"
    n = len(b.torques)
    b.run(300)
    assert any(v != 0 for c in b.torques[n:] for v in c.values())


def test_dropped_tpdos(bench) -> None:
    b = bench()
    drive = b.sim.drive("hip_left")
    stale = b.loop.params().safety.stale_cycles
    b.run(WARMUP + 50, at={WARMUP - 1: lambda: drive.drop_tpdos(cycles=10)})
    # the joint without fresh feedback gets zero torque in the very next cycle ...
    assert b.torques[WARMUP + 1]["hip_left"] == 0
    # ... and `stale_cycles` missing answers in a row are a fault for everything
    _check_fault(b, WARMUP - 1, "stale", "hip_left", max_delay=stale)
    _enable_resumes_torque(b)


def test_emcy(bench) -> None:
    b = bench()
    drive = b.sim.drive("hip_right")
    b.run(WARMUP + 20, at={WARMUP - 1: lambda: drive.raise_emcy(0x2310)})
    _check_fault(b, WARMUP - 1, "emcy", "hip_right", max_delay=1)
    assert any("0x2310" in r for r in b.loop.safety.reasons())
    assert b.sim.plant("hip_right").torque_actual == 0.0
    _enable_resumes_torque(b)


def test_encoder_glitch(bench) -> None:
    b = bench()
    drive = b.sim.drive("hip_right")
    glitch = 500  # output counts: 22° at the drive's 8192 counts/rev, beyond the 2° bound
    b.run(WARMUP + 20, at={WARMUP - 1: lambda: drive.glitch_encoder(2, glitch, cycles=1)})
    _check_fault(b, WARMUP - 1, "encoder", "hip_right", max_delay=1)
    _enable_resumes_torque(b)


def test_bus_off(bench) -> None:
    b = bench()
    drive = b.sim.drive("hip_left")
    stale = b.loop.params().safety.stale_cycles
    b.run(WARMUP + 50, at={WARMUP - 1: drive.go_bus_off})
    _check_fault(b, WARMUP - 1, "stale", "hip_left", max_delay=stale)
    b.run(100)
    _assert_zero_after(b, b.tripped_at + 1)
    # the drive is still off the bus: enable is refused with the reason, the fault stays
    # latched, and no joint gets torque meanwhile
    n = len(b.torques)
    with pytest.raises(EnableRefused, match="hip_left does not answer"):
        b.loop.enable("test")
    b.run(20)
    assert b.loop.mode == "fault"
    assert any(f.kind == "stale" and f.joint == "hip_left" for f in b.loop.safety.faults)
    assert all(v == 0 for c in b.torques[n:] for v in c.values())


def test_heartbeat_stop(bench) -> None:
    b = bench()
    drive = b.sim.drive("hip_right")
    params = b.loop.params()
    # the master allows 3 heartbeat periods of silence (controller/canopen/network.py)
    timeout_cycles = round(3 * params.hardware.heartbeat_ms / 1000 * params.control.rate_hz)
    b.run(WARMUP + timeout_cycles + 250, at={WARMUP - 1: drive.stop_heartbeat})
    _check_fault(b, WARMUP - 1, "heartbeat", "hip_right", max_delay=timeout_cycles + 200)
    # while the heartbeat is still missing, enable is refused and nothing moves
    with pytest.raises(EnableRefused, match="hip_right: heartbeat still missing"):
        b.loop.enable("test")
    assert b.loop.mode == "fault"
    n = len(b.torques)
    b.run(300)
    assert all(v == 0 for c in b.torques[n:] for v in c.values())
    assert any(c.key == "enable" and c.new == "fault" for c in b.loop.changes())
    drive.resume_heartbeat()
    _enable_resumes_torque(b)


def test_a_heartbeat_lost_after_enable_trips_again_every_cycle(bench) -> None:
    """The lost heartbeat is a condition, not only an event: a supervisor that was
    cleared while it persists (here by hand) trips again in the very next cycle."""
    b = bench()
    drive = b.sim.drive("hip_left")
    params = b.loop.params()
    timeout_cycles = round(3 * params.hardware.heartbeat_ms / 1000 * params.control.rate_hz)
    b.run(WARMUP + timeout_cycles + 250, at={WARMUP - 1: drive.stop_heartbeat})
    assert any(f.kind == "heartbeat" for f in b.loop.safety.faults)
    b.loop.safety.enable()  # what the old enable did: clear without looking
    n = len(b.torques)
    b.run(50)
    assert b.loop.mode == "fault"
    assert all(v == 0 for c in b.torques[n + 1 :] for v in c.values())


def test_nan_in_the_estimator(bench) -> None:
    b = bench()

    def poison() -> None:
        b.loop.law.legs["left"].pool.state.alpha[1] = math.nan

    b.run(WARMUP + 20, at={WARMUP - 1: poison})
    _check_fault(b, WARMUP - 1, "nan", "hip_left", max_delay=1)
    b.loop.reset_oscillators("test")  # a reset clears the poisoned state
    _enable_resumes_torque(b)


def test_overrun_streak(bench) -> None:
    streak = 5
    # a 2 ms threshold and SCHED_FIFO (where permitted) keep a loaded machine from
    # making a streak of its own; the stalls are far beyond it
    b = bench({"safety": {"overrun_streak": streak, "late_threshold_s": 0.002}})
    b.loop.rt_priority = 50
    b.run(WARMUP)  # headless warm-up, then paced cycles with a stalled computation
    first = len(b.torques)

    def stall() -> None:
        time.sleep(0.006)

    b.run(100, at={k: stall for k in range(20, 60)}, realtime=True)
    assert b.tripped_at is not None
    assert b.loop.stats.late_cycles >= streak
    # late from the cycle after the first stall on; the fault needs `streak` in a row
    # (a loaded machine may add a late cycle of its own just before)
    assert first + 21 <= b.tripped_at <= first + 20 + streak + 2
    _assert_zero_after(b, b.tripped_at + 1)
    assert any(f.kind == "overrun" for f in b.loop.safety.faults)
    assert b.loop.mode == "fault"


def test_estop(bench) -> None:
    b = bench()
    b.run(WARMUP + 20, at={WARMUP - 1: lambda: b.loop.estop("test")})
    _assert_was_applying_torque(b)
    # taken at the top of the next cycle: that cycle's RPDOs already carry zero
    assert b.tripped_at == WARMUP
    _assert_zero_after(b, WARMUP)
    assert b.loop.mode == "estop"
    assert b.loop.snapshot()["mode"] == "estop"
    assert [c.key for c in b.loop.changes()][:1] == ["estop"]
    b.run(100)
    _assert_zero_after(b, WARMUP)
    b.loop.enable("test")
    n = len(b.torques)
    b.run(300)
    assert any(v != 0 for c in b.torques[n:] for v in c.values())


def test_torque_never_exceeds_the_limit(bench) -> None:
    # a huge gain asks for far more than the limit; every frame stays within it
    b = bench({"transparency": {"k_t": 200.0}, "control": {"torque_limit": 0.1}})
    b.run(800)
    # per mille of the drive's own 0x6076, as bring-up read it: what the drive applies
    # (per mille x rated) never beyond the limit itself, not merely its rounding
    rated = b.loop.network.drive_config()["hip_right"]["rated_torque_nm"]
    values = [v for c in b.torques for v in c.values()]
    peak = max(abs(v) for v in values) * rated / 1000
    assert peak <= 0.1 and peak > 0.1 - rated / 1000  # it does saturate, within it


def test_supervisor_unit_checks() -> None:
    from controller.config import SafetyParams
    from controller.safety import SafetySupervisor
    from controller.sim.exoskeleton import PlantFeedback

    sup = SafetySupervisor(SafetyParams(), ["a"], {1: "a"})
    good = PlantFeedback(0.1, 0.1, 0.0)
    assert sup.check_inputs(0.0, {"a": good}, [], late=False) == {"a"}
    assert sup.gate(0.0, {"a": 0.2}, {"a"}) == {"a": 0.2}
    bad = PlantFeedback(math.nan, 0.1, 0.0)
    assert sup.check_inputs(0.001, {"a": bad}, [], late=False) == set()
    assert sup.gate(0.001, {"a": 0.2}, set()) == {"a": 0.0}
    assert sup.mode == "fault" and "NaN" in sup.reasons()[0]
    # a persisting fault is listed once
    sup.check_inputs(0.002, {"a": bad}, [], late=False)
    assert len(sup.faults) == 1
    sup.enable()
    assert sup.mode == "running" and sup.faults == []
    assert sup.gate(0.003, {"a": math.inf}, {"a"}) == {"a": 0.0}
    assert sup.faults[0].kind == "nan"


def test_loop_type_is_a_control_interface() -> None:
    # the narrow interface the web side relies on, implemented by the loop
    from controller.interface import ControlInterface

    for name in [m for m in dir(ControlInterface) if not m.startswith("_")]:
        assert callable(getattr(ControlLoop, name)), name


def test_enable_is_refused_while_an_emcy_cause_persists(bench) -> None:
    b = bench()
    drive = b.sim.drive("hip_right")
    b.run(WARMUP + 20, at={WARMUP - 1: lambda: drive.raise_emcy(0x4210, persistent=True)})
    _check_fault(b, WARMUP - 1, "emcy", "hip_right", max_delay=1)
    with pytest.raises(EnableRefused, match="hip_right: fault reset did not clear"):
        b.loop.enable("test")
    n = len(b.torques)
    b.run(100)
    assert b.loop.mode == "fault"
    assert all(v == 0 for c in b.torques[n:] for v in c.values())
    drive.clear_persistent_fault()
    _enable_resumes_torque(b)


def test_enable_is_refused_while_the_encoders_disagree(bench) -> None:
    b = bench()
    drive = b.sim.drive("hip_left")
    glitch = 500  # output counts: 22° at the drive's 8192 counts/rev, beyond the 2° bound
    b.run(WARMUP + 20, at={WARMUP - 1: lambda: drive.glitch_encoder(2, glitch, cycles=10_000)})
    _check_fault(b, WARMUP - 1, "encoder", "hip_left", max_delay=1)
    with pytest.raises(EnableRefused, match="encoder disagreement: hip_left"):
        b.loop.enable("test")
    assert b.loop.mode == "fault"


def test_an_enable_queued_before_an_estop_does_not_undo_it() -> None:
    """An enable waiting in the loop's queue when an e-stop comes is the older request:
    the e-stop is taken at the top of the cycle and the queued enable, run just after
    it, used to clear it (torque flowed again, the audit log read e-stop then enable)."""
    import threading

    loop, _hw = build_controller(Params(), scenario="walk", duration=2.0)
    outcome: list[BaseException | None] = []

    def enable_from_another_thread() -> None:
        try:
            loop.enable("A")
            outcome.append(None)
        except BaseException as exc:  # the test reads it
            outcome.append(exc)

    def on_cycle(k: int) -> None:
        if k != 200:
            return
        worker = threading.Thread(target=enable_from_another_thread)
        worker.start()
        deadline = time.monotonic() + 5.0
        while loop._mailbox._queue.empty() and time.monotonic() < deadline:
            time.sleep(0.0001)  # the enable is queued for the next cycle
        loop.estop("B")  # ... and the e-stop comes after it

    try:
        loop.bring_up()
        loop.estop("start")
        loop.run_for(0.1)
        loop.enable("test")
        assert loop.safety.mode == "running"
        loop.run_for(0.5, on_cycle=on_cycle)
        assert loop.safety.mode == "estop"
        assert len(outcome) == 1 and isinstance(outcome[0], EnableRefused)
        assert "an emergency stop came after it" in str(outcome[0])
        taus = [abs(v) for v in loop._tau_out.values()]
        assert max(taus) == 0.0
        # a later enable is a new request, and it holds
        loop.enable("C")
        assert loop.safety.mode == "running"
    finally:
        loop.close()
