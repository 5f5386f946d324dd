"""Scoring a gait estimator on the evaluation families (controller/sim/gait_families.py).

An estimator is run sample by sample on both legs of a family; what it returns per
sample (qhat, qpred, w_A, ω) is scored against the family's ground truth with the
issue's targets as the figures (all at the prediction horizon HORIZON, both legs):

- pred:   RMS of qpred(t) - q_true(t + HORIZON) over whole walking segments,
          transitions (starts, stops, steps) included, deg. Target <= 1.5.
- pred_steady: the same in steady walking only, deg.
- assist: the same error weighted by w_A (what the user is pushed with), deg.
- onset:  strides (the gait's own phase) from the first motion of a start until
          w_A > 0.5 holds for SUSTAIN s; worst start and leg; a start that never
          earns assistance counts MISS strides. Target <= 2.
- relock: strides after a step of cadence or task until w_A > 0.5 and the estimated
          stride frequency within RELOCK_TOL of the true one hold together for
          SUSTAIN s; worst step and leg (MISS if never). Target <= 2.
- f_err:  RMS of the estimated stride frequency minus the true one averaged over
          three strides (within the steady run), in steady walking, Hz. Target <= 0.02.
          The true frequency itself scores the stride-to-stride variability's share
          (0.014-0.019 Hz at 2-3 %, 0.048 Hz at 8 %: `variability`); `frequency_floor`
          what is left to an estimator that knew every past stride exactly.
- idle:   the largest assistance w_A (qpred - qhat) while not walking (standing,
          sitting, standing up), deg: what would push a leg that does not walk;
          from STOP_GRACE s after a stop (no estimator can tell a stop from a long
          stance at once; the gait's envelope has then been at zero that long, half a
          stride after the last motion began to fade). Target 0.

The control law's own code computes w_A and the prediction (controller/law.py, the
1 kHz path): `law_runner` drives a JointLaw per leg, told whether the hips alternate or
move together (controller/bilateral.py) as ControlLaw tells it, so what is scored is what the loop
would command.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from controller.bilateral import alternation
from controller.config import LEGS, Params, apply_patch
from controller.law import JointLaw
from controller.sim.gait_families import FamilyTrace

HORIZON = 0.1  # s: the prediction horizon the targets are stated at
SUSTAIN = 1.0  # s
MISS = 10.0  # strides: an onset or re-lock that never comes
STOP_GRACE = 0.4  # s after the end of a walking bout before standing is scored
RELOCK_TOL = 0.05  # relative stride-frequency error at which the estimate is back
TARGETS = {"pred": 1.5, "onset": 2.0, "relock": 2.0, "f_err": 0.02, "idle": 0.0}


@dataclass
class Run:
    """One leg's samples: what the estimator returned."""

    qhat: np.ndarray
    qpred: np.ndarray
    w: np.ndarray
    omega: np.ndarray


# an estimator: (measured q of one leg, rate in Hz, leg, whether the hips alternate or
# move together at each sample: controller/bilateral.py) -> its samples
Runner = Callable[[np.ndarray, float, str, Sequence[int]], Run]


def law_params(params: Params) -> Params:
    """`params` with the evaluation's horizon and both hips assisted."""
    return apply_patch(params, {"assistance": {"horizon": HORIZON, "right": True, "left": True}})


def law_runner(params: Params) -> Runner:
    """Run the control law's JointLaw (transparency off: q_motor = q) sample by sample."""
    p = law_params(params)

    def run(q: np.ndarray, rate_hz: float, leg: str, hips: Sequence[int]) -> Run:
        pr = (
            p if rate_hz == p.control.rate_hz else apply_patch(p, {"control": {"rate_hz": rate_hz}})
        )
        law = JointLaw(pr, leg, hip=True)
        n = len(q)
        qhat, qpred, w, om = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        step = law.step
        for k, (x, verdict) in enumerate(zip(q.tolist(), hips, strict=True)):
            o = step(x, x, None, verdict)
            qhat[k], qpred[k], w[k], om[k] = o.qhat, o.qpred, o.w, o.omega
        return Run(qhat, qpred, w, om)

    return run


def hold_runner(q: np.ndarray, rate_hz: float, leg: str, hips: Sequence[int]) -> Run:
    """The baseline no estimator should lose to: the future angle predicted as the angle
    now (qpred = qhat = q), never assisting. It scores the prediction alone (the
    law's qpred is the oscillators' qhat(t + horizon) from the first sample of a start,
    before they have learnt the stride)."""
    zero = np.zeros(len(q))
    return Run(q.copy(), q.copy(), zero, zero)


@dataclass
class Scores:
    pred: float
    pred_steady: float
    assist: float
    onset: float
    relock: float
    f_err: float
    idle: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def score(self) -> float:
        """One number for selection (lower is better): each figure over its target
        (idle over 0.1°), the worst of onset and re-lock counted once each."""
        return (
            self.pred / TARGETS["pred"]
            + self.onset / TARGETS["onset"]
            + self.relock / TARGETS["relock"]
            + self.f_err / TARGETS["f_err"]
            + self.idle / 0.1
        )


def _sustained(ok: np.ndarray, k0: int, k1: int, hold: int) -> int | None:
    """First index in [k0, k1) from which `ok` holds for `hold` samples (or to k1)."""
    run = 0
    for k in range(k0, k1):
        if ok[k]:
            run += 1
            if run >= hold or k == k1 - 1:
                return k - run + 1
        else:
            run = 0
    return None


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(first, end) sample indices of each run of True in `mask`."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _bout(tr: FamilyTrace, t0: float) -> tuple[int, int]:
    """(first, end) sample indices of the walking bout that starts or runs at t0."""
    k0 = int(np.searchsorted(tr.t, t0))
    while k0 < len(tr.t) - 1 and not tr.walking[k0]:
        k0 += 1  # a start's first sample has not moved yet
    rest = np.nonzero(~tr.walking[k0:])[0]
    return k0, (k0 + int(rest[0]) if len(rest) else len(tr.t))


def idle_mask(tr: FamilyTrace) -> np.ndarray:
    """Not walking, and not within STOP_GRACE s of the end of a walking bout."""
    k = np.arange(len(tr.t))
    last_walk = np.maximum.accumulate(np.where(tr.walking, k, -(10**9)))
    return ~tr.walking & ((k - last_walk) > STOP_GRACE * tr.rate_hz)


def score_family(tr: FamilyTrace, runs: dict[str, Run], horizon: float = HORIZON) -> Scores:
    """The figures of `runs` (per leg) against `tr`'s ground truth, the prediction judged
    `horizon` s ahead (the horizon the estimator predicted at)."""
    rate = tr.rate_hz
    h = round(horizon * rate)
    hold = round(SUSTAIN * rate)
    e2 = we2 = w_sum = s2 = 0.0
    n_e = n_s = 0
    onset: list[float] = []
    relock: list[float] = []
    f_sq = 0.0
    n_f = 0
    idle = 0.0
    for leg in LEGS:
        r = runs[leg]
        q_true, ph = tr.q_true[leg], tr.phase[leg]
        err = r.qpred[:-h] - q_true[h:]
        m = tr.walking[:-h] & tr.walking[h:]
        e2 += float(np.sum(err[m] ** 2))
        n_e += int(m.sum())
        ms = tr.steady[:-h] & tr.steady[h:]
        s2 += float(np.sum(err[ms] ** 2))
        n_s += int(ms.sum())
        we2 += float(np.sum(r.w[:-h][m] * err[m] ** 2))
        w_sum += float(np.sum(r.w[:-h][m]))
        still = idle_mask(tr)
        if still.any():
            idle = max(idle, float(np.max(np.abs(r.w[still] * (r.qpred - r.qhat)[still]))))
        for t0 in tr.starts:
            k0, k1 = _bout(tr, t0)
            k = _sustained(r.w > 0.5, k0, k1, hold)
            onset.append(MISS if k is None else min(MISS, float(ph[k] - ph[k0])))
        f_est = r.omega / (2 * math.pi)
        for ts in tr.steps:
            k0, k1 = _bout(tr, ts)
            ok = (r.w > 0.5) & (np.abs(f_est / np.maximum(tr.freq, 1e-9) - 1.0) < RELOCK_TOL)
            k = _sustained(ok, k0, k1, hold)
            relock.append(MISS if k is None else min(MISS, float(ph[k] - ph[k0])))
        f, n = _frequency_error(tr, f_est)
        f_sq += f
        n_f += n
    return Scores(
        pred=math.degrees(math.sqrt(e2 / n_e)) if n_e else 0.0,
        pred_steady=math.degrees(math.sqrt(s2 / n_s)) if n_s else 0.0,
        assist=math.degrees(math.sqrt(we2 / w_sum)) if w_sum > 0 else 0.0,
        onset=max(onset) if onset else 0.0,
        relock=max(relock) if relock else 0.0,
        f_err=math.sqrt(f_sq / n_f) if n_f else 0.0,
        idle=math.degrees(idle),
    )


def _frequency_error(tr: FamilyTrace, f_est: np.ndarray) -> tuple[float, int]:
    """(sum of squares, samples) of f_est (Hz, per sample) minus the true stride
    frequency averaged over three strides (centred, within each steady run)."""
    f_sq, n_f = 0.0, 0
    for a, b in true_runs(tr.steady):
        win = max(1, round(3.0 / float(np.mean(tr.freq[a:b])) * tr.rate_hz))
        c = np.concatenate([[0.0], np.cumsum(tr.freq[a:b])])
        idx = np.arange(b - a)  # within the run: a window across a step would mix cadences
        i0 = np.maximum(idx - win // 2, 0)
        i1 = np.minimum(idx + win // 2 + 1, b - a)
        f_avg = (c[i1] - c[i0]) / (i1 - i0)
        f_sq += float(np.sum((f_est[a:b] - f_avg) ** 2))
        n_f += b - a
    return f_sq, n_f


def frequency_floor(tr: FamilyTrace, strides: Sequence[float] = (1.0, 2.0, 3.0)) -> float:
    """f_err (Hz) of an estimator that knew every past stride exactly: the true stride
    frequency averaged over the last `strides` strides, the best of them. What stride-to-
    stride variability leaves to any causal estimator (it cannot know the next stride,
    which the centred three-stride truth includes)."""
    f = tr.freq
    if not (f > 0).any():
        return 0.0  # no walking: no cadence to estimate
    c = np.concatenate([[0.0], np.cumsum(f)])
    k = np.arange(len(f))
    best = math.inf
    for s in strides:
        win = max(1, round(s / float(np.mean(f[f > 0])) * tr.rate_hz))
        i0 = np.maximum(k - win + 1, 0)
        f_sq, n_f = _frequency_error(tr, (c[k + 1] - c[i0]) / (k + 1 - i0))
        if n_f:
            best = min(best, math.sqrt(f_sq / n_f))
    return best if best < math.inf else 0.0


def run_legs(runner: Runner, tr: FamilyTrace) -> dict[str, Run]:
    """Both legs of `tr` through `runner`, told whether the hips alternate or move
    together as the loop's ControlLaw tells them."""
    hips = alternation(tr.q["right"], tr.q["left"], 1.0 / tr.rate_hz)
    return {leg: runner(tr.q[leg], tr.rate_hz, leg, hips) for leg in LEGS}


def evaluate_family(runner: Runner, tr: FamilyTrace) -> Scores:
    return score_family(tr, run_legs(runner, tr))


def worst(scores: Sequence[Scores]) -> Scores:
    """The worst of every figure over the families."""
    return Scores(**{k: max(getattr(s, k) for s in scores) for k in Scores.__dataclass_fields__})


def evaluate_params(params: Params, name: str, seed: int = 0, rate_hz: float = 1000.0) -> Scores:
    """`params` through the control law on family `name` (a top-level function, so that
    a process pool can run it)."""
    from controller.sim.gait_families import family

    return evaluate_family(law_runner(params), family(name, seed, rate_hz))


# --- a freeze: both legs stop dead mid-stride (freezing of gait, a stumble caught) ---

FREEZE_S = 2.0  # s for which the legs are held


@dataclass
class Withdrawal:
    """How an estimator lets go of a leg that stops dead (worse leg)."""

    half: float  # s from the freeze until w_A < 0.5
    off: float  # s until w_A < 0.1 (FREEZE_S: not within the hold)
    pushed: float  # deg: the largest assistance w_A (qpred - qhat) from STOP_GRACE on


def frozen(tr: FamilyTrace, k_f: int, hold: float = FREEZE_S) -> dict[str, np.ndarray]:
    """Both legs of `tr` up to the end of a freeze: from sample `k_f` each leg holds the
    angle it had then for `hold` s, with the family's own sensor noise on top (what
    was measured minus the truth, so quantisation and spikes stay the family's)."""
    n = round(hold * tr.rate_hz)
    if not 0 <= k_f <= len(tr.t) - n:
        raise ValueError(f"a freeze of {hold} s at sample {k_f} does not fit the family")
    out = {}
    for leg in LEGS:
        q = tr.q[leg][: k_f + n].copy()
        noise = q[k_f:] - tr.q_true[leg][k_f : k_f + n]
        q[k_f:] = tr.q_true[leg][k_f] + noise
        out[leg] = q
    return out


def freeze_points(tr: FamilyTrace, phases: int, hold: float = FREEZE_S) -> list[int]:
    """Samples at `phases` evenly spaced phases of one stride in the middle of the
    family's first steady run (the right leg's phase), each leaving room for `hold`."""
    runs = [(a, b) for a, b in true_runs(tr.steady) if b - a > tr.rate_hz]
    if not runs:
        raise ValueError(f"family {tr.name!r} has no steady walking to freeze in")
    a, b = runs[0]
    ph = tr.phase["right"]
    base = math.floor(ph[(a + b) // 2])
    targets = base + np.arange(phases) / phases
    ks = np.searchsorted(ph[a:b], targets) + a
    n = round(hold * tr.rate_hz)
    return [int(k) for k in ks if k < b and k <= len(tr.t) - n]


def frozen_runs(runner: Runner, tr: FamilyTrace, k_f: int) -> dict[str, Run]:
    """Both legs of `tr` frozen at sample `k_f` for FREEZE_S (frozen()), through
    `runner` as the loop would run them (the hips' verdict from the held angles)."""
    q = frozen(tr, k_f)
    hips = alternation(q["right"], q["left"], 1.0 / tr.rate_hz)
    return {leg: runner(q[leg], tr.rate_hz, leg, hips) for leg in LEGS}


def freeze_withdrawal(runner: Runner, tr: FamilyTrace, k_f: int) -> Withdrawal:
    """How `runner` lets go of both legs of `tr` frozen at sample `k_f` (frozen_runs)."""
    return withdrawal(frozen_runs(runner, tr, k_f), k_f, tr.rate_hz)


def withdrawal(runs: dict[str, Run], k_f: int, rate_hz: float) -> Withdrawal:
    """The figures of `runs` of legs frozen from sample `k_f` (frozen_runs)."""
    grace = round(STOP_GRACE * rate_hz)
    half = off = pushed = 0.0
    for r in runs.values():
        w = r.w[k_f:]
        pos = np.abs(w * (r.qpred - r.qhat)[k_f:])
        half = max(half, _first_below(w, 0.5, rate_hz))
        off = max(off, _first_below(w, 0.1, rate_hz))
        pushed = max(pushed, math.degrees(float(np.max(pos[grace:]))))
    return Withdrawal(half, off, pushed)


def _first_below(w: np.ndarray, limit: float, rate_hz: float) -> float:
    """s until `w` first falls below `limit` (FREEZE_S if it never does)."""
    below = np.flatnonzero(w < limit)
    return float(below[0]) / rate_hz if len(below) else FREEZE_S
