"""Do the two hips alternate? What the estimator cannot see from one leg alone.

Walking, stair climbing and running move the legs half a stride apart: while one hip
flexes, the other extends. Standing up, sitting down, a chair-stand test or a squat
move both hips together. A leg on its own cannot tell a chair stand from a high seat
(hip flexion peaking at 60-80°) from a stride of stair ascent (peaking at ~63°): both
repeat every 2-3 s with the same range. The two legs together can:

    x = q - lowpass(q, MEAN_S)              each hip about its recent mean
    c = lowpass(x_right x_left, PRODUCT_S)  their covariance
    alternate  <=>  c < 0

For two sinusoids a phase offset φ apart the covariance is A_r A_l cos(φ) / 2: negative
for legs more than a quarter cycle apart, positive for legs moving together, whatever
their ranges (a hemiparetic leg that swings half as far, 0.35-0.45 strides behind, still
alternates). The same filter on both legs keeps their phase offset, so the time
constants do not decide the sign; PRODUCT_S only smooths the ripple of the product (at
twice the stride frequency), down to the slowest cadence (0.45 Hz) at a 0.35 stride
offset. Sensor noise is uncorrelated between the legs: it adds ripple, not a bias.

The flag is a function of the two measured angles alone (no estimator state), so that a
replay computes it from a recording's columns exactly as the loop did (`alternation`),
and the legs' estimators still run independently of each other.
"""

from __future__ import annotations

import numpy as np

MEAN_S = 1.0  # s: the mean each hip is taken about
PRODUCT_S = 0.5  # s: the low pass of the product


class Alternation:
    """The alternation test, sample by sample (the control period `dt`)."""

    def __init__(self, dt: float) -> None:
        self.a_mean = dt / MEAN_S
        self.a_product = dt / PRODUCT_S
        self.reset()

    def reset(self) -> None:
        self.started = False
        self.mean_right = self.mean_left = 0.0
        self.product = 0.0  # rad²; 0 at a start: no evidence either way, not alternating
        self.alternate = False

    def update(self, q_right: float, q_left: float) -> bool:
        """One sample of both hips (rad): do they alternate now?"""
        if not self.started:
            self.started = True
            self.mean_right, self.mean_left = q_right, q_left
        a = self.a_mean
        m_r = self.mean_right = self.mean_right + a * (q_right - self.mean_right)
        m_l = self.mean_left = self.mean_left + a * (q_left - self.mean_left)
        x = (q_right - m_r) * (q_left - m_l)
        c = self.product = self.product + self.a_product * (x - self.product)
        self.alternate = c < 0.0
        return self.alternate


def alternation(q_right: np.ndarray, q_left: np.ndarray, dt: float) -> list[bool]:
    """The flag for every sample of two recorded hips: the same floats as the loop's."""
    test = Alternation(dt)
    update = test.update
    return [update(a, b) for a, b in zip(q_right.tolist(), q_left.tolist(), strict=True)]
