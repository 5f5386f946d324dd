"""Whether the hips alternate or move together (controller/bilateral.py), on its own
and as ControlLaw hands it to the estimators."""

from __future__ import annotations

import math

import numpy as np

from controller.bilateral import ALTERNATE, NEITHER, TOGETHER, Alternation, alternation
from controller.config import Params
from controller.law import ControlLaw

DT = 1e-3


def _legs(f: float, offset: float, left_scale: float = 1.0, seconds: float = 10.0, noise=0.0):
    """Two hips at `f` Hz, the left `offset` strides behind, with harmonics as in gait."""
    rng = np.random.default_rng(0)
    t = np.arange(round(seconds / DT)) * DT

    def hip(phase: np.ndarray) -> np.ndarray:
        th = 2 * math.pi * phase
        return 0.3 * np.sin(th) + 0.08 * np.sin(2 * th + 0.5) + 0.03 * np.sin(3 * th)

    q_r = hip(f * t) + noise * rng.standard_normal(len(t))
    q_l = left_scale * hip(f * t - offset) + noise * rng.standard_normal(len(t))
    return q_r + 0.1, q_l - 0.05  # postures a little apart


def _share(verdicts: list[int], verdict: int, after_s: float) -> float:
    tail = verdicts[round(after_s / DT) :]
    return sum(v == verdict for v in tail) / len(tail)


def test_walking_legs_alternate_and_legs_moving_together_do_not():
    for f in (0.45, 0.9, 1.3):
        right, left = _legs(f, 0.5)
        assert _share(alternation(right, left, DT), ALTERNATE, 1.5 / f) == 1.0, f
        right, left = _legs(f, 0.0)
        together = alternation(right, left, DT)
        assert _share(together, ALTERNATE, 0.0) == 0.0, f
        assert _share(together, TOGETHER, 0.5) > 0.9, f  # NEITHER only where both turn
    # a hemiparetic leg: half the range, 0.35 stride behind, at a patient's 0.45 Hz, noisy
    right, left = _legs(0.45, 0.35, left_scale=0.5, noise=math.radians(1.0))
    assert _share(alternation(right, left, DT), ALTERNATE, 4.0) > 0.99
    # a stand: both hips through the same motion, one a little late and less far (NEITHER
    # where one turns before the other: they do not move together at that moment)
    right, left = _legs(0.4, 0.05, left_scale=0.8)
    stand = alternation(right, left, DT)
    assert _share(stand, ALTERNATE, 0.0) == 0.0 and _share(stand, TOGETHER, 1.0) > 0.7


def test_hips_that_begin_to_alternate_no_longer_move_together():
    # The covariance's low pass remembers a sit's motion for about a second; the hips
    # moving apart now end TOGETHER at once (it held for 0.66-0.89 of the first 0.5 s:
    # after a rise from a seat the walk's first stride read as still standing up)
    for f in (0.45, 0.9, 1.3):
        r1, l1 = _legs(f, 0.0, seconds=5.0)
        r2, l2 = _legs(f, 0.5, seconds=5.0)
        verdicts = alternation(np.concatenate([r1, r2]), np.concatenate([l1, l2]), DT)
        after = verdicts[5000:5500]
        assert after.count(TOGETHER) / len(after) < 0.3, f


def test_a_leg_swung_while_the_other_stands_does_not_alternate():
    t = np.arange(round(20.0 / DT)) * DT
    swing = np.radians(20.0) * (1.0 - np.cos(2 * math.pi * 0.8 * t))
    for phase in (0.0, 1.0, 2.0, 3.0):  # the sway's phase sets the covariance's sign
        stand = np.radians(2.0) + np.radians(1.0) * np.sin(2 * math.pi * 0.2 * t + phase)
        assert ALTERNATE not in alternation(swing, stand, DT)
        assert ALTERNATE not in alternation(stand, swing, DT)


def test_a_leg_kicked_while_the_other_stands_does_not_alternate():
    # the standing hip answers each kick, a few degrees the other way: enough motion for
    # the 1° test, and against the kick (the normalised variant assisted such kicks to
    # the torque limit); a limping gait's hips (a quarter of the range) still alternate
    t = np.arange(round(20.0 / DT)) * DT
    for f, peak, answer in ((0.8, 80.0, 4.0), (0.6, 60.0, 5.0), (1.0, 45.0, 3.0)):
        kick = np.radians(peak / 2) * (1.0 - np.cos(2 * math.pi * f * t))
        stand = -np.radians(answer / 2) * (1.0 - np.cos(2 * math.pi * f * t))
        assert ALTERNATE not in alternation(kick, stand, DT)
        assert ALTERNATE not in alternation(stand, kick, DT)
    right, left = _legs(0.7, 0.4, left_scale=0.25, noise=math.radians(0.5))
    assert _share(alternation(right, left, DT), ALTERNATE, 3.0) > 0.99


def test_sway_and_a_shared_posture_are_not_moving_together():
    # quiet standing: both hips sway by about 1° in phase; neither alternating nor a sit
    t = np.arange(round(10.0 / DT)) * DT
    sway = math.radians(1.0) * np.sin(2 * math.pi * 0.25 * t)
    verdicts = alternation(0.03 + sway, 0.02 + 0.8 * sway, DT)
    assert _share(verdicts, NEITHER, 1.0) == 1.0
    # walking onto stairs: both hips flex 20° more within a stride, while they alternate
    right, left = _legs(0.7, 0.5, seconds=10.0)
    shift = math.radians(20.0) * np.clip((t - 4.0) / 1.4, 0.0, 1.0)
    assert _share(alternation(right + shift, left + shift, DT), ALTERNATE, 2.5) == 1.0


def test_control_law_hands_each_hip_the_verdict_of_the_two_angles():
    # the array form (what the evaluation and a replay use) is the loop's, float for float
    p = Params()
    law = ControlLaw(p)
    names = {j.side: j.name for j in p.hardware.joints if j.role == "hip"}
    right, left = _legs(0.9, 0.5, seconds=4.0)
    seen = []
    for a, b in zip(right.tolist(), left.tolist(), strict=True):
        law.step({names["right"]: a, names["left"]: b}, {names["right"]: a, names["left"]: b})
        seen.append(law.alternation.verdict)
    assert seen == alternation(right, left, 1.0 / p.control.rate_hz)
    # a NaN from one drive: the last verdict stands, nothing is learnt from it
    test = law.alternation
    before = (test.product, test.verdict)
    law.step(
        {names["right"]: math.nan, names["left"]: 0.1}, {names["right"]: 0.0, names["left"]: 0.1}
    )
    assert (test.product, test.verdict) == before
    law.reset()
    assert test.product == 0.0 and test.verdict == NEITHER


def test_one_sample_at_a_time_starts_at_no_evidence():
    test = Alternation(DT)
    assert test.update(0.2, -0.2) == NEITHER  # a first sample is its own mean: no product
    assert test.product == 0.0


def test_one_hip_is_told_nothing_but_the_rules_of_one_leg():
    # a device with one hip (the left absent) has no other angle to compare with: its
    # estimator hears ALTERNATE, whatever the knee beside it does
    from controller.config import apply_patch

    joints = Params().hardware.model_dump()["joints"]
    joints[1]["present"] = False
    joints.append({"name": "knee_right", "side": "right", "role": "knee", "node_id": 3})
    p = apply_patch(Params(), {"hardware": {"joints": joints}})
    law = ControlLaw(p)
    seen = []
    pool = law.legs["right"].pool
    real = pool.advance

    def spy(*args):
        seen.append(args[4])
        return real(*args)

    pool.advance = spy  # type: ignore[method-assign]
    right, knee = _legs(0.9, 0.0, seconds=1.0)  # the knee moving with the hip
    for a, b in zip(right.tolist(), knee.tolist(), strict=True):
        law.step({"hip_right": a, "knee_right": b}, {"hip_right": a, "knee_right": b})
    assert seen and set(seen) == {ALTERNATE}
