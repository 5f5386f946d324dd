"""Synthetic hip flexion/extension of a person walking at a prescribed speed profile.

The paper tuned its learning gains on synthetic gait patterns; this module produces
them for tests, the tuner, replay and the simulated human.

Speed dependence (normative data for healthy adults):
- cadence about 96 steps/min at 1.0 m/s and 110 at 1.3 m/s (Grieve & Gear 1966,
  Kirtley et al. 1985; Fukuchi, Fukuchi & Duarte 2018, "A public dataset of overground
  and treadmill walking kinematics and kinetics in healthy individuals", PeerJ 6:e4640);
  stride frequency = cadence / 120.
- hip sagittal range of motion about 30-35° at 0.5 m/s, 40-45° at 1.3 m/s and 50-55° at
  1.8 m/s (Fukuchi et al. 2018; Lelas et al. 2003, Gait & Posture 17:106).
- waveform after Winter (2009, "Biomechanics and Motor Control of Human Movement"):
  about +30° flexion at heel strike, peak extension late in stance (~53 % of the stride),
  peak flexion late in swing (~90 %); fitted here with four harmonics.

Flexion is positive. The two legs are half a stride apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from controller.config import LEGS

# Unit-ROM waveform: sum_k a_k sin(2πks) + b_k cos(2πks), s = stride phase in [0, 1),
# heel strike at s = 0. Least-squares fit to Winter's normative hip angle (see above).
_TEMPLATE_SIN = (-0.0634, -0.0737, 0.0187, 0.0030)
_TEMPLATE_COS = (0.4755, -0.0359, -0.0139, -0.0143)
WALKING_OFFSET = math.radians(12.0)  # mean hip flexion while walking
STANDING_ANGLE = 0.0

_CADENCE_POINTS = ((1.0, 96.0), (1.3, 110.0))  # (m/s, steps/min)
# The leg length (hip height, m) of the normative data's adults. Another walker's gait
# is the normative one at the same Froude number v^2 / (g L) (dynamic similarity,
# Alexander & Jayes 1983, J. Zool. 201:135): at speed v with leg length L it walks as
# the reference does at v sqrt(L0 / L), with its stride frequency times sqrt(L0 / L)
# and the same joint angles.
REFERENCE_LEG_LENGTH = 0.9


def similar_speed(speed: np.ndarray | float, leg_length: float) -> np.ndarray:
    """The reference walker's speed at the Froude number of `speed` with `leg_length`."""
    return np.asarray(speed, dtype=float) * math.sqrt(REFERENCE_LEG_LENGTH / leg_length)


_ROM_POINTS = ((0.5, 32.5), (1.3, 42.5), (1.8, 52.5))  # (m/s, deg)


def cadence(speed: float) -> float:
    """Steps per minute at `speed` m/s (linear through the normative points)."""
    (v0, c0), (v1, c1) = _CADENCE_POINTS
    return c0 + (c1 - c0) * (speed - v0) / (v1 - v0)


def stride_frequency(speed: float) -> float:
    """Stride frequency in Hz: cadence / 120."""
    return cadence(speed) / 120.0


def hip_rom(speed: float) -> float:
    """Hip flexion/extension range of motion in rad at `speed` m/s."""
    vs = [v for v, _ in _ROM_POINTS]
    rs = [r for _, r in _ROM_POINTS]
    if speed <= vs[0]:
        slope = (rs[1] - rs[0]) / (vs[1] - vs[0])
        deg = rs[0] + slope * (speed - vs[0])
    elif speed >= vs[-1]:
        slope = (rs[-1] - rs[-2]) / (vs[-1] - vs[-2])
        deg = rs[-1] + slope * (speed - vs[-1])
    else:
        deg = float(np.interp(speed, vs, rs))
    return math.radians(max(deg, 5.0))


def template(s: np.ndarray) -> np.ndarray:
    """Unit-ROM waveform at stride phase s (in strides; periodic with period 1)."""
    out = np.zeros_like(s, dtype=float)
    for k, (a, b) in enumerate(zip(_TEMPLATE_SIN, _TEMPLATE_COS, strict=True), start=1):
        out += a * np.sin(2 * np.pi * k * s) + b * np.cos(2 * np.pi * k * s)
    return out


@dataclass(frozen=True)
class Segment:
    """Hold `speed` (m/s; 0 = standing still) for `duration` seconds."""

    duration: float
    speed: float


@dataclass(frozen=True)
class GaitSpec:
    segments: tuple[Segment, ...]
    transition: float = 0.8  # s, for speed changes, starts and stops
    freq_cv: float = 0.015  # stride-to-stride variability of the frequency
    amp_cv: float = 0.03  # ... and of the amplitude
    noise_sd: float = math.radians(0.05)  # sensor noise, rad
    quantum: float = 2 * math.pi / 16384  # encoder resolution, rad (0 = none)
    asymmetry: float = 0.0  # left ROM = (1 - asymmetry) * right ROM
    seed: int = 0
    # the walker's leg length (m): cadence and range follow dynamic similarity
    leg_length: float = REFERENCE_LEG_LENGTH

    @property
    def duration(self) -> float:
        return sum(s.duration for s in self.segments)


@dataclass
class GaitTrace:
    t: np.ndarray
    q: dict[str, np.ndarray]  # measured (noise + quantisation) by leg
    q_true: dict[str, np.ndarray]  # noise-free by leg
    phase: dict[str, np.ndarray]  # stride phase in strides (unwrapped) by leg
    freq: np.ndarray  # stride frequency, Hz (0 while standing)
    speed: np.ndarray  # m/s
    walking: np.ndarray  # bool: the gait envelope is fully on
    extra: dict = field(default_factory=dict)

    def stride_starts(self, leg: str = "right") -> np.ndarray:
        """Times at which the leg's stride phase crosses an integer (heel strike)."""
        ph = self.phase[leg]
        idx = np.nonzero(np.floor(ph[1:]) > np.floor(ph[:-1]))[0] + 1
        return self.t[idx]


def _smooth_step(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _profile(spec: GaitSpec, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and walking envelope (0..1), both smoothed over `spec.transition`."""
    speed = np.zeros_like(t)
    env = np.zeros_like(t)
    t0 = 0.0
    prev_speed = 0.0
    for seg in spec.segments:
        ramp = _smooth_step((t - t0) / spec.transition) if spec.transition > 0 else (t >= t0)
        target_env = 1.0 if seg.speed > 0 else 0.0
        prev_env = 1.0 if prev_speed > 0 else 0.0
        mask = t >= t0
        # while standing keep the last walking speed so the frequency stays defined
        v_from = prev_speed if prev_speed > 0 else seg.speed
        v_to = seg.speed if seg.speed > 0 else prev_speed
        speed[mask] = (v_from + (v_to - v_from) * ramp)[mask]
        env[mask] = (prev_env + (target_env - prev_env) * ramp)[mask]
        t0 += seg.duration
        prev_speed = seg.speed
    return speed, env


def _ar1(rng: np.random.Generator, t: np.ndarray, cv: float, tau: float) -> np.ndarray:
    """Smooth random factor 1 + x, x an AR(1) process sampled every 0.1 s."""
    if cv <= 0:
        return np.ones_like(t)
    step = 0.1
    n = int(t[-1] / step) + 3 if len(t) else 3
    a = math.exp(-step / tau)
    e = rng.normal(0.0, cv * math.sqrt(1 - a * a), n)
    x = np.empty(n)
    x[0] = rng.normal(0.0, cv)
    for k in range(1, n):
        x[k] = a * x[k - 1] + e[k]
    return 1.0 + np.interp(t, np.arange(n) * step, x)


def synthesize(spec: GaitSpec, rate_hz: float) -> GaitTrace:
    dt = 1.0 / rate_hz
    n = round(spec.duration * rate_hz)
    t = np.arange(n) * dt
    rng = np.random.default_rng(spec.seed)
    speed, env = _profile(spec, t)
    coarse = similar_speed(speed[:: max(1, n // 2000)], spec.leg_length)
    time_scale = math.sqrt(REFERENCE_LEG_LENGTH / spec.leg_length)
    f_nominal = np.array([stride_frequency(v) * time_scale if v > 0 else 0.0 for v in coarse])
    freq = np.interp(t, t[:: max(1, n // 2000)], f_nominal) if n else t.copy()
    freq = freq * _ar1(rng, t, spec.freq_cv, 1.0)
    rom = np.interp(t, t[:: max(1, n // 2000)], [hip_rom(v) for v in coarse])
    amp = rom * _ar1(rng, t, spec.amp_cv, 1.0)
    phase_r = np.cumsum(freq) * dt
    phases = {"right": phase_r, "left": phase_r + 0.5}
    q_true, q_meas = {}, {}
    for leg in LEGS:
        scale = 1.0 - spec.asymmetry if leg == "left" else 1.0
        walk = WALKING_OFFSET + scale * amp * template(phases[leg])
        q = STANDING_ANGLE + env * (walk - STANDING_ANGLE)
        q_true[leg] = q
        noisy = q + rng.normal(0.0, spec.noise_sd, n) if spec.noise_sd > 0 else q.copy()
        if spec.quantum > 0:
            noisy = np.round(noisy / spec.quantum) * spec.quantum
        q_meas[leg] = noisy
    return GaitTrace(
        t=t,
        q=q_meas,
        q_true=q_true,
        phase=phases,
        freq=np.where(env > 0, freq, 0.0),
        speed=np.where(env > 0, speed, 0.0),
        walking=env >= 1.0 - 1e-9,
    )


# ---- named scenarios (also used by `exoassist run` for the simulated human) ----


def scenario(
    name: str,
    duration: float,
    seed: int = 0,
    *,
    speed: float = 1.0,
    asymmetry: float = 0.0,
    leg_length: float = REFERENCE_LEG_LENGTH,
) -> GaitSpec:
    """A named gait scenario stretched to `duration` seconds. `speed` and `asymmetry`
    make the subject of "walk"; `leg_length` is the walker's in every scenario."""
    d = duration
    segs: tuple[Segment, ...]
    if name == "walk":
        segs = (Segment(0.5, 0.0), Segment(max(d - 0.5, 0.0), speed))
        return GaitSpec(segs, asymmetry=asymmetry, seed=seed, leg_length=leg_length)
    elif name == "speed-change":
        third = max(d - 0.5, 0.0) / 3
        segs = (Segment(0.5, 0.0), Segment(third, 1.0), Segment(third, 1.4), Segment(third, 0.7))
    elif name == "stop-go":
        quarter = max(d - 0.5, 0.0) / 4
        segs = (
            Segment(0.5, 0.0),
            Segment(quarter, 1.0),
            Segment(quarter, 0.0),
            Segment(quarter, 1.2),
            Segment(quarter, 0.0),
        )
    elif name == "stand":
        segs = (Segment(d, 0.0),)
    elif name == "asymmetric":
        return GaitSpec(
            (Segment(0.5, 0.0), Segment(max(d - 0.5, 0.0), 0.9)),
            asymmetry=0.2,
            seed=seed,
            leg_length=leg_length,
        )
    else:
        raise ValueError(f"unknown gait scenario {name!r}; known: {', '.join(SCENARIOS)}")
    return GaitSpec(segs, seed=seed, leg_length=leg_length)


SCENARIOS = ("walk", "speed-change", "stop-go", "stand", "asymmetric")
