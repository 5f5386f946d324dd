"""Do the two hips alternate, or move together? What one leg alone cannot see.

Walking, stair climbing and running move the legs half a stride apart: while one hip
flexes, the other extends. Standing up, sitting down, a chair-stand test or a squat
move both hips together. A leg on its own cannot tell a chair stand from a high seat
(hip flexion peaking at 60-80°) from a stride of stair ascent (peaking at ~63°): both
repeat every 2-3 s with the same range. The two legs together can:

    x = q_s - lowpass(q_s, MEAN_S)          each hip about its mean of the last 0.3 s
                                            (q_s: q low-passed over SMOOTH_S, 30 ms)
    c = lowpass(x_right x_left, PRODUCT_S)  their covariance
    ALTERNATE  if c < 0 and each hip moves  (lowpass x² > MOVING_DEG², 1° RMS, and
               comparably                    at least MIN_RANGE_RATIO of the other's RMS)
    TOGETHER   if c > TOGETHER_DEG²         (both hips moving the same way, > (5°)²,
               and x_right x_left > 0        and doing so now)
    NEITHER    otherwise                    (quiet standing, sway of ~1°; one leg swung
                                             while the other stands)

For two sinusoids a phase offset φ apart the covariance is A_r A_l cos(φ) / 2: negative
for legs more than a quarter cycle apart, positive for legs moving together, whatever
their ranges (a hemiparetic leg that swings half as far, 0.35-0.45 strides behind, still
alternates). The same filter on both legs keeps their phase offset, so the time
constants do not decide the sign; PRODUCT_S only smooths the ripple of the product (at
twice the stride frequency), down to the slowest cadence (0.45 Hz) at a 0.35 stride
offset. Sensor noise is uncorrelated between the legs: it adds ripple, not a bias.
ALTERNATE needs both legs to move: a leg swung while the other stands (a standing hip
exercise) gives a covariance of either sign, the swing times the other leg's sway, and
that leg got assistance in bursts (up to 10° of assistance position). A threshold on
the covariance instead (below -(2°)²) cut a slow hemiparetic gait (0.45 Hz, one leg
half the range 0.35 stride behind) to 85 % of its samples. The 30 ms low pass keeps
white sensor noise (1-2° RMS on a standing leg) from reading as motion.

TOGETHER needs more than the sign as well: at a gait's start the covariance passes
through small positive values before the legs' alternation takes over (at (1°)² a start
on the `starts` family was taken for a posture, at (2-10°)² none), and a start is no
posture; a sit moves both hips by 30° and more. 5° lies between the two. And the hips
must move the same way now: the low pass remembers a rise from a seat for about a
second, and without that the first stride of the walk after it read as standing up
(the estimators start anew while the hips move together).

The verdict is a function of the two measured angles alone (no estimator state), so
that a replay computes it from a recording's columns exactly as the loop did
(`alternation`), and the legs' estimators still run independently of each other.
"""

from __future__ import annotations

import math

import numpy as np

# s: the mean each hip is taken about. Short, so that what both hips share is their
# motion, not their posture: stairs flex both hips more than level walking, and over
# 1 s that shift alone read as moving together (the re-lock after the stairs of a
# hemiparetic gait took 5-7 strides instead of 4.2); a sit's motion (60° in about a
# second) still leaves ~18° on each hip
MEAN_S = 0.3
# s: the angles are first low-passed so that sensor noise does not read as motion: white
# noise of 1° RMS at 1 kHz leaves 0.13°; a stride's harmonics (below 5 Hz) pass
SMOOTH_S = 0.03
PRODUCT_S = 0.5  # s: the low pass of the product
TOGETHER_DEG = 5.0  # RMS of the motion both hips share beyond which they move together
TOGETHER_RAD2 = math.radians(TOGETHER_DEG) ** 2
# RMS about its mean beyond which a hip moves: quiet standing's sway leaves ~0.25° of it
# (1° at 0.1-0.4 Hz, mostly slower than the mean), a paretic leg at a patient's 0.2 m/s
# (±5° at 0.45 Hz) 2.3°
MOVING_DEG = 1.0
MOVING_RAD2 = math.radians(MOVING_DEG) ** 2
# the least ratio of the two hips' RMS motion (the smaller over the larger) at which they
# alternate: a leg kicked or swung while the other stands moves the standing hip too, a
# few degrees against each kick (4° at a kick to 80°: a ratio of 0.04-0.07), and that
# reads as alternation; walking's two hips, a hemiparetic leg at half the range among
# them, never came below 0.25 on any gait family (seeds 0-2)
MIN_RANGE_RATIO = 0.15
MIN_POWER_RATIO = MIN_RANGE_RATIO**2

# the verdicts (an int, cheap to hand through the 1 kHz path)
ALTERNATE = 1  # the legs alternate (also what a leg with no other hip is told)
NEITHER = 0
TOGETHER = -1


class Alternation:
    """The test, sample by sample (the control period `dt`)."""

    def __init__(self, dt: float) -> None:
        self.a_mean = dt / MEAN_S
        self.a_smooth = dt / SMOOTH_S
        self.a_product = dt / PRODUCT_S
        self.reset()

    def reset(self) -> None:
        self.started = False
        self.mean_right = self.mean_left = 0.0
        self.smooth_right = self.smooth_left = 0.0
        self.product = 0.0  # rad²; 0 at a start: no evidence either way
        self.power_right = self.power_left = 0.0  # rad², lowpass x² of each hip
        self.verdict = NEITHER

    def update(self, q_right: float, q_left: float) -> int:
        """One sample of both hips (rad): ALTERNATE, NEITHER or TOGETHER now."""
        if not self.started:
            self.started = True
            self.mean_right = self.smooth_right = q_right
            self.mean_left = self.smooth_left = q_left
        a = self.a_smooth
        s_r = self.smooth_right = self.smooth_right + a * (q_right - self.smooth_right)
        s_l = self.smooth_left = self.smooth_left + a * (q_left - self.smooth_left)
        a = self.a_mean
        m_r = self.mean_right = self.mean_right + a * (s_r - self.mean_right)
        m_l = self.mean_left = self.mean_left + a * (s_l - self.mean_left)
        x_r, x_l = s_r - m_r, s_l - m_l
        a = self.a_product
        c = self.product = self.product + a * (x_r * x_l - self.product)
        p_r = self.power_right = self.power_right + a * (x_r * x_r - self.power_right)
        p_l = self.power_left = self.power_left + a * (x_l * x_l - self.power_left)
        if c < 0.0:  # apart, if both legs move (not a leg swung while the other stands)
            low, high = (p_r, p_l) if p_r < p_l else (p_l, p_r)
            v = ALTERNATE if low > MOVING_RAD2 and low > MIN_POWER_RATIO * high else NEITHER
        else:
            v = TOGETHER if c > TOGETHER_RAD2 and x_r * x_l > 0.0 else NEITHER
        self.verdict = v
        return v


def alternation(q_right: np.ndarray, q_left: np.ndarray, dt: float) -> list[int]:
    """The verdict for every sample of two recorded hips: the same floats as the loop's."""
    test = Alternation(dt)
    update = test.update
    return [update(a, b) for a, b in zip(q_right.tolist(), q_left.tolist(), strict=True)]
