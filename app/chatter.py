"""Is the device smooth? The chatter of the commanded torque, live and in words.

Chatter is controller/measures.chatter: the RMS of the commanded torque above 5 Hz
(Nm, motor side) and its strongest frequency, the figure of `run`'s metrics and of the
session summary. The quality bar is CHATTER_BAR_NM (0.01 Nm): at or below it the device
is smooth; above it a person feels it as vibration (the backlash limit cycle near
19 Hz).

`LiveChatter` computes it over a sliding window of WINDOW_S of the telemetry at the
control rate. The dashboard reads every cycle from the controller's ring (it is the
plots that are decimated, not the frames the dashboard receives), so the live figure
is the summary's formula on the same signal. What it cannot see: cycles that left the
ring before the dashboard read them (the ring keeps the newest 2048; the dashboard
reads 20 times a second). Then the window restarts, and the indicator says "measuring"
until a window is full again. With nobody watching, the dashboard does not read the
telemetry, so the window starts when a browser connects.

A gait of about one stride per second is not periodic in the window: the FFT's leakage
from the gait (below 5 Hz) into the bins above 5 Hz adds to the figure. Measured on the
simulator's walk (20 s, the recording's torque low-passed at 5 Hz, so that all a window
reports is leakage; half-overlapping windows): 2 s windows leaked 0.0012 Nm (median) and
0.003 Nm (max) in transparent mode, 0.0056 / 0.017 Nm with assistance, whose torque
rides on the limit; 4 s windows 0.0009 / 0.0016 and 0.0026 / 0.0060 Nm. Hence 4 s: the
word stays right in transparent mode (a sixth of the bar at worst), and with assistance
a reading just above the bar may be leakage; the session summary's figure, over the
whole trial, has none to speak of. Over the whole of the same runs: 0.0096 Nm
transparent, 0.0225 Nm with assistance; 4 s windows gave a median of 0.0096 and 0.0192.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from controller.measures import chatter

CHATTER_BAR_NM = 0.01
WINDOW_S = 4.0


def smoothness(rms: float | None) -> str:
    """The clinician's words for a chatter figure."""
    if rms is None or not math.isfinite(rms):
        return "measuring"
    return "device smooth" if rms <= CHATTER_BAR_NM else "device vibrating"


@dataclass(frozen=True)
class ChatterReading:
    rms: float | None  # Nm, motor side; None until a window is full
    hz: float | None
    words: str


class LiveChatter:
    """Chatter of one leg's commanded torque over the last WINDOW_S at the control rate."""

    def __init__(self, rate_hz: float, window_s: float = WINDOW_S) -> None:
        self.dt = 1.0 / rate_hz
        self.size = max(8, round(window_s * rate_hz))
        self._tau: deque[float] = deque(maxlen=self.size)
        self._last_seq: int | None = None

    def add(self, seq: int, tau: float) -> None:
        """One cycle's command; a gap in the sequence (cycles missed) restarts the window."""
        if self._last_seq is not None and seq != self._last_seq + 1:
            self._tau.clear()
        self._last_seq = seq
        if math.isfinite(tau):
            self._tau.append(tau)
        else:
            self._tau.clear()

    def reading(self) -> ChatterReading:
        if len(self._tau) < self.size:
            return ChatterReading(None, None, smoothness(None))
        rms, hz = chatter(np.fromiter(self._tau, float, len(self._tau)), self.dt)
        ok = math.isfinite(rms)
        return ChatterReading(
            rms if ok else None, hz if math.isfinite(hz) else None, smoothness(rms if ok else None)
        )
