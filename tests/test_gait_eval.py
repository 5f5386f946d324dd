"""The evaluation's scoring: an oracle scores the targets, a silent or a pushing
estimator is caught."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.config import Params, apply_patch
from controller.gait_eval import (
    FREEZE_S,
    HORIZON,
    MISS,
    Run,
    evaluate_family,
    freeze_points,
    freeze_withdrawal,
    frequency_floor,
    frozen,
    frozen_runs,
    law_runner,
    score_family,
    withdrawal,
)
from controller.sim.gait_families import family


def _oracle(tr, leg: str, w_walking: float = 1.0) -> Run:
    h = round(HORIZON * tr.rate_hz)
    q = tr.q_true[leg]
    qpred = np.concatenate([q[h:], np.full(h, q[-1])])  # exactly the angle 0.1 s later
    w = np.where(tr.walking, w_walking, 0.0)
    return Run(q.copy(), qpred, w, 2 * math.pi * tr.freq)


def test_an_oracle_meets_every_target():
    tr = family("cadence_steps", seed=0, rate_hz=250.0)
    s = score_family(tr, {leg: _oracle(tr, leg) for leg in ("right", "left")})
    assert s.pred == pytest.approx(0.0, abs=1e-9) and s.pred_steady == pytest.approx(0.0)
    assert s.onset == pytest.approx(0.0, abs=0.01)  # assisted from the first motion
    assert s.relock == pytest.approx(0.0, abs=0.01)
    assert s.f_err < 0.02  # the true frequency against its own three-stride mean
    assert s.idle == 0.0


def test_the_frequency_floor_is_what_knowing_the_past_strides_scores():
    # an estimator reporting the true frequency of the last two strides scores the floor
    # (or more: the floor is the best of 1, 2 and 3 strides); one that is off by a
    # constant 0.05 Hz adds it in quadrature
    tr = family("variability", seed=0, rate_hz=250.0)
    floor = frequency_floor(tr)
    c = np.concatenate([[0.0], np.cumsum(tr.freq)])
    k = np.arange(len(tr.freq))
    win = round(2.0 / float(np.mean(tr.freq[tr.freq > 0])) * tr.rate_hz)
    i0 = np.maximum(k - win + 1, 0)
    past2 = (c[k + 1] - c[i0]) / (k + 1 - i0)
    runs = {leg: Run(tr.q_true[leg], tr.q_true[leg], np.ones_like(tr.t), 2 * math.pi * past2)
            for leg in ("right", "left")}  # fmt: skip
    assert floor <= score_family(tr, runs).f_err + 1e-12
    assert 0.015 < floor < 0.04  # stride-to-stride variability of 8 %: beyond 0.02 Hz
    steady = frequency_floor(family("steady", seed=0, rate_hz=250.0))
    assert steady < floor / 2  # 3 %
    assert frequency_floor(family("sit_stand", seed=0, rate_hz=250.0)) == 0.0  # no walking


def test_a_silent_estimator_misses_onset_and_relock():
    tr = family("cadence_steps", seed=0, rate_hz=250.0)
    s = score_family(tr, {leg: _oracle(tr, leg, w_walking=0.0) for leg in ("right", "left")})
    assert s.onset == MISS and s.relock == MISS


def test_assistance_while_not_walking_is_caught():
    tr = family("sit_stand", seed=0, rate_hz=250.0)
    runs = {}
    for leg in ("right", "left"):
        q = tr.q_true[leg]
        runs[leg] = Run(q.copy(), q + 0.1, np.ones_like(q), np.full_like(q, 5.0))
    s = score_family(tr, runs)
    assert s.idle == pytest.approx(math.degrees(0.1))
    # the prediction error with a wrong prediction is what it is
    tr2 = family("steady", seed=0, rate_hz=250.0)
    bad = {leg: Run(tr2.q_true[leg], tr2.q_true[leg], np.ones_like(tr2.t), 2 * math.pi * tr2.freq)
           for leg in ("right", "left")}  # fmt: skip
    assert score_family(tr2, bad).pred > 5.0  # holding the angle is no prediction


def test_a_freeze_holds_both_legs_with_the_familys_own_noise():
    tr = family("steady", seed=0, rate_hz=250.0)
    ks = freeze_points(tr, 4)
    assert len(ks) == 4
    # a quarter stride apart, within one stride of steady walking
    ph = tr.phase["right"][ks]
    assert np.allclose(np.diff(ph), 0.25, atol=0.01) and all(tr.steady[ks])
    k = ks[1]
    q = frozen(tr, k)
    n = round(FREEZE_S * tr.rate_hz)
    for leg in ("right", "left"):
        assert len(q[leg]) == k + n
        assert np.array_equal(q[leg][:k], tr.q[leg][:k])  # the walk before it as measured
        held = q[leg][k:] - tr.q_true[leg][k]
        assert np.allclose(held, (tr.q[leg] - tr.q_true[leg])[k : k + n])  # noise only
    with pytest.raises(ValueError, match="does not fit"):
        frozen(tr, len(tr.t) - 10)


def test_a_leg_that_stops_dead_is_let_go():
    """Freezing of gait: both legs held mid-stride. The normalised variant lets go within
    a second at a patient's slow cadence and at a healthy one, at every phase of the
    stride, and pushes nothing afterwards; the paper's rule, with no walking mode, keeps
    pushing the frozen legs (bench/bench_freeze.py has the figures)."""
    normalised = law_runner(Params())
    paper = law_runner(apply_patch(Params(), {"oscillator": {"variant": "paper"}}))
    for name in ("steady", "slow"):
        tr = family(name, seed=0, rate_hz=250.0)
        second = round(1.0 * tr.rate_hz)
        for k in freeze_points(tr, 4):
            runs = frozen_runs(normalised, tr, k)
            w = withdrawal(runs, k, tr.rate_hz)
            assert w.off < 1.0, (name, k, w)
            for leg, r in runs.items():
                push = np.abs(r.w * (r.qpred - r.qhat))[k + second :]
                assert push.max() < math.radians(0.01), (name, k, leg)
        assert max(freeze_withdrawal(paper, tr, k).pushed for k in freeze_points(tr, 4)) > 2.0


def test_steady_prediction_beats_holding_the_angle_by_far() -> None:
    """The prediction's baseline: the angle 0.1 s ahead taken as the angle now. In steady
    walking the estimator must beat it many times over; over whole walks, starts
    included, it need not (the oscillators predict from what they have learnt, and at a
    start they have learnt nothing yet)."""
    from controller.gait_eval import hold_runner

    tr = family("steady", seed=1)
    hold = evaluate_family(hold_runner, tr)
    ours = evaluate_family(law_runner(Params()), tr)
    h = round(HORIZON * tr.rate_hz)
    m = tr.steady[:-h] & tr.steady[h:]
    # the baseline is what it says: the measured angle now against the true one later
    err = np.concatenate([(tr.q[leg][:-h] - tr.q_true[leg][h:])[m] for leg in ("right", "left")])
    assert hold.pred_steady == pytest.approx(math.degrees(float(np.sqrt(np.mean(err**2)))))
    assert hold.onset == MISS and hold.idle == 0.0  # it never assists
    assert ours.pred_steady < 0.25 * hold.pred_steady, (ours.pred_steady, hold.pred_steady)
