"""The normalised oscillator variant: locks on walking, no assistance when the user does
not walk (standing, sit-to-stand), ω within its bounds, nothing poisoned by spikes."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from app.cli import main
from controller.bilateral import ALTERNATE, alternation
from controller.config import ConfigError, Params, apply_patch
from controller.gait_eval import (
    evaluate_family,
    evaluate_params,
    law_params,
    law_runner,
    run_legs,
    score_family,
)
from controller.law import JointLaw
from controller.oscillator_normalised import NormalisedPool
from controller.oscillators import OscillatorPool
from controller.sim.gait import GaitSpec, Segment, stride_frequency, synthesize
from controller.sim.gait_families import (
    FAMILIES,
    SEAT_OFF_PEAK,
    SEAT_OFF_PEAK_HIGH,
    SEATED,
    SEATED_HIGH,
    FamilySpec,
    FamilyTrace,
    Posture,
    Still,
    Walk,
    _sit_to_walk,
    family,
    synthesize_family,
)

NORMALISED = apply_patch(Params(), {"oscillator": {"variant": "normalised"}})
ROBUST = apply_patch(Params(), {"oscillator": {"variant": "robust"}})


def _law_run(params: Params, q: np.ndarray, leg: str = "right") -> dict[str, np.ndarray]:
    law = JointLaw(law_params(params), leg, hip=True)
    rows = [law.step(x, x) for x in q.tolist()]
    return {
        "w": np.array([r.w for r in rows]),
        "tau_a": np.array([r.tau_a for r in rows]),
        "tau": np.array([r.tau for r in rows]),
        "omega": np.array([r.omega for r in rows]),
        "qpred": np.array([r.qpred for r in rows]),
    }


@pytest.mark.parametrize("speed", [0.5, 1.0, 1.6])
def test_locks_on_walking_from_the_tuning_generator(speed):
    # gait from the other generator (controller/sim/gait.py): the variant was not built on it
    g = synthesize(GaitSpec((Segment(0.5, 0.0), Segment(24.5, speed)), seed=3), 1000.0)
    for leg in ("right", "left"):
        out = _law_run(NORMALISED, g.q[leg], leg)
        late = g.t >= 12.0
        f_true = stride_frequency(speed)
        assert np.mean(out["omega"][late]) / (2 * math.pi) == pytest.approx(f_true, rel=0.02)
        assert np.mean(out["w"][late] > 0.5) > 0.95  # assisting once locked
        h = 100  # 0.1 s
        err = out["qpred"][:-h] - g.q_true[leg][h:]
        assert math.degrees(np.sqrt(np.mean(err[late[:-h]] ** 2))) < 2.0


def test_no_assistance_at_all_while_standing_or_sitting_down_and_up():
    # chair_stands repeats sit-to-stand every 2.2-2.6 s: periodic, and still not walking
    for name in ("sit_stand", "chair_stands"):
        tr = family(name, seed=1)
        for leg in ("right", "left"):
            out = _law_run(NORMALISED, tr.q[leg], leg)
            assert np.all(out["w"] * out["tau_a"] == 0.0)  # exactly nothing pushed
    # and the same standing still with sway and noise, however long
    tr = family("starts", seed=2)
    still = tr.t < tr.starts[0] + 0.0  # the quiet stand before the first start
    out = _law_run(NORMALISED, tr.q["right"][still])
    assert np.all(out["w"] == 0.0)


def test_a_periodic_motion_of_a_seated_hip_is_not_walking():
    # swinging the legs while seated (85-95° of flexion, 1 Hz, 10°) repeats every stride as
    # walking does; only the posture tells it apart
    keys = (
        (0.0, 2.0),
        (1.5, SEATED),
        *((1.5 + 0.5 * i, SEATED + 10.0 * (i % 2)) for i in range(1, 25)),
    )
    tr = synthesize_family(FamilySpec("seated", (Still(2.0), Posture(keys), Still(2.0))), 0)
    for leg in ("right", "left"):
        out = _law_run(NORMALISED, tr.q[leg], leg)
        assert np.all(out["w"] == 0.0)


@pytest.mark.parametrize("seat", [60.0, 70.0, 78.0])
def test_legs_swung_alternately_from_a_high_seat_are_not_walking(seat):
    # seated on a stool or a plinth the hip is held below 80°, and the two legs swung in
    # turn (±5-10° at 0.5-1.5 Hz) alternate at a stride's pace as walking does: assisted
    # for up to 13 of 15 s (16° of assistance position) before the stride-mean rule
    t = np.arange(0.0, 40.0, 0.001)
    swing = np.where(t < 2.0, 0.0, np.sin(2 * np.pi * np.where(t < 20.0, 0.7, 1.4) * t)) * np.where(
        t < 20.0, math.radians(10.0), math.radians(6.0)
    )
    legs = {"right": math.radians(seat) + swing, "left": math.radians(seat) - swing}
    rng = np.random.default_rng(int(seat))
    q = {leg: v + rng.normal(0.0, math.radians(0.3), len(t)) for leg, v in legs.items()}
    hips = alternation(q["right"], q["left"], 0.001)
    assert np.mean(np.asarray(hips) == ALTERNATE) > 0.8  # the two hips cannot tell it
    run = law_runner(law_params(NORMALISED))
    for leg in ("right", "left"):
        assert np.all(run(q[leg], 1000.0, leg, hips).w == 0.0), leg


@pytest.mark.parametrize("mean", [45.0, 55.0])
def test_a_gait_flexed_as_a_severe_crouch_with_a_walker_is_walking(mean):
    # a severe crouch gait holds the hip at about 46° over a stride, 56° with a walker in
    # front: the rule that tells a high seat (60-80°) from a gait must leave it walking,
    # as assisted as the same gait about the upright hip
    tr = family("steady", 0)
    shift = math.radians(mean) - float(np.mean(tr.q_true["right"][tr.steady]))
    flexed = replace(tr, q={leg: q + shift for leg, q in tr.q.items()},
                     q_true={leg: q + shift for leg, q in tr.q_true.items()})  # fmt: skip
    run = law_runner(law_params(NORMALISED))
    upright, bent = run_legs(run, tr), run_legs(run, flexed)
    for leg in ("right", "left"):
        on = np.mean(upright[leg].w[tr.steady] > 0.5)
        assert on > 0.8
        assert np.mean(bent[leg].w[tr.steady] > 0.5) > on - 0.02, leg


def test_a_spike_beyond_any_gaits_flexion_is_no_posture():
    # stair ascent peaks near 63°: a 5-30° spike there passes 80° for a few samples, and
    # taken for a sit it reset the pool each time (steady prediction 16.9° instead of 2.3°)
    spec = replace(FAMILIES["stairs_up"], name="stairs_up_spikes", spikes_per_s=2.0)
    tr = synthesize_family(spec, 1)
    assert np.max(tr.q["right"]) > math.radians(85.0)  # the spikes do pass it
    s = evaluate_family(law_runner(law_params(NORMALISED)), tr)
    assert s.pred_steady < 3.0 and s.onset < 4.0 and s.idle == 0.0


def test_a_squat_between_two_walks_teaches_no_stride():
    # a squat to 90° is a slow, large motion: learnt as a stride it dragged ω to its lower
    # bound (0.30 Hz for the user's 0.83) and the walk after it took 5.4 strides to assist
    squat = Posture(((0.0, 2.0), (0.8, 90.0), (1.6, 2.0)))
    spec = FamilySpec("squat", (Still(1.0), Walk(10, 1.0), squat, Walk(10, 1.0), Still(2.0)))
    tr = synthesize_family(spec, 0)
    runs = run_legs(law_runner(law_params(NORMALISED)), tr)
    k0 = int(np.searchsorted(tr.t, tr.starts[1]))
    k1 = k0 + int(np.flatnonzero(~tr.walking[k0:])[0])
    for r in runs.values():
        assert np.min(r.omega[k0:k1]) / (2 * math.pi) > 0.7 * np.max(tr.freq[k0:k1])
    s = score_family(tr, runs)
    assert s.onset < 4.5 and s.f_err < 0.02 and s.idle == 0.0


@pytest.mark.parametrize(("depth", "period"), [(45.0, 2.0), (60.0, 2.0), (40.0, 1.2)])
def test_repeated_shallow_squats_are_not_walking(depth, period):
    # squats that never pass FLEXION_MAX, one after the other at a slow stride's pace:
    # as one hip sees them, they repeat like strides and were assisted (6.7-10.4° of
    # assistance position); both hips move together, and get none
    squat = Posture(((0.0, 2.0), (period / 2, depth), (period, 2.0)))
    spec = FamilySpec("squats", (Still(2.0), *(squat,) * 8, Still(2.0)))
    tr = synthesize_family(spec, 0, 250.0)
    run = law_runner(law_params(NORMALISED))
    assert score_family(tr, run_legs(run, tr)).idle == 0.0
    one = run(tr.q["right"], 250.0, "right", [ALTERNATE] * len(tr.t))
    assert math.degrees(np.max(np.abs(one.w * (one.qpred - one.qhat)))) > 5.0


def test_robust_variant_does_assist_during_sit_to_stand():
    # the defect the variant removes, as a reference: robust pushes during a sit-to-stand
    s = evaluate_params(ROBUST, "sit_stand", seed=0)
    n = evaluate_params(NORMALISED, "sit_stand", seed=0)
    assert s.idle > 5.0 and n.idle == 0.0


def test_assistance_stops_after_a_stop():
    s = evaluate_params(NORMALISED, "stop_go", seed=0)
    # from 0.4 s after each stop at most 1e-3° (K_A x 2e-5 rad: nothing a leg feels),
    # exactly zero once the gate has closed, a quarter stride later
    assert s.idle < 1e-3
    assert s.onset < 10.0  # every restart earns assistance again


@pytest.mark.parametrize("seed", [0, 1])
def test_a_stop_at_a_patients_slow_pace_withdraws_the_assistance(seed):
    # at 0.45-0.7 Hz strides the test's windows (in strides) took seconds, and a leg
    # stopped in late stance matched the angle a stride ago: 2.0° (seed 0) and 3.3°
    # (seed 1) of assistance position from 0.4 s after the stop
    s = evaluate_params(NORMALISED, "slow", seed=seed)
    assert s.idle == 0.0
    assert s.onset < 6.0  # every bout is assisted


def _one_hip(monkeypatch) -> None:
    """The evaluation as a device with one hip sees it: no other to alternate with (the
    rules of one leg must hold on their own; with two hips they are not the only ones)."""
    import controller.gait_eval as gait_eval

    monkeypatch.setattr(gait_eval, "alternation", lambda q_r, q_l, dt: [ALTERNATE] * len(q_r))


def test_a_still_leg_is_no_stride_wherever_it_stands(monkeypatch):
    # where a slow stride passes the standing posture (late stance) a leg stopped there
    # matches the angle a stride ago for a while: only that it no longer moves tells
    import controller.oscillator_normalised as normalised

    _one_hip(monkeypatch)
    assert evaluate_params(NORMALISED, "slow", seed=0).idle == 0.0
    monkeypatch.setattr(normalised, "MOTION_MIN", 0.0)
    assert evaluate_params(NORMALISED, "slow", seed=0).idle > 0.2


def test_hips_that_move_together_are_not_walking(monkeypatch):
    # chair stands from a high seat (2-70°) repeat like stair strides (3-63°) and never
    # pass FLEXION_MAX: one leg alone cannot tell them from a walk, the two together can
    assert evaluate_params(NORMALISED, "chair_stands_high", seed=0).idle == 0.0
    assert evaluate_params(NORMALISED, "stairs_up", seed=0).onset < 4.0  # still assisted
    _one_hip(monkeypatch)  # as one leg sees them, they are strides
    assert evaluate_params(NORMALISED, "chair_stands_high", seed=0).idle > 5.0


def _sit_rise_walk(seat: str) -> FamilyTrace:
    """Stand, sit down on the `seat` ("ordinary" or "high"), stay seated 1.5 s, rise
    straight into 10 strides at 1.0 m/s, stand (seed 0)."""
    seated, peak = (
        (SEATED, SEAT_OFF_PEAK) if seat == "ordinary" else (SEATED_HIGH, SEAT_OFF_PEAK_HIGH)
    )
    prog = (Still(1.0), *_sit_to_walk(1.0, 1.5, 1.2, Walk(10, 1.0), seated, peak), Still(2.0))
    return synthesize_family(FamilySpec("sit_walk", prog), 0)


def test_a_sit_from_a_high_seat_teaches_no_cadence(monkeypatch):
    # from a high seat a sit never passes FLEXION_MAX: learnt as a stride, it dragged ω to
    # its lower bound (0.30 Hz for the user's 0.83), and the walk that follows the rise
    # took 4.9-5.6 strides to assist (2.5 now). While the hips move together the pool
    # starts anew at the cadence last walked
    tr = _sit_rise_walk("high")
    runs = run_legs(law_runner(law_params(NORMALISED)), tr)
    k0 = int(np.searchsorted(tr.t, tr.starts[0]))
    for r in runs.values():  # ω when the walk begins: near the cadence before the sit
        assert r.omega[k0] / (2 * math.pi) > 0.5
    s = score_family(tr, runs)
    assert s.onset < 4.5 and s.idle == 0.0 and s.pred < 8.0
    # as one hip sees it (a device with one), the sit and the rise are a stride: the
    # walk after them is predicted 14° off and assisted late
    _one_hip(monkeypatch)
    r1 = score_family(tr, run_legs(law_runner(law_params(NORMALISED)), tr))
    assert r1.pred > 10.0 and r1.onset > 4.5


@pytest.mark.parametrize("seat", ["ordinary", "high"])
def test_a_rise_from_a_seat_is_no_stride_to_the_walk_after_it(seat):
    # Learnt as the amplitude of a stride (45° of α_1 after an ordinary chair), the rise
    # was still in the pool a stride into the walk that followed it: over that walk the
    # prediction was 15.9° RMS off (13.5° from a high seat) and the assistance came after
    # 3.2-4.0 strides. While the hips move together the pool starts anew
    tr = _sit_rise_walk(seat)
    s = score_family(tr, run_legs(law_runner(law_params(NORMALISED)), tr))
    assert s.pred < 8.0 and s.idle == 0.0
    assert s.onset < (4.0 if seat == "ordinary" else 3.0)


def test_omega_waits_for_the_phase_of_a_stride_just_found(monkeypatch):
    # After a rise from a chair the pool starts anew; its phase is then anywhere, and the
    # phase error dragged ω from the cadence last walked (0.71 Hz) to 0.50 Hz in the walk's
    # first stride and a half (the user's 0.83), and the walk got the assistance after
    # 3.8-3.9 strides. ω now waits a quarter stride of amplitude for the phase to lock
    tr = _sit_rise_walk("ordinary")
    k0 = int(np.searchsorted(tr.t, tr.starts[0]))
    k1 = k0 + round(1.5 / 0.83 * tr.rate_hz)

    def run() -> tuple[float, float]:
        runs = run_legs(law_runner(law_params(NORMALISED)), tr)
        low = min(float(r.omega[k0:k1].min()) for r in runs.values()) / (2 * math.pi)
        return low, score_family(tr, runs).onset

    low, onset = run()
    assert low > 0.65 and onset < 3.5
    monkeypatch.setattr("controller.oscillator_normalised.PHASE_FIRST_STRIDES", 0.0)
    low, onset = run()
    assert low < 0.55 and onset > 3.5


def test_a_leg_swung_while_the_other_stands_is_not_walking():
    # a standing hip exercise: one leg swings 0-40° at 0.8 Hz, the other stands (sway of
    # 1°). The covariance is the swing times the sway, of either sign: that leg got
    # assistance in bursts (up to 10° of assistance position). Walking needs both to move
    rng = np.random.default_rng(0)
    t = np.arange(20000) * 1e-3
    env = np.clip((t - 2.0) / 1.0, 0.0, 1.0) * np.clip((18.0 - t) / 1.0, 0.0, 1.0)
    swing = np.radians(2.0 + env * 20.0 * (1.0 - np.cos(2 * np.pi * 0.8 * t)))
    stand = np.radians(2.0 + 1.0 * np.sin(2 * np.pi * 0.2 * t + 1.0))
    # 1° of white sensor noise (the level of noise_spikes): noise is no motion either
    swing, stand = (x + np.radians(1.0) * rng.standard_normal(len(t)) for x in (swing, stand))
    run = law_runner(law_params(NORMALISED))
    hips = alternation(swing, stand, 1e-3)
    r = run(swing, 1000.0, "right", hips)
    assert np.max(np.abs(r.w * (r.qpred - r.qhat))) == 0.0
    one = run(swing, 1000.0, "right", [ALTERNATE] * len(t))  # as one hip sees it
    assert math.degrees(np.max(np.abs(one.w * (one.qpred - one.qhat)))) > 5.0


@pytest.mark.parametrize("f", [0.3, 0.7])
@pytest.mark.parametrize("shift", [0.1, 0.2])
def test_weight_shifting_in_step_stance_is_not_walking(f, shift):
    # the feet fixed a step apart (0.5 m), the upright pelvis moving forward and back
    # over them by ±shift m at f Hz, the legs straight (hip 0.9 m high): each hip's
    # flexion is the angle of its leg to the vertical, atan((x_foot - p) / h), and the
    # pelvis moving forward extends both (±7-13° here). The hips move the same way,
    # never half a cycle apart as gait moves them: no assistance
    rate, h = 250.0, 0.9
    rng = np.random.default_rng(0)
    t = np.arange(round(20.0 * rate)) / rate
    env = np.clip((t - 2.0) / 1.0, 0.0, 1.0) * np.clip((18.0 - t) / 1.0, 0.0, 1.0)
    p = env * shift * np.sin(2 * np.pi * f * t)
    front, rear = (np.arctan((x - p) / h) + np.radians(0.3) * rng.standard_normal(len(t))
                   for x in (0.25, -0.25))  # fmt: skip
    assert math.degrees(np.ptp(front[round(4 * rate) :])) > 12.0  # a real shift of weight
    hips = alternation(front, rear, 1.0 / rate)
    assert ALTERNATE not in hips
    run = law_runner(law_params(NORMALISED))
    for leg, q in (("right", front), ("left", rear)):
        r = run(q, rate, leg, hips)
        assert np.max(np.abs(r.w * (r.qpred - r.qhat))) == 0.0
    # one hip alone cannot tell: the front leg's shift repeats like a slow stride
    one = run(front, rate, "right", [ALTERNATE] * len(t))
    assert math.degrees(np.max(np.abs(one.w * (one.qpred - one.qhat)))) > 1.0


@pytest.mark.parametrize("seed", [4, 8])
def test_a_leg_that_has_stopped_loses_the_assistance_at_once(seed, monkeypatch):
    # a leg stopped at the standing posture, where a slow stride turns from extension to
    # flexion, is found still (moving under MOTION_MIN of a stride ago) 0.22-0.27 s
    # after the stop; the gate then took another quarter stride at 1 Hz to close, and
    # 0.91° (seed 4) and 1.91° (seed 8) of assistance position were left from 0.4 s
    # after the stop. Still, it closes within STILL_S
    import controller.oscillator_normalised as normalised

    _one_hip(monkeypatch)
    assert evaluate_params(NORMALISED, "slow", seed=seed).idle == 0.0
    monkeypatch.setattr(normalised, "STILL_S", 1e9)  # closing at the gate's own pace
    assert evaluate_params(NORMALISED, "slow", seed=seed).idle > 0.5


def test_omega_stays_within_its_bounds_on_any_input():
    rng = np.random.default_rng(0)
    p = NORMALISED.oscillator
    pool = NormalisedPool(p, 1e-3)
    t = np.arange(20000) * 1e-3
    inputs = [
        0.5 * np.sin(2 * np.pi * 4.0 * t),  # beyond omega_max
        0.5 * np.sin(2 * np.pi * 0.1 * t),  # below omega_min
        rng.normal(0.0, 0.3, len(t)),  # noise
        0.4 * np.sign(np.sin(2 * np.pi * 0.9 * t)),  # a square wave
        0.6 * np.sin(2 * np.pi * (0.2 + 0.1 * t) * t),  # a chirp through the range
    ]
    for q in inputs:
        pool.reset()
        for x in q.tolist():
            out = pool.advance(x, 0.1)
            assert p.omega_min <= pool.state.omega <= p.omega_max
            assert all(math.isfinite(v) for v in out)


def test_spikes_teach_nothing_and_nothing_becomes_nan():
    tr = family("noise_spikes", seed=3)
    pool = NormalisedPool(NORMALISED.oscillator, 1e-3)
    q = tr.q["right"].copy()
    q[20000] += 1.5  # a spike far beyond the family's own
    for x in q.tolist():
        out = pool.advance(x, 0.1)
        assert all(math.isfinite(v) for v in out)
    s = pool.state
    assert s.spikes > 0
    assert all(math.isfinite(v) for v in [*s.phi, *s.alpha, s.omega])
    scores = evaluate_params(NORMALISED, "noise_spikes", seed=3)
    assert scores.pred_steady < 2.0 and scores.idle < 1e-3


def _omega_settling_strides(lock_strides: float) -> float:
    """Strides until ω is within 1 % of the new cadence after a 5 % step of a clean
    two-harmonic hip angle (0.90 -> 0.95 Hz), nothing applied."""
    p = apply_patch(NORMALISED, {"oscillator": {"lock_strides": lock_strides}})
    pool = NormalisedPool(p.oscillator, 1e-3)
    th, last_off = 0.0, 0
    for i in range(50000):
        f = 0.90 if i < 30000 else 0.95
        th += 2.0 * math.pi * f * 1e-3
        pool.advance(0.3 * math.sin(th) + 0.05 * math.sin(2.0 * th + 0.5), 0.1)
        if i >= 30000 and abs(pool.state.omega / (2.0 * math.pi * 0.95) - 1.0) > 0.01:
            last_off = i - 30000 + 1
    return last_off * 1e-3 * 0.95


def test_gains_follow_from_the_settling_time():
    # a longer settling time is a gentler loop: ω takes longer to a new cadence, about in
    # proportion (the default 2.8 strides against 5.0). Below about two strides the
    # relearning of the waveform after the periodicity test's reset dominates instead.
    default = _omega_settling_strides(NORMALISED.oscillator.lock_strides)
    slow = _omega_settling_strides(5.0)
    assert 0.0 < default < slow
    assert 1.3 < slow / default < 3.0


def _assisted_change(
    applied: float, stop: float | None = None, p_weights: list[float] | None = None
) -> tuple[list[float], list[bool]]:
    """A pool walking a clean hip angle at 0.9 Hz; from 15 s the leg's path changes over a
    quarter stride as a strong assistance would change it (70 % more range, 0.35 rad
    earlier, a third harmonic) while the law reports `applied` as its share (ramped the
    same way); the leg stops dead at `stop` s. The gate and the walking mode, per sample
    (and p_weight into `p_weights`)."""
    pool = NormalisedPool(NORMALISED.oscillator, 1e-3)
    th, gates, walking = 0.0, [], []
    for i in range(25000):
        t = i * 1e-3
        th += 2.0 * math.pi * 0.9 * 1e-3
        ramp = min(1.0, max(0.0, (t - 15.0) / 0.28))
        q = (0.3 * (1.0 + 0.7 * ramp) * math.sin(th + 0.35 * ramp)
             + 0.05 * math.sin(2.0 * th + 0.5) + 0.08 * ramp * math.sin(3.0 * th))  # fmt: skip
        if stop is not None and t >= stop:
            q = 0.0
        _, _, _, p_weight, gate = pool.advance(q, 0.2, applied * ramp)
        gates.append(gate)
        walking.append(pool.state.walking)
        if p_weights is not None:
            p_weights.append(p_weight)
    return gates, walking


def test_the_assistances_own_change_of_the_leg_is_no_change_of_gait():
    before = 14900
    # the same change of path with no assistance applied is a change of gait: the gate
    # closes for it
    gates, _ = _assisted_change(0.0)
    assert gates[before] == 1.0 and min(gates[15000:20000]) == 0.0
    # told that the assistance rose with it, the estimator keeps assisting
    gates, _ = _assisted_change(1.0)
    assert min(gates[15000:20000]) == 1.0
    # ... and still sees a stop at once, however much assistance is applied
    gates, walking = _assisted_change(1.0, stop=20.0)
    assert min(gates[15000:20000]) == 1.0
    stopped = next(i for i in range(20000, 25000) if not walking[i])
    assert stopped - 20000 < 150  # ms
    assert max(gates[20400:]) == 0.0


def test_the_innovation_the_assistances_rise_causes_counts_half():
    p_max = NORMALISED.assistance.p_max

    def first_above(p_weights: list[float], start: int) -> int:
        return next(i for i in range(start, len(p_weights)) if p_weights[i] > p_max)

    # the leg moved off its learnt path by the rise of the assistance: the RMS innovation
    # that w_A is judged by counts half until the assistance was there a stride ago, so
    # w_A holds through the onset where the same change unassisted withdraws it
    alone: list[float] = []
    told: list[float] = []
    _assisted_change(0.0, p_weights=alone)
    _assisted_change(1.0, p_weights=told)
    assert first_above(told, 15000) - first_above(alone, 15000) > 300  # ms
    # a stop right at the onset: the periodicity test is discounted to nothing then
    # (nothing was applied a stride ago), and the innovation still withdraws w_A at once
    stopped: list[float] = []
    _assisted_change(1.0, stop=15.3, p_weights=stopped)
    assert first_above(stopped, 15300) - 15300 < 50  # ms


def test_parameters_are_validated():
    for bad in ({"periodicity_max": 0.0}, {"lock_strides": -1.0}, {"meas_noise": 2.0},
                {"shape_strides": 0.0}, {"amplitude_min": -0.1}, {"variant": "ekf"}):  # fmt: skip
        with pytest.raises(ConfigError):
            apply_patch(Params(), {"oscillator": bad})


@pytest.mark.parametrize("variant", ["paper", "robust", "normalised"])
@pytest.mark.parametrize("bounds", [{"omega_min": 9.0}, {"omega_max": 2.0}])
def test_frequency_bounds_changed_while_walking_hold_at_once(variant, bounds):
    """Live, from the dashboard or the API: omega_min raised above the ω being walked
    (a valid value, below omega_max) crashed the control loop (IndexError: the stride
    ago looked up at the old ω in a memory of q sized for the new omega_min)."""
    p = apply_patch(law_params(Params()), {"oscillator": {"variant": variant}})
    tr = family("steady", seed=0)
    law = JointLaw(p, "right", hip=True)
    q = tr.q["right"].tolist()
    for x in q[:4000]:
        law.step(x, x)
    changed = apply_patch(p, {"oscillator": bounds})
    law.set_params(changed)
    o = changed.oscillator
    for k, x in enumerate(q[4000:6000]):
        out = law.step(x, x)
        assert math.isfinite(out.qpred) and not law.nan_state
        # (the paper's rules have no bounds on ω; robust's clamp acts in its step, and
        # a row reports ω as it was before it)
        if variant == "normalised" or (variant == "robust" and k > 0):
            assert o.omega_min <= out.omega <= o.omega_max


def test_variant_switch_between_cycles_rebuilds_the_estimator():
    law = JointLaw(ROBUST, "right", hip=True)
    assert isinstance(law.pool, OscillatorPool)
    law.step(0.1, 0.1)
    law.set_params(NORMALISED)
    assert isinstance(law.pool, NormalisedPool)
    out = law.step(0.1, 0.1)
    assert out.w == 0.0 and math.isfinite(out.qpred)
    law.set_params(ROBUST)
    assert isinstance(law.pool, OscillatorPool)


@pytest.mark.parametrize(("before", "after"), [("paper", "robust"), ("robust", "paper")])
def test_a_switch_between_variants_of_one_class_starts_anew(before: str, after: str) -> None:
    # paper and robust are both OscillatorPool: the switch kept the old variant's state
    # (ω, α and φ learnt under other rules), where the docs promise initial conditions
    old = apply_patch(Params(), {"oscillator": {"variant": before}})
    new = apply_patch(Params(), {"oscillator": {"variant": after}})
    law = JointLaw(old, "right", hip=True)
    tr = family("steady", seed=0)
    for x in tr.q["right"][:4000].tolist():
        law.step(x, x)
    assert law.pool.state.alpha[1] > 0.1  # it has learnt the stride
    law.set_params(new)
    fresh = JointLaw(new, "right", hip=True)
    assert law.pool.state.to_dict() == fresh.pool.state.to_dict()
    assert law.pool.pp == fresh.pool.pp  # the new variant's rules
    # and parameters of the same variant keep the state (a slider moved)
    learnt = law.pool.state.to_dict()
    law.set_params(apply_patch(new, {"oscillator": {"k_alpha": new.oscillator.k_alpha * 0.9}}))
    assert law.pool.state.to_dict() == learnt


def test_run_with_the_normalised_variant(tmp_path):
    met = tmp_path / "m.json"
    argv = ["run", "--scenario", "walk", "--duration", "20", "--metrics", str(met),
            "--set", "oscillator.variant=normalised"]  # fmt: skip
    assert main(argv) == 0
    m = json.loads(met.read_text())
    assert m["faults"] == []
    for leg in ("right", "left"):
        lm = m["legs"][leg]
        assert lm["onset_s"] is not None and lm["onset_s"] < 10.0
        # closed loop: the assistance moves the simulated leg; at the default K_A 0.35 ω
        # ends within 1 % of the reference's cadence (at K_A 0.5 it ended 10-13 % above):
        # locked to the stride, not to a harmonic of it
        assert lm["omega_final"] == pytest.approx(2 * math.pi * stride_frequency(1.0), rel=0.15)


def test_the_estimators_clock_is_the_measured_interval_not_the_sample_count():
    # 5 % of the samples 1-3 ms late (a SYNC delayed on the bus): counting samples, the
    # estimator would read the 0.9 Hz gait ~10 % fast; through the law with the measured
    # intervals it reads 0.9 Hz
    import random

    rnd = random.Random(1)
    law = JointLaw(law_params(NORMALISED), "right", hip=True)
    nominal = NormalisedPool(NORMALISED.oscillator, 1e-3)
    t, f_law, f_nominal = 0.0, [], []
    for i in range(40000):
        dt = 1e-3 + (rnd.uniform(1e-3, 3e-3) if rnd.random() < 0.05 else 0.0)
        t += dt
        th = 2.0 * math.pi * 0.9 * t
        q = 0.3 * math.sin(th) + 0.05 * math.sin(2.0 * th + 0.5)
        out = law.step(q, q, dt)
        nominal.advance(q, 0.2)
        if i > 20000:
            f_law.append(out.omega / (2.0 * math.pi))
            f_nominal.append(nominal.state.omega / (2.0 * math.pi))
    assert abs(np.mean(f_law) - 0.9) < 0.002
    assert np.mean(f_nominal) > 0.95  # the sample count's clock, for contrast
