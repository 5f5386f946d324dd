"""Families of hip trajectories for judging a gait estimator on gait it was not tuned on.

Independent of controller/sim/gait.py (the tuning's generator) by construction: the
waveforms are periodic cubic Hermite curves through key events read from published
normative curves (the key-event method of Koopman, van Asseldonk & van der Kooij 2014,
"Speed-dependent reference joint trajectory generation for robotic gait support",
J Biomech 47:1447), not a four-harmonic fit; the strides are drawn one by one
(independent durations and amplitudes: stride-to-stride variability as it is measured,
not a smooth AR(1) factor); cadence changes are abrupt (within one stride), starts and
stops take half a stride; the left leg has its own phase offset, range and posture.

Published values used (flexion positive, degrees; approximate group means of healthy
young adults read from the cited curves, to within a few degrees):

- level walking, shape: Winter (2009), "Biomechanics and Motor Control of Human
  Movement", 4th ed., hip angle at natural cadence: ~21° at heel strike, peak extension
  ~-10° at ~55 % of the stride, toe-off ~62 %, peak flexion ~25° at ~88 %.
- level walking, speed dependence: Fukuchi, Fukuchi & Duarte (2018), "A public dataset
  of overground and treadmill walking kinematics and kinetics in healthy individuals",
  PeerJ 6:e4640, and Koopman et al. (2014): cadence, peak flexion and peak extension
  rise with speed (LEVEL_TABLE: 0.5 m/s 80 steps/min, +22/-5°; 1.1 m/s 103, +27/-10°;
  2.0 m/s 128, +33/-16°).
- very slow walking (0.2-0.5 m/s, the pace of exoskeleton users after a stroke or a
  spinal cord injury): Smith & Lemaire (2018), "Temporal-spatial gait parameter models of
  very slow walking", Gait & Posture 61:125; Smith, Lemaire & Nantel (2018), PLoS ONE
  13:e0203934; Wu et al. (2019), "Mechanics of very slow human walking", Sci Rep 9:18079:
  stride time grows steeply below 0.5 m/s (longer stance and double support) and the hip's
  range shrinks (LEVEL_TABLE at 0.2 m/s: about 54 steps/min, +18/-2°, read from their
  trends); stride time varies more at slow speed (Beauchet et al. 2009, J NeuroEng
  Rehabil 6:32).
- stair ascent: Riener, Rabuffetti & Frigo (2002), "Stair ascent and descent at
  different inclinations", Gait & Posture 15:32; Protopapadaki et al. (2007), "Hip, knee,
  ankle kinematics and kinetics during stair ascent and descent in healthy young
  individuals", Clin Biomech 22:203: ~60° at foot contact, extension to ~3° at ~60 %
  (toe-off), peak flexion ~63° late in swing; stride ~1.4 s (0.71 Hz).
- stair descent (same sources): ~22° at foot contact, ~8° at ~50 %, peak flexion ~37° at
  ~85 %; stride ~1.25 s (0.8 Hz).
- sit-to-stand / stand-to-sit: Janssen, Bussmann & Stam (2002), "Determinants of the
  sit-to-stand movement: a review", Phys Ther 82:866; Schenkman et al. (1990), Clin
  Biomech 5:173: seated hip flexion ~85°, peak ~95-100° at seat-off (~35 % of the rise,
  trunk leaning forward), standing ~0-5°; a rise takes 1.5-3 s, sitting down 2-3 s.
- repeated sit-to-stand (a cyclic task): the five-times sit-to-stand and the 30-s chair
  stand tests, as fast as the subject can (Bohannon 2006, "Reference values for the
  five-repetition sit-to-stand test", Percept Mot Skills 103:215: 6-12 s for five
  repetitions; Jones, Rikli & Beam 1999, Res Q Exerc Sport 70:113: 12-17 stands in 30 s
  at 60-80 years): a stand and a sit in ~2 s, a pause of 0.1-0.2 s seated and standing.
- from a high seat: a higher seat lowers the hip's flexion and moments (Janssen et al.
  2002, above: up to 50 % of the hip moment; Yoshioka et al. 2014, "Peak hip and knee
  joint moments during a sit-to-stand movement are invariant to the change of seat
  height within the range of low to normal seat height", BioMed Eng OnLine 13:27: seats
  of 10-60 cm). A seat a quarter above knee height by geometry: seated ~60°, ~70° at
  seat-off (the thigh ~25° below horizontal, the trunk's lean ~10°).
- sit-to-walk and walk-to-sit: the timed up-and-go test (Podsiadlo & Richardson 1991,
  "The timed 'Up & Go'", J Am Geriatr Soc 39:142) rises from a chair, walks, turns and
  sits; in sit-to-walk the first step begins before the rise has ended (Magnan,
  McFadyen & St-Vincent 1996, Gait & Posture 4:232; Kerr, Durward & Kerr 2004,
  "Defining phases for the sit-to-walk movement", Clin Biomech 19:385). Here the walk
  begins as the rise ends (no overlap, which would only shorten what the estimator
  sees of the walk's first stride); the rise and the sit are those above.
- quiet standing: postural sway of the hip of about 1° at 0.1-0.4 Hz.

Ground truth per sample and leg: the true (noise-free) angle, the stride phase (in
strides, unwrapped; constant while not walking), the stride frequency (Hz; 0 while not
walking), `walking` (the gait envelope is on: from the first motion of a start to the
end of a stop, transitions included), `steady` (walking with the same target for the
last STEADY_STRIDES strides, envelope fully on) and events (gait starts, cadence steps).
Every family is deterministic for its seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controller.config import LEGS

STEADY_STRIDES = 3  # strides after a start or a change before walking counts as steady
RAMP_STRIDES = 0.5  # a start or a stop takes half a stride (gait initiation/termination)

# speed m/s -> (cadence steps/min, peak flexion deg, peak extension deg)
LEVEL_TABLE = (
    (0.2, 54.0, 18.0, -2.0),  # very slow walking: approximate, read from the trends above
    (0.5, 80.0, 22.0, -5.0),
    (0.8, 92.0, 25.0, -8.0),
    (1.1, 103.0, 27.0, -10.0),
    (1.4, 113.0, 29.0, -12.0),
    (1.7, 121.0, 31.0, -14.0),
    (2.0, 128.0, 33.0, -16.0),
)
# key events (stride fraction, deg): the curves of the sources above
_LEVEL_KEYS = ((0.0, 21), (0.1, 20), (0.2, 13), (0.3, 5), (0.4, -3), (0.5, -9), (0.55, -10),
               (0.62, -5), (0.7, 5), (0.8, 18), (0.88, 25), (0.95, 24))  # fmt: skip
_ASCENT_KEYS = ((0.0, 60), (0.1, 55), (0.3, 30), (0.5, 10), (0.6, 3), (0.7, 20), (0.8, 45),
                (0.9, 63), (0.95, 62))  # fmt: skip
_DESCENT_KEYS = ((0.0, 22), (0.15, 18), (0.35, 12), (0.5, 8), (0.62, 14), (0.75, 30),
                 (0.85, 37), (0.95, 30))  # fmt: skip
STAIR = {"ascent": (1.4, 63.0, 3.0), "descent": (1.25, 37.0, 8.0)}  # stride s, flex, ext
SEATED = 85.0  # deg
SEAT_OFF_PEAK = 98.0  # deg
# A seat about a quarter above knee height (a raised plinth or toilet seat): the thigh
# slopes some 25° down, and the trunk's lean at seat-off adds about 10°. Geometry within
# the seat heights the studies span (Yoshioka et al. 2014: 10-60 cm), not a table's values
SEATED_HIGH = 60.0  # deg
SEAT_OFF_PEAK_HIGH = 70.0  # deg


def _hermite_periodic(keys: tuple[tuple[float, float], ...]) -> Callable[[np.ndarray], np.ndarray]:
    """Periodic cubic Hermite (Catmull-Rom slopes) through the key events, normalised to
    0 at the curve's minimum key and 1 at its maximum key."""
    x = np.array([k[0] for k in keys])
    y = np.array([k[1] for k in keys], dtype=float)
    lo, hi = y.min(), y.max()
    y = (y - lo) / (hi - lo)
    xe = np.concatenate([x[-1:] - 1.0, x, x[:1] + 1.0, x[1:2] + 1.0])
    ye = np.concatenate([y[-1:], y, y[:1], y[1:2]])
    m = (ye[2:] - ye[:-2]) / (xe[2:] - xe[:-2])  # slopes at xe[1:-1]
    xs, ys = xe[1:-1], ye[1:-1]  # the keys and the first key one stride later

    def shape(s: np.ndarray) -> np.ndarray:
        u = np.mod(s, 1.0)
        i = np.clip(np.searchsorted(xs, u, side="right") - 1, 0, len(xs) - 2)
        h = xs[i + 1] - xs[i]
        tt = (u - xs[i]) / h
        t2, t3 = tt * tt, tt * tt * tt
        return (
            (2 * t3 - 3 * t2 + 1) * ys[i]
            + (t3 - 2 * t2 + tt) * h * m[i]
            + (-2 * t3 + 3 * t2) * ys[i + 1]
            + (t3 - t2) * h * m[i + 1]
        )

    return shape


SHAPES = {
    "level": _hermite_periodic(_LEVEL_KEYS),
    "ascent": _hermite_periodic(_ASCENT_KEYS),
    "descent": _hermite_periodic(_DESCENT_KEYS),
}
_TASK_CODE = {"level": 0, "ascent": 1, "descent": 2}


def level_targets(speed: float) -> tuple[float, float, float]:
    """(stride frequency Hz, peak flexion rad, peak extension rad) at `speed` m/s."""
    v = [r[0] for r in LEVEL_TABLE]
    cad = float(np.interp(speed, v, [r[1] for r in LEVEL_TABLE]))
    flex = float(np.interp(speed, v, [r[2] for r in LEVEL_TABLE]))
    ext = float(np.interp(speed, v, [r[3] for r in LEVEL_TABLE]))
    return cad / 120.0, math.radians(flex), math.radians(ext)


# ---- the program of a family: bouts of walking and of not walking ----


@dataclass(frozen=True)
class Walk:
    """`strides` strides; target speed ramps linearly from `speed` to `speed_end`
    (level) or the stair targets (task "ascent"/"descent"; speed ignored)."""

    strides: int
    speed: float = 1.1
    speed_end: float | None = None
    task: str = "level"
    # what follows without stopping: (strides, task, speed[, speed at the end])
    then: tuple[tuple[int, str, float] | tuple[int, str, float, float], ...] = ()


@dataclass(frozen=True)
class Still:
    """Quiet standing (or sitting) for `duration` s at the current posture."""

    duration: float


@dataclass(frozen=True)
class Posture:
    """A non-walking movement: the hip goes through `keys` (time s, deg) smoothly."""

    keys: tuple[tuple[float, float], ...]


Bout = Walk | Still | Posture


@dataclass(frozen=True)
class FamilySpec:
    name: str
    program: tuple[Bout, ...]
    stride_cv: float = 0.02  # stride-to-stride variability of the duration (SD / mean)
    amp_cv: float = 0.03  # ... of the range of motion
    noise_deg: float = 0.3  # sensor noise SD
    spikes_per_s: float = 0.0  # sensor spikes (1-5 samples, 5-30°)
    left_scale: float = 1.0  # left range of motion / right
    left_offset_deg: float = 0.0  # left posture offset
    left_phase: float = 0.5  # left leg's phase lag behind the right, strides
    stand_deg: float = 2.0  # standing hip angle


@dataclass
class FamilyTrace:
    name: str
    seed: int
    t: np.ndarray
    q: dict[str, np.ndarray]  # measured (noise, spikes, 14-bit quantisation), rad
    q_true: dict[str, np.ndarray]  # rad
    phase: dict[str, np.ndarray]  # strides, unwrapped
    freq: np.ndarray  # Hz, 0 while not walking
    walking: np.ndarray  # bool
    steady: np.ndarray  # bool
    starts: list[float] = field(default_factory=list)  # s: first motion of each start
    steps: list[float] = field(default_factory=list)  # s: cadence steps (a changed target)
    rate_hz: float = 1000.0
    # what a simulated user needs to walk the family (controller/sim/human.py): the level
    # walking speed of the stride (m/s; 0 on stairs and while not walking), the gait
    # envelope (0 standing .. 1 walking) and whether every stride walked is level, where
    # the normative level-walking hip moment applies (controller/sim/hip_moment.py)
    speed: np.ndarray = field(default_factory=lambda: np.zeros(0))
    envelope: np.ndarray = field(default_factory=lambda: np.zeros(0))
    level_only: bool = True


def _stride_rows(spec: FamilySpec, rng: np.random.Generator) -> list[list[tuple]]:
    """Per walking bout, one row per stride: (duration s, flex rad, ext rad, task,
    target key, on a ramp, level speed m/s or 0). Durations and ranges drawn per stride."""
    bouts = []
    for b in spec.program:
        if not isinstance(b, Walk):
            continue
        plan: list[tuple[str, float, bool]] = []  # (task, speed, part of a ramp)
        pieces = [(b.strides, b.task, b.speed, b.speed if b.speed_end is None else b.speed_end)]
        pieces += [(x[0], x[1], x[2], x[-1]) for x in b.then]
        for n_s, task, v0, v1 in pieces:
            for k in range(n_s):
                plan.append((task, v0 + (v1 - v0) * (k / max(n_s - 1, 1)), v1 != v0))
        rows = []
        for task, v, ramp in plan:
            if task == "level":
                f, flex, ext = level_targets(v)
                key = f"level {round(v, 3)}"
            else:
                dur, fdeg, edeg = STAIR[task]
                f, flex, ext = 1.0 / dur, math.radians(fdeg), math.radians(edeg)
                key = task
            d = (1.0 / f) * max(0.5, 1.0 + spec.stride_cv * rng.normal())
            a = max(0.3, 1.0 + spec.amp_cv * rng.normal())
            mid = 0.5 * (flex + ext)
            v_level = v if task == "level" else 0.0
            rows.append(
                (d, mid + a * (flex - mid), mid + a * (ext - mid), task, key, ramp, v_level)
            )
        bouts.append(rows)
    return bouts


def _smooth(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def synthesize_family(spec: FamilySpec, seed: int, rate_hz: float = 1000.0) -> FamilyTrace:
    rng = np.random.default_rng(seed)
    stride_bouts = _stride_rows(spec, rng)
    dt = 1.0 / rate_hz
    # the timeline: each bout's duration
    durations = []
    wi = 0
    for b in spec.program:
        if isinstance(b, Walk):
            durations.append(sum(r[0] for r in stride_bouts[wi]))
            wi += 1
        elif isinstance(b, Still):
            durations.append(b.duration)
        else:
            durations.append(b.keys[-1][0])
    n = round(sum(durations) * rate_hz)
    t = np.arange(n) * dt
    stand = math.radians(spec.stand_deg)
    posture = np.full(n, stand)  # the non-walking hip angle (standing, sitting, moving)
    env = np.zeros(n)
    speed = np.zeros(n)
    phase_r = np.zeros(n)
    freq = np.zeros(n)
    steady = np.zeros(n, dtype=bool)
    flex = np.zeros(n)
    ext = np.zeros(n)
    task = np.zeros(n, dtype=np.int64)  # the stride's task ...
    task_prev = np.zeros(n, dtype=np.int64)  # ... the previous stride's, blended over it
    blend = np.zeros(n)
    starts: list[float] = []
    steps: list[float] = []
    t0, wi, cur = 0.0, 0, stand
    ph0 = 0.0
    for b, dur in zip(spec.program, durations, strict=True):
        m = (t >= t0) & (t < t0 + dur)
        tm = t[m] - t0
        if isinstance(b, Walk):
            rows = stride_bouts[wi]
            wi += 1
            bounds = np.concatenate([[0.0], np.cumsum([r[0] for r in rows])])
            s = np.interp(tm, bounds, np.arange(len(rows) + 1))  # strides into the bout
            k = np.minimum(s.astype(np.int64), len(rows) - 1)
            d = np.array([r[0] for r in rows])
            freq[m] = 1.0 / d[k]
            speed[m] = np.array([r[6] for r in rows])[k]
            # flexion/extension move over the stride from the previous stride's value
            fl = np.array([r[1] for r in rows])
            ex = np.array([r[2] for r in rows])
            frac = s - k
            prev = np.maximum(k - 1, 0)
            flex[m] = fl[prev] + (fl[k] - fl[prev]) * frac
            ext[m] = ex[prev] + (ex[k] - ex[prev]) * frac
            codes = np.array([_TASK_CODE[r[3]] for r in rows])
            task[m] = codes[k]
            task_prev[m] = codes[prev]
            blend[m] = frac
            n_st = len(rows)
            env[m] = _smooth(s / RAMP_STRIDES) * _smooth((n_st - s) / RAMP_STRIDES)
            phase_r[m] = ph0 + s
            keys = [r[4] for r in rows]
            since = np.zeros(n_st)  # strides since the target last changed
            for i in range(1, n_st):
                since[i] = 0 if keys[i] != keys[i - 1] else since[i - 1] + 1
            ramp = np.array([r[5] for r in rows])
            for i in range(1, n_st):
                if keys[i] != keys[i - 1] and not ramp[i]:
                    steps.append(float(t0 + bounds[i]))  # a step of cadence or of task
            since_start = np.arange(n_st)
            ok = (np.minimum(since, since_start) >= STEADY_STRIDES) & (since_start < n_st - 1)
            ok &= ~ramp  # a ramp is not steady walking
            steady[m] = ok[k] & (env[m] >= 1.0 - 1e-9)
            posture[m] = cur
            starts.append(float(t0))
            ph0 = float(phase_r[m][-1]) if m.any() else ph0
        elif isinstance(b, Still):
            posture[m] = cur
            phase_r[m] = ph0
        else:
            kt = np.array([k[0] for k in b.keys])
            kd = np.radians([k[1] for k in b.keys])
            # minimum-jerk-like: smoothstep between consecutive key events
            ki = np.clip(np.searchsorted(kt, tm, side="right") - 1, 0, len(kt) - 2)
            u = _smooth((tm - kt[ki]) / (kt[ki + 1] - kt[ki]))
            posture[m] = kd[ki] + (kd[ki + 1] - kd[ki]) * u
            phase_r[m] = ph0
            cur = float(kd[-1])
        t0 += dur
    # sway while not walking (slow, ~1°), both legs alike (it is the trunk's)
    sway = (
        math.radians(1.0)
        * (
            np.sin(2 * np.pi * 0.17 * t + rng.uniform(0, 2 * np.pi))
            + 0.5 * np.sin(2 * np.pi * 0.31 * t + rng.uniform(0, 2 * np.pi))
        )
        / 1.5
    )
    q_true: dict[str, np.ndarray] = {}
    q_meas: dict[str, np.ndarray] = {}
    phases: dict[str, np.ndarray] = {}
    quantum = 2 * math.pi / 16384
    for leg in LEGS:
        left = leg == "left"
        ph = phase_r + (spec.left_phase if left else 0.0)
        scale = spec.left_scale if left else 1.0
        off = math.radians(spec.left_offset_deg) if left else 0.0
        # a change of task (level to stairs) blends the two curves over its first stride
        shape = np.zeros(n)
        for name, code in _TASK_CODE.items():
            cur_sel = task == code
            prev_sel = task_prev == code
            sh = SHAPES[name](ph)
            shape += np.where(cur_sel, blend * sh, 0.0) + np.where(prev_sel, (1 - blend) * sh, 0.0)
        mid = 0.5 * (flex + ext)
        walk = mid + scale * ((ext + (flex - ext) * shape) - mid) + off
        base = posture + sway * (1.0 - env)
        q = base + env * (walk - base)
        q_true[leg] = q
        noisy = q + rng.normal(0.0, math.radians(spec.noise_deg), n)
        if spec.spikes_per_s > 0:
            k_sp = rng.random(n) < spec.spikes_per_s * dt
            for j in np.nonzero(k_sp)[0].tolist():
                w = int(rng.integers(1, 6))
                noisy[j : j + w] += math.radians(rng.uniform(5, 30)) * rng.choice((-1.0, 1.0))
        q_meas[leg] = np.round(noisy / quantum) * quantum
        phases[leg] = ph
    walking = env > 0.0
    level_only = not any(isinstance(b, Posture) for b in spec.program) and all(
        r[3] == "level" for rows in stride_bouts for r in rows
    )
    return FamilyTrace(spec.name, seed, t, q_meas, q_true, phases,
                       np.where(walking, freq, 0.0), walking, steady, starts, steps,
                       rate_hz, np.where(walking, speed, 0.0), env, level_only)  # fmt: skip


# ---- the families ----


def _sit_down(duration: float, seated: float = SEATED, peak: float = SEAT_OFF_PEAK) -> Posture:
    """From standing onto the seat in `duration` s (the hip at `seated` deg once seated,
    past `peak - 5` as the trunk leans forward before the seat is reached)."""
    return Posture(((0.0, 2.0), (0.7 * duration, peak - 5), (duration, seated)))


def _stand_up(duration: float, seated: float = SEATED, peak: float = SEAT_OFF_PEAK) -> Posture:
    """From the seat to standing in `duration` s, `peak` at seat-off (35 % of the rise)."""
    return Posture(((0.0, seated), (0.35 * duration, peak), (duration, 2.0)))


def _sit_stand(
    rise: float,
    sit_down: float,
    pause: float = 2.5,
    seated: float = SEATED,
    peak: float = SEAT_OFF_PEAK,
) -> tuple[Bout, ...]:
    """Sit down, stay seated `pause` s, stand up, stay standing `pause` s (the hip at
    `seated` deg while seated, `peak` at seat-off)."""
    return (
        _sit_down(sit_down, seated, peak),
        Still(pause),
        _stand_up(rise, seated, peak),
        Still(pause),
    )


def _sit_to_walk(
    sit_down: float,
    pause: float,
    rise: float,
    walk: Walk,
    seated: float = SEATED,
    peak: float = SEAT_OFF_PEAK,
) -> tuple[Bout, ...]:
    """Sit down, stay seated `pause` s, stand up and walk `walk` at once (the first step
    as the rise ends)."""
    return (_sit_down(sit_down, seated, peak), Still(pause), _stand_up(rise, seated, peak), walk)


def _chair_stands(
    n: int,
    rise: float,
    sit_down: float,
    pause: float,
    seated: float = SEATED,
    peak: float = SEAT_OFF_PEAK,
) -> tuple[Bout, ...]:
    """`n` sit-to-stands one after the other, from standing (the chair-stand tests)."""
    return _sit_stand(rise, sit_down, pause, seated, peak) * n


FAMILIES: dict[str, FamilySpec] = {
    spec.name: spec
    for spec in (
        FamilySpec("steady", (Still(1.0), Walk(30, 1.2), Still(1.0)), stride_cv=0.03),
        FamilySpec(
            "variability", (Still(1.0), Walk(30, 1.0), Still(1.0)), stride_cv=0.08, amp_cv=0.1
        ),
        FamilySpec(
            "cadence_steps",
            (
                Still(1.0),
                Walk(
                    8,
                    0.7,
                    then=(
                        (8, "level", 1.5),
                        (8, "level", 0.9),
                        (8, "level", 1.8),
                        (8, "level", 0.8),
                    ),
                ),
                Still(1.0),
            ),
        ),
        FamilySpec(
            "ramps",
            (
                Still(1.0),
                Walk(
                    4,
                    0.6,
                    then=(
                        (14, "level", 0.6, 1.8),
                        (4, "level", 1.8),
                        (14, "level", 1.8, 0.6),
                        (4, "level", 0.6),
                    ),
                ),
                Still(1.0),
            ),
        ),
        FamilySpec(
            "asymmetric",
            (Still(1.0), Walk(30, 1.0), Still(1.0)),
            left_scale=0.75,
            left_offset_deg=4.0,
            left_phase=0.44,
        ),
        FamilySpec(
            "noise_spikes",
            (Still(1.0), Walk(30, 1.1), Still(1.0)),
            noise_deg=1.0,
            spikes_per_s=0.5,
        ),
        FamilySpec(
            "stop_go",
            (
                Still(1.0),
                Walk(8, 1.0),
                Still(2.5),
                Walk(6, 1.3),
                Still(1.5),
                Walk(8, 0.8),
                Still(2.0),
            ),
        ),
        FamilySpec(
            "starts",
            (
                Still(3.0),
                Walk(6, 0.6),
                Still(4.0),
                Walk(6, 1.8),
                Still(4.0),
                Walk(6, 1.1),
                Still(2.0),
            ),
        ),
        FamilySpec(
            "slow",  # a patient's pace: 0.45-0.7 Hz strides, stops and starts
            (
                Still(2.0),
                Walk(10, 0.35),
                Still(2.5),
                Walk(8, 0.2),
                Still(2.5),
                Walk(10, 0.5, 0.25),
                Still(2.0),
            ),
            stride_cv=0.04,
        ),
        FamilySpec(
            "stairs_up",
            (Still(1.0), Walk(6, 1.0, then=((12, "ascent", 0.0), (6, "level", 1.0))), Still(1.0)),
        ),
        FamilySpec(
            "stairs_down",
            (Still(1.0), Walk(6, 1.0, then=((12, "descent", 0.0), (6, "level", 1.0))), Still(1.0)),
        ),
        FamilySpec(
            "sit_stand",
            (
                Still(2.0),
                *_sit_stand(1.5, 2.5),
                *_sit_stand(3.0, 2.0),
                Posture(((0.0, 2.0), (0.75, 95.0), (1.5, 2.0))),
                Still(2.0),
            ),
        ),
        FamilySpec(
            "chair_stands",
            (
                Still(2.0),
                *_chair_stands(5, 0.9, 1.0, 0.15),  # the five-times test, 2.2 s apiece
                Still(2.0),
                *_chair_stands(10, 1.1, 1.2, 0.2),  # a 30-s chair stand at its pace
                Still(2.0),
            ),
        ),
        FamilySpec(
            # the same tests from a high seat: the hip never passes 80°, and a rise
            # repeats with a stair stride's range (2-70° against 3-63°) and period
            "chair_stands_high",
            (
                Still(2.0),
                *_chair_stands(5, 0.9, 1.0, 0.15, SEATED_HIGH, SEAT_OFF_PEAK_HIGH),
                Still(2.0),
                *_chair_stands(10, 1.1, 1.2, 0.2, SEATED_HIGH, SEAT_OFF_PEAK_HIGH),
                Still(2.0),
            ),
        ),
        FamilySpec(
            # sit-to-walk and walk-to-sit, the pieces of the timed up-and-go test walked
            # longer: the first step as the rise ends, a seat a second after the stop;
            # an ordinary chair and 1.0 m/s, then a high seat and 0.6 m/s
            "sit_walk",
            (
                Still(2.0),
                *_sit_to_walk(2.0, 2.0, 1.2, Walk(8, 1.0)),
                Still(1.0),
                *_sit_to_walk(1.5, 2.0, 1.2, Walk(8, 0.6), SEATED_HIGH, SEAT_OFF_PEAK_HIGH),
                Still(2.0),
            ),
        ),
    )
}


def family(name: str, seed: int = 0, rate_hz: float = 1000.0) -> FamilyTrace:
    """The family `name` drawn with `seed`."""
    try:
        spec = FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown gait family {name!r}; known: {', '.join(FAMILIES)}") from None
    return synthesize_family(spec, seed, rate_hz)
