"""The evaluation's gait families: deterministic by seed, ground truth consistent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.sim.gait_families import FAMILIES, RAMP_STRIDES, family, level_targets


@pytest.mark.parametrize("name", list(FAMILIES))
def test_family_is_deterministic_by_seed_and_its_truth_is_consistent(name):
    a, b, c = family(name, seed=4, rate_hz=250.0), family(name, seed=4, rate_hz=250.0), \
        family(name, seed=5, rate_hz=250.0)  # fmt: skip
    for leg in ("right", "left"):
        np.testing.assert_array_equal(a.q[leg], b.q[leg])
        assert not np.array_equal(a.q[leg], c.q[leg])  # another seed, another draw
        assert np.all(np.isfinite(a.q[leg])) and np.all(np.isfinite(a.q_true[leg]))
        # the phase never goes back, and advances only while walking
        dph = np.diff(a.phase[leg])
        assert np.all(dph >= -1e-12)
        assert np.all(dph[~a.walking[1:] & ~a.walking[:-1]] == 0.0)
        # the phase advances at the labelled stride frequency
        w = a.walking[1:] & a.walking[:-1] & (a.freq[1:] == a.freq[:-1])
        np.testing.assert_allclose(dph[w] * a.rate_hz, a.freq[1:][w], rtol=1e-6)
        # a hip angle, never a jump (the true angle moves less than 1° per sample here)
        assert np.max(np.abs(np.diff(a.q_true[leg]))) < math.radians(1.0)
        assert np.all(np.abs(a.q_true[leg]) < math.radians(110.0))
    assert np.all(a.freq[~a.walking] == 0.0) and np.all(a.freq[a.walking] > 0.0)
    assert np.all(a.walking[a.steady])
    for t0 in a.starts:  # each start begins from a standstill
        k = int(np.searchsorted(a.t, t0))
        assert k == 0 or not a.walking[k - 1]


def test_sit_stand_is_never_walking_and_reaches_seat_off_flexion():
    tr = family("sit_stand", seed=0)
    assert not tr.walking.any() and not tr.starts
    q = np.degrees(tr.q_true["right"])
    assert 90.0 < q.max() < 105.0  # hip flexion at seat-off
    assert q.min() < 5.0  # standing upright


def test_chair_stands_repeat_sit_to_stand_without_a_pause_and_never_walk():
    tr = family("chair_stands", seed=0)
    assert not tr.walking.any() and not tr.starts
    q = np.degrees(tr.q_true["right"])
    # a sit and a stand every 2.2-2.7 s: the hip passes 50° flexing once per sit, 15 in all
    down = np.flatnonzero((q[1:] >= 50.0) & (q[:-1] < 50.0))
    assert len(down) == 15
    assert 2.1 < np.median(np.diff(tr.t[down])) < 2.8
    assert 90.0 < q.max() < 105.0


def test_chair_stands_from_a_high_seat_stay_below_any_sit_and_never_walk():
    tr = family("chair_stands_high", seed=0)
    assert not tr.walking.any() and not tr.starts
    q = np.degrees(tr.q_true["right"])
    down = np.flatnonzero((q[1:] >= 40.0) & (q[:-1] < 40.0))
    assert len(down) == 15 and 2.1 < np.median(np.diff(tr.t[down])) < 2.8
    assert 65.0 < q.max() < 75.0  # never beyond a stair stride's flexion by much, nor 80°
    # both hips move together, as in every sit-to-stand
    assert np.corrcoef(tr.q_true["right"], tr.q_true["left"])[0, 1] > 0.95


def test_sit_walk_rises_into_a_walk_and_sits_after_it():
    tr = family("sit_walk", seed=0)
    assert len(tr.starts) == 2 and not tr.steps
    q = np.degrees(tr.q_true["right"])
    for t0 in tr.starts:  # the walk begins as the rise ends: seat-off within the second before
        before = (tr.t >= t0 - 1.0) & (tr.t < t0)
        assert q[before].max() > 65.0 and not tr.walking[before].any()
    # seated (ordinary chair, then a high seat) and standing up are never walking
    seated = q > 50.0
    assert seated.any() and not tr.walking[seated].any()
    assert q[tr.walking].max() < 40.0


def test_slow_walks_at_a_patients_pace_with_stops():
    tr = family("slow", seed=0)
    assert len(tr.starts) == 3
    f = tr.freq[tr.walking]
    assert f.min() > 0.40 and f.max() < 0.75  # 0.2-0.5 m/s: 48-90 steps/min
    # slower than the slowest level walking of the other families, with a smaller range
    level_f, level_flex, level_ext = level_targets(0.6)
    assert np.median(f) < level_f
    q = np.degrees(tr.q_true["right"][tr.steady])
    assert q.max() - q.min() < math.degrees(level_flex - level_ext)


def test_cadence_steps_are_abrupt_and_labelled():
    tr = family("cadence_steps", seed=2)
    assert len(tr.steps) == 4
    for ts in tr.steps:  # within one stride the labelled frequency changes by 15 % or more
        before = tr.freq[np.searchsorted(tr.t, ts - 2.0) : np.searchsorted(tr.t, ts - 0.05)]
        after = tr.freq[np.searchsorted(tr.t, ts + 1.5) : np.searchsorted(tr.t, ts + 3.0)]
        assert abs(np.mean(after) / np.mean(before) - 1.0) > 0.15


def test_stairs_are_slower_with_more_flexion_than_level_walking():
    up = family("stairs_up", seed=0)
    level_f, level_flex, _ = level_targets(1.0)
    mid = (up.t > 12.0) & (up.t < 20.0)  # on the stairs
    assert np.mean(up.freq[mid]) < level_f
    assert np.max(up.q_true["right"][mid]) > level_flex + math.radians(25.0)


def test_starts_ramp_in_over_half_a_stride():
    tr = family("starts", seed=0)
    k0 = int(np.searchsorted(tr.t, tr.starts[0]))
    ph = tr.phase["right"]
    k_full = int(np.searchsorted(ph, ph[k0] + RAMP_STRIDES))
    assert tr.walking[k0 + 1] and not tr.steady[k0:k_full].any()


def test_the_labels_a_simulated_user_walks_by_are_consistent():
    # the family scenario's torque-driven user takes the level-walking moment from these
    up, steady = family("stairs_up", seed=0), family("steady", seed=0)
    assert steady.level_only and not up.level_only and not family("sit_stand").level_only
    for tr in (up, steady):
        assert np.all(tr.speed[~tr.walking] == 0.0) and np.all((tr.envelope > 0) == tr.walking)
        assert np.all((tr.envelope >= 0.0) & (tr.envelope <= 1.0))
    np.testing.assert_allclose(steady.speed[steady.walking], 1.2)
    on_stairs = (up.t > 12.0) & (up.t < 20.0)
    assert np.all(up.speed[on_stairs] == 0.0)  # no level-walking speed on stairs
    assert np.all(up.speed[up.walking & (up.t < 3.0)] == 1.0)  # the level strides first
