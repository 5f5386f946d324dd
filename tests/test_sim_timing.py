"""The simulated EPOS4's timing: encoders sampled at the SYNC, the torque of the RPDO
before a SYNC applied from that SYNC on, so one period from measurement to actuation;
late SYNCs and the wall clock reach the plant."""

from __future__ import annotations

import uuid

import pytest

from controller.config import Params, apply_patch
from controller.hardware import build_controller
from controller.sim import timing
from controller.sim.channel import SimulatedBus
from controller.sim.timing import SyncClock


class RecordingLink:
    """A rigid link that records (start time, torque, dt) of every step it is given."""

    def __init__(self) -> None:
        self.output_angle = 0.0
        self.motor_angle = 0.0
        self.torque_actual = 0.0
        self.velocity = 0.0
        self.t = 0.0
        self.steps: list[tuple[float, float, float]] = []

    def step(self, torque_motor_nm: float, dt: float) -> None:
        self.steps.append((self.t, torque_motor_nm, dt))
        self.torque_actual = torque_motor_nm
        # a torque moves the link at once (the first substep): its effect is visible in
        # the angle sampled at the end of the step
        self.velocity += torque_motor_nm * dt
        self.output_angle += self.velocity * dt
        self.t += dt


def _rig(patch: dict | None = None) -> tuple[SimulatedBus, object, dict[str, RecordingLink]]:
    params = apply_patch(Params(), patch or {})
    plants = {"hip_right": RecordingLink(), "hip_left": RecordingLink()}
    sim = SimulatedBus(params, channel=f"test-{uuid.uuid4()}", plants=plants)
    return sim, sim.master_network(), plants


def test_a_torque_step_reaches_the_plant_one_period_after_its_sync() -> None:
    sim, net, plants = _rig()
    try:
        net.bring_up()
        for _ in range(3):
            net.cycle({"hip_right": 0.0})
        link = plants["hip_right"]
        fb = net.cycle({"hip_right": 0.1})  # the RPDO, then SYNC k
        t_k = link.t  # the plant has run up to SYNC k
        # nothing of 0.1 has acted yet: the feedback is the state sampled at SYNC k
        assert all(tau == 0.0 for _, tau, _ in link.steps)
        assert fb["hip_right"].torque_actual == 0.0
        assert fb["hip_right"].q == pytest.approx(link.output_angle, abs=1e-3)
        n = len(link.steps)
        net.cycle({"hip_right": 0.1})  # SYNC k + 1: the period (k, k+1] has run
        assert len(link.steps) == n + 1
        start, tau, dt = link.steps[-1]
        # the new torque acted from SYNC k on, for one period
        assert tau == pytest.approx(0.1, abs=1e-3)
        assert start == pytest.approx(t_k)
        assert dt == pytest.approx(1.0 / Params().control.rate_hz)
        # the one before it, the last period before SYNC k, still ran on zero torque
        assert link.steps[-2][1] == 0.0
    finally:
        net.close()
        sim.close()


def test_the_ideal_timing_acts_at_once_and_reports_the_state_after_the_step() -> None:
    sim, net, plants = _rig({"sim": {"drive_timing": "ideal"}})
    try:
        net.bring_up()
        net.cycle({"hip_right": 0.0})
        link = plants["hip_right"]
        fb = net.cycle({"hip_right": 0.1})
        assert link.steps[-1][1] == pytest.approx(0.1, abs=1e-3)
        assert fb["hip_right"].torque_actual == pytest.approx(0.1, abs=1e-3)
    finally:
        net.close()
        sim.close()


def test_through_the_loop_the_command_of_cycle_c_acts_from_the_sync_of_cycle_c_plus_1() -> None:
    # the real loop on the simulated drives (virtual bus), transparent walking: the plant
    # step run during cycle c covers (t_{c-1}, t_c] and carries the command computed in
    # cycle c-2 from the feedback sampled at SYNC c-2 (t_{c-2}): one period from
    # measurement to actuation, beyond the zero-order hold
    params = apply_patch(Params(), {"assistance": {"right": False, "left": False}})
    loop, hw = build_controller(params, scenario="walk", duration=3.0)
    plant = hw.sim.plant("hip_right")
    seen: list[tuple[int, float]] = []
    step = plant.step

    def recording_step(torque: float, dt: float) -> None:
        seen.append((loop.cycles, torque))
        step(torque, dt)

    plant.step = recording_step  # type: ignore[method-assign]
    taus: dict[int, float] = {}
    try:
        loop.run_for(1.0, on_cycle=lambda k: taus.__setitem__(k, loop._tau_out["hip_right"]))
    finally:
        loop.close()
    during = {c: tau for c, tau in seen if c < loop.cycles}
    checked = [c for c in during if c >= 2]
    assert len(checked) > 900
    assert any(abs(taus[c - 2]) > 0.01 for c in checked)
    for c in checked:
        assert during[c] == pytest.approx(taus[c - 2], abs=2e-3)  # per-mille resolution


def test_late_syncs_hold_the_torque_longer_and_are_reproducible() -> None:
    sim = apply_patch(Params(), {"sim": {"late_fraction": 0.02, "seed": 7}}).sim
    a, b = SyncClock(sim), SyncClock(sim)
    period = 0.001
    ia = [a.interval(period) for _ in range(20000)]
    assert ia == [b.interval(period) for _ in range(20000)]
    late = [x - period for x in ia if x > period]
    assert 0.015 < len(late) / len(ia) < 0.025
    assert min(late) >= 0.001 and max(late) <= 0.003
    assert a.late_syncs == len(late)


def test_the_wall_clock_advances_by_the_elapsed_time(monkeypatch) -> None:
    now = iter([10.0, 10.001, 10.0045, 11.0])
    monkeypatch.setattr(timing.time, "perf_counter", lambda: next(now))
    clock = SyncClock(Params().sim, wall=True)
    got = [clock.interval(0.001) for _ in range(4)]
    # first SYNC: nothing to measure from; a late one; a stopped host is capped
    assert got == pytest.approx([0.001, 0.001, 0.0035, timing.MAX_INTERVAL_S])


def test_the_master_knows_each_late_syncs_interval_and_hands_it_to_the_law() -> None:
    # a synchronous run's SYNCs go out on the simulator's schedule: the network reports
    # the interval the drives stepped by, which the transparency's velocities use
    params = apply_patch(Params(), {"sim": {"late_fraction": 0.05, "seed": 3}})
    loop, hw = build_controller(params, scenario="walk", duration=2.0)
    seen: list[float] = []
    try:
        loop.run_for(2.0, on_cycle=lambda k: seen.append(loop.network.sync_interval))
    finally:
        loop.close()
    period = 1.0 / params.control.rate_hz
    late = [x for x in seen if x > period * 1.001]
    assert len(late) == hw.sim.bus.clock.late_syncs > 50
    assert all(period + 0.001 <= x <= period + 0.003 + 1e-12 for x in late)
