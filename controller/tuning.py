"""The paper's tuning procedure as a tool: learning gains and bounds on synthetic gait.

A *suite* of synthetic trials (controller/sim/gait.py) covers what the assistance must cope
with: starts at 0.4-1.8 m/s, speed steps up and down, stops and a restart, an
asymmetric gait, and starts from an initial ω at half and at twice the true stride
frequency. Every candidate parameter set runs every trial on both legs, all at once:
one BatchPool row per (candidate, trial, leg), time stepped in a Python loop, the
figures of merit accumulated online (nothing of size batch x samples is stored).

Figures per candidate (means over the rows they apply to):
- onset:       strides from the walking start until w_A > 0.5 holds for `sustain` s
               (strides counted with the gait's own stride phase); a missed onset
               counts as ONSET_MISS strides. Also the worst row.
- rms_pred:    RMS of qpred(t) - q(t + horizon) in steady walking, deg.
- assist_err:  the same error weighted by w_A over all walking (assisting with a bad
               prediction is what hurts the user), deg.
- f_err:       |mean ω / mean true ω - 1| in steady walking, %.
- standing:    RMS of the applied assistance torque w_A * tau_A while standing still,
               over its RMS in steady walking (worst row).
- recovery:    strides after a speed step until ω (low-passed, 1 s) is within 2 % of
               the true ω (low-passed alike) and w_A > 0.5 from then on (window of
               RECOVERY_WINDOW strides; never back counts the whole window).

Score (lower is better; weights chosen so that one stride of onset, one degree of
prediction error and a 4 % standing ratio weigh about the same):

    score = onset + 2 * max(0, onset_worst - 2) + rms_pred + 0.5 * assist_err
            + 0.25 * f_err + 25 * standing + 0.5 * recovery
"""

from __future__ import annotations

import math
import multiprocessing
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, as_completed, wait
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.config import Params, apply_patch
from controller.oscillator_batch import BatchParams, BatchPool
from controller.sim.gait import GaitSpec, Segment, stride_frequency, synthesize

ONSET_MISS = 10.0
RECOVERY_WINDOW = 10.0  # strides
SUSTAIN = 1.0  # s, as metrics.sustained_onset
LEGS = ("right", "left")
PROGRESS_SAMPLES = 1000  # samples between two calls of evaluate's `on_samples`

# name -> (section, key, low, high, kind); kind "log" | "lin" | "int"
SEARCH_SPACE: dict[str, tuple[str, str, float, float, str]] = {
    "k_phi": ("oscillator", "k_phi", 10.0, 120.0, "log"),
    "k_omega": ("oscillator", "k_omega", 10.0, 200.0, "log"),
    "k_alpha": ("oscillator", "k_alpha", 0.5, 6.0, "log"),
    "n": ("oscillator", "n", 2, 6, "int"),
    "omega_init": ("oscillator", "omega_init", 4.0, 7.0, "lin"),
    "omega_min": ("oscillator", "omega_min", 1.9, 3.2, "lin"),
    "omega_max": ("oscillator", "omega_max", 7.5, 10.0, "lin"),
    "p_filter_tau": ("oscillator", "p_filter_tau", 0.1, 0.5, "log"),
    "p_attack_tau": ("oscillator", "p_attack_tau", 0.02, 0.5, "log"),
    "boost_gain": ("oscillator", "boost_gain", 1.0, 5.0, "lin"),
    "boost_p": ("oscillator", "boost_p", 0.03, 0.3, "log"),
    "activity_tau": ("oscillator", "activity_tau", 0.12, 0.6, "log"),
    "standing_speed": ("oscillator", "standing_speed", 0.08, 0.3, "log"),
    "gate_tau": ("oscillator", "gate_tau", 0.05, 0.3, "log"),
    "stop_tau": ("oscillator", "stop_tau", 0.04, 0.15, "log"),
    "start_gain": ("oscillator", "start_gain", 1.0, 4.0, "lin"),
    "start_strides": ("oscillator", "start_strides", 0.5, 4.0, "log"),
    "p_release_strides": ("oscillator", "p_release_strides", 0.08, 0.4, "log"),
    "w_amplitude_ref": ("oscillator", "w_amplitude_ref", 0.15, 0.5, "log"),
    "p_max": ("assistance", "p_max", 0.03, 0.07, "lin"),
    "epsilon": ("assistance", "epsilon", 0.005, 0.02, "log"),
}


@dataclass(frozen=True)
class Trial:
    name: str
    spec: GaitSpec
    onset_after: float | None = None  # the walking start whose onset is scored
    omega_factor: float | None = None  # start at this x the true ω (else the candidate's)
    speed_step: float | None = None  # time of the speed step whose recovery is scored


def default_suite(duration: float = 20.0, seed: int = 0, quick: bool = False) -> list[Trial]:
    """The trials every candidate runs (all of the same `duration`, s)."""
    d = duration
    walk = d - 0.5
    trials: list[Trial] = []
    speeds = (0.4, 1.0, 1.8) if quick else (0.4, 0.7, 1.0, 1.4, 1.8)
    for k, v in enumerate(speeds):
        spec = GaitSpec((Segment(0.5, 0.0), Segment(walk, v)), seed=seed + k)
        trials.append(Trial(f"start {v:.1f} m/s", spec, onset_after=0.5))
    steps = ((0.6, 1.5), (1.6, 0.8)) if not quick else ((0.6, 1.5),)
    for k, (v1, v2) in enumerate(steps):
        spec = GaitSpec(
            (Segment(0.5, 0.0), Segment(walk / 2, v1), Segment(walk / 2, v2)), seed=seed + 10 + k
        )
        trials.append(Trial(f"step {v1:.1f}->{v2:.1f}", spec, 0.5, speed_step=0.5 + walk / 2))
    w1, st = 0.4 * walk, 0.2 * walk
    spec = GaitSpec(
        (Segment(0.5, 0.0), Segment(w1, 1.0), Segment(st, 0.0), Segment(walk - w1 - st, 1.2)),
        seed=seed + 20,
    )
    trials.append(Trial("stop-go", spec, onset_after=0.5 + w1 + st))
    spec = GaitSpec((Segment(0.5, 0.0), Segment(0.6 * walk, 1.4), Segment(0.4 * walk, 0.0)),
                    seed=seed + 21)  # fmt: skip
    trials.append(Trial("stop 1.4", spec))
    if not quick:
        spec = GaitSpec(
            (Segment(0.5, 0.0), Segment(0.55 * walk, 0.8), Segment(0.45 * walk, 0.0)),
            seed=seed + 22,
        )
        trials.append(Trial("stop 0.8", spec))
    if not quick:
        spec = GaitSpec((Segment(0.5, 0.0), Segment(walk, 0.9)), asymmetry=0.2, seed=seed + 30)
        trials.append(Trial("asymmetric", spec, onset_after=0.5))
    for k, factor in enumerate((0.5, 2.0)):
        spec = GaitSpec((Segment(0.5, 0.0), Segment(walk, 1.0)), seed=seed + 40 + k)
        trials.append(Trial(f"omega0 x{factor:g}", spec, onset_after=0.5, omega_factor=factor))
    return trials


@dataclass
class Figures:
    onset: float
    onset_worst: float
    rms_pred: float
    assist_err: float
    f_err: float
    standing: float
    recovery: float
    score: float = field(init=False)

    def __post_init__(self) -> None:
        self.score = score(self)

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


def score(f: Figures) -> float:
    return (
        f.onset
        + 2.0 * max(0.0, f.onset_worst - 2.0)
        + f.rms_pred
        + 0.5 * f.assist_err
        + 0.25 * f.f_err
        + 25.0 * f.standing
        + 0.5 * f.recovery
    )


@dataclass
class _Tracks:
    """Synthetic gait of the suite, one row per (trial, leg), sampled at the rate."""

    q: np.ndarray
    phase: np.ndarray
    omega_true: np.ndarray
    steady: np.ndarray
    standing: np.ndarray
    walking: np.ndarray
    onset_after: np.ndarray  # s (inf: not scored)
    onset_phase0: np.ndarray
    omega_factor: np.ndarray  # nan: the candidate's own omega_init
    omega_start: np.ndarray  # true ω at the walking start
    step_t: np.ndarray  # s (inf: none)
    step_phase0: np.ndarray
    t: np.ndarray


def _tracks(suite: Sequence[Trial], rate_hz: float, settle: float) -> _Tracks:
    rows: dict[str, list[Any]] = {k: [] for k in _Tracks.__dataclass_fields__ if k != "t"}
    lengths = {round(tr.spec.duration * rate_hz) for tr in suite}
    if len(lengths) != 1:
        raise ValueError("all trials of a suite must have the same duration")
    t = np.array([])
    for trial in suite:
        g = synthesize(trial.spec, rate_hz)
        t = g.t
        changing = np.ones(len(t), dtype=bool)
        changing[1:] = (np.abs(np.diff(g.speed)) > 1e-12) | ~g.walking[1:]
        last_change = np.maximum.accumulate(np.where(changing, t, -np.inf))
        steady = g.walking & (t - last_change >= settle)
        for leg in LEGS:
            ph = g.phase[leg]
            rows["q"].append(g.q[leg])
            rows["phase"].append(ph)
            rows["omega_true"].append(2 * np.pi * g.freq)
            rows["steady"].append(steady)
            rows["standing"].append(g.freq == 0.0)
            rows["walking"].append(g.freq > 0.0)
            oa = trial.onset_after if trial.onset_after is not None else math.inf
            ka = min(int(np.searchsorted(t, oa)), len(t) - 1)
            rows["onset_after"].append(oa)
            rows["onset_phase0"].append(ph[ka])
            rows["omega_factor"].append(trial.omega_factor or math.nan)
            v0 = next((s.speed for s in trial.spec.segments if s.speed > 0), 1.0)
            rows["omega_start"].append(2 * math.pi * stride_frequency(v0))
            st = trial.speed_step if trial.speed_step is not None else math.inf
            rows["step_t"].append(st)
            rows["step_phase0"].append(ph[min(int(np.searchsorted(t, st)), len(t) - 1)])
    return _Tracks(**{k: np.array(v) for k, v in rows.items()}, t=t)


def evaluate(
    candidates: Sequence[Params],
    suite: Sequence[Trial],
    rate_hz: float | None = None,
    settle: float | None = None,
    on_samples: Callable[[int], None] | None = None,
) -> list[Figures]:
    """Run every candidate on every trial and leg at once; figures per candidate.

    Steady walking starts `settle` s (default min(6 s, 0.4 x the trial duration))
    after the last change of speed or of the walking envelope. on_samples(count) is
    called as the samples of the trials are stepped through (a progress bar's).
    """
    rate = rate_hz or candidates[0].control.rate_hz
    if settle is None:
        settle = min(6.0, 0.4 * suite[0].spec.duration)
    dt = 1.0 / rate
    tk = _tracks(suite, rate, settle)
    n_tl = tk.q.shape[0]
    n_c = len(candidates)
    tl = np.tile(np.arange(n_tl), n_c)  # row -> (trial, leg) track
    cand = np.repeat(np.arange(n_c), n_tl)  # row -> candidate
    rows = []
    for c, params in enumerate(candidates):
        for r in range(n_tl):
            o = params.oscillator
            if not math.isnan(tk.omega_factor[r]):
                o = o.model_copy(update={"omega_init": tk.omega_factor[r] * tk.omega_start[r]})
            rows.append(o)
        del c
    pool = BatchPool(BatchParams.from_params(rows), dt)
    a = [p.assistance for p in candidates]
    horizon = np.array([x.horizon for x in a])[cand]
    k_a = np.array([x.k_a for x in a])[cand]
    p_max = np.array([x.p_max for x in a])[cand]
    eps = np.array([x.epsilon for x in a])[cand]
    h_steps = np.round(horizon / dt).astype(np.int64)
    b = len(rows)
    n_t = len(tk.t)
    q_all = tk.q
    # accumulators
    cand_t = np.full(b, np.nan)
    cand_ph = np.full(b, np.nan)
    onset_ph = np.full(b, np.nan)
    e2 = np.zeros(b)
    n_e = np.zeros(b)
    we2 = np.zeros(b)
    w_sum = np.zeros(b)
    om_sum = np.zeros(b)
    om_true_sum = np.zeros(b)
    stand_sq = np.zeros(b)
    n_stand = np.zeros(b)
    walk_sq = np.zeros(b)
    n_walk = np.zeros(b)
    a_lp = dt / 1.0
    om_lp = pool.omega.copy()
    om_true_lp = tk.omega_start[tl].copy()
    last_bad = np.full(b, np.nan)
    in_rec = np.zeros(b, dtype=bool)
    rec_end_ph = tk.step_phase0[tl] + RECOVERY_WINDOW
    onset_after = tk.onset_after[tl]
    step_t = tk.step_t[tl]
    for k in range(n_t):
        if on_samples is not None and k % PROGRESS_SAMPLES == PROGRESS_SAMPLES - 1:
            on_samples(PROGRESS_SAMPLES)
        t = tk.t[k]
        q = q_all[tl, k]
        qhat, qpred, _p, p_w, g = pool.step(q, horizon)
        w = 0.5 * (1.0 - np.tanh((p_w - p_max) / eps)) * g
        ph = tk.phase[tl, k]
        # onset (after the scored walking start)
        above = (w > 0.5) & (t >= onset_after)
        cand_t = np.where(above, np.where(np.isnan(cand_t), t, cand_t), np.nan)
        cand_ph = np.where(above, np.where(np.isnan(cand_ph), ph, cand_ph), np.nan)
        confirm = np.isnan(onset_ph) & (t - cand_t >= SUSTAIN)
        onset_ph = np.where(confirm, cand_ph, onset_ph)
        # prediction against the angle one horizon later
        kh = k + h_steps
        valid = kh < n_t
        q_later = q_all[tl, np.minimum(kh, n_t - 1)]
        err = np.where(valid, qpred - q_later, 0.0)
        steady = tk.steady[tl, k] & valid
        e2 += np.where(steady, err * err, 0.0)
        n_e += steady
        walking = tk.walking[tl, k] & valid
        we2 += np.where(walking, w * err * err, 0.0)
        w_sum += np.where(walking, w, 0.0)
        om_sum += np.where(steady, pool.omega, 0.0)
        om_true_sum += np.where(steady, tk.omega_true[tl, k], 0.0)
        tau_a = w * k_a * (qpred - qhat)
        standing = tk.standing[tl, k]
        stand_sq += np.where(standing, tau_a * tau_a, 0.0)
        n_stand += standing
        walk_sq += np.where(tk.steady[tl, k], tau_a * tau_a, 0.0)
        n_walk += tk.steady[tl, k]
        # recovery after a speed step
        om_lp += a_lp * (pool.omega - om_lp)
        om_true_lp += a_lp * (np.where(tk.walking[tl, k], tk.omega_true[tl, k], om_true_lp) -
                              om_true_lp)  # fmt: skip
        in_rec = (t >= step_t) & (ph <= rec_end_ph)
        bad = (np.abs(om_lp / om_true_lp - 1.0) > 0.02) | (w <= 0.5)
        last_bad = np.where(in_rec & bad, ph, last_bad)
    # an onset candidate that held to the end counts (as metrics.sustained_onset)
    onset_ph = np.where(np.isnan(onset_ph), cand_ph, onset_ph)
    return _figures(tk, tl, cand, n_c, onset_ph, e2, n_e, we2, w_sum, om_sum, om_true_sum,
                    stand_sq, n_stand, walk_sq, n_walk, last_bad)  # fmt: skip


def _figures(tk, tl, cand, n_c, onset_ph, e2, n_e, we2, w_sum, om_sum, om_true_sum,
             stand_sq, n_stand, walk_sq, n_walk, last_bad) -> list[Figures]:  # fmt: skip
    scored = np.isfinite(tk.onset_after[tl])
    strides = np.where(np.isnan(onset_ph), ONSET_MISS, onset_ph - tk.onset_phase0[tl])
    strides = np.minimum(strides, ONSET_MISS)
    rms = np.degrees(np.sqrt(e2 / np.maximum(n_e, 1)))
    aerr = np.degrees(np.sqrt(we2 / np.maximum(w_sum, 1e-9)))
    ferr = 100 * np.abs(om_sum / np.maximum(om_true_sum, 1e-12) - 1.0)
    has_steady = n_e > 0
    ratio = np.sqrt(stand_sq / np.maximum(n_stand, 1)) / np.maximum(
        np.sqrt(walk_sq / np.maximum(n_walk, 1)), 1e-12
    )
    has_stand = (n_stand > 0) & (n_walk > 0)
    stepped = np.isfinite(tk.step_t[tl])
    rec = np.where(np.isnan(last_bad), 0.0, last_bad - tk.step_phase0[tl])
    out = []
    for c in range(n_c):
        m = cand == c
        ms = m & scored
        st = m & has_steady
        out.append(
            Figures(
                onset=float(np.mean(strides[ms])) if ms.any() else 0.0,
                onset_worst=float(np.max(strides[ms])) if ms.any() else 0.0,
                rms_pred=float(np.mean(rms[st])) if st.any() else 0.0,
                assist_err=float(np.mean(aerr[m])),
                f_err=float(np.mean(ferr[st])) if st.any() else 0.0,
                standing=float(np.max(ratio[m & has_stand])) if (m & has_stand).any() else 0.0,
                recovery=float(np.mean(rec[m & stepped])) if (m & stepped).any() else 0.0,
            )
        )
    return out


# ---- search ----


def values_of(params: Params) -> dict[str, float]:
    return {
        name: getattr(getattr(params, sec), key) for name, (sec, key, *_) in SEARCH_SPACE.items()
    }


def with_values(params: Params, values: dict[str, float]) -> Params:
    patch: dict[str, dict[str, Any]] = {}
    for name, v in values.items():
        sec, key, _lo, _hi, kind = SEARCH_SPACE[name]
        patch.setdefault(sec, {})[key] = round(v) if kind == "int" else float(v)
    return apply_patch(params, patch)


def _to_unit(name: str, v: float) -> float:
    _, _, lo, hi, kind = SEARCH_SPACE[name]
    if kind == "log":
        return (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo))
    return (v - lo) / (hi - lo)


def _from_unit(name: str, u: float) -> float:
    _, _, lo, hi, kind = SEARCH_SPACE[name]
    u = min(max(u, 0.0), 1.0)
    if kind == "log":
        return math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
    if kind == "int":
        return float(round(lo + u * (hi - lo)))
    return lo + u * (hi - lo)


def _valid(params: Params, values: dict[str, float]) -> Params | None:
    try:
        return with_values(params, values)
    except ValueError:  # ConfigError: e.g. omega_init outside what the model accepts
        return None


@dataclass
class Result:
    params: Params
    figures: Figures
    values: dict[str, float]


def chunk_sizes(count: int, chunk: int, jobs: int) -> list[int]:
    """How `count` candidates are split into batches: at most `chunk` each, and at
    least `jobs` batches (when there are that many candidates) so that every process
    has one."""
    per = min(chunk, max(1, -(-count // max(1, jobs))))
    return [min(per, count - i) for i in range(0, count, per)]


_worker_samples: Any = None  # a worker process's shared progress counter


def _init_worker(counter: Any) -> None:
    global _worker_samples
    _worker_samples = counter


def _tick(count: int) -> None:
    with _worker_samples.get_lock():
        _worker_samples.value += count


def _evaluate_in_worker(batch: list[Params], suite: list[Trial]) -> list[Figures]:
    return evaluate(batch, suite, on_samples=_tick if _worker_samples is not None else None)


class _Parallel:
    """A process pool that evaluates batches and reports the samples its workers step
    through (a shared counter, polled while waiting) as the serial evaluate would."""

    def __init__(self, jobs: int, on_samples: Callable[[int], None] | None) -> None:
        self.counter = multiprocessing.Value("q", 0)
        self.seen = 0
        self.on_samples = on_samples
        self.pool = ProcessPoolExecutor(jobs, initializer=_init_worker, initargs=(self.counter,))

    def evaluate(self, batches: list[list[Params]], suite: list[Trial]) -> list[Figures]:
        futures: list[Future[list[Figures]]] = [
            self.pool.submit(_evaluate_in_worker, b, suite) for b in batches
        ]
        pending = set(futures)
        while pending:
            _done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            self._report()
        self._report()
        return [f for fut in futures for f in fut.result()]

    def _report(self) -> None:
        now = self.counter.value
        if self.on_samples is not None and now > self.seen:
            self.on_samples(now - self.seen)
        self.seen = now

    def close(self) -> None:
        self.pool.shutdown(cancel_futures=True)


def search(
    start: Params,
    candidates: int = 200,
    generations: int = 3,
    seed: int = 0,
    suite: Sequence[Trial] | None = None,
    names: Sequence[str] | None = None,
    chunk: int = 400,
    progress: Callable[[str], None] | None = None,
    on_samples: Callable[[int], None] | None = None,
    jobs: int = 1,
) -> list[Result]:
    """Random search then refinement around the best; every result, best first.

    Generation 0: the start point, half the candidates as small Gaussian steps around
    it (σ = 0.08 of each range, in the unit cube; log scale for gains), the other half
    uniform over the search space. Later generations: Gaussian steps (σ = 0.08/g)
    around the best eighth so far. `candidates` per generation; deterministic for a
    seed. With jobs > 1 the batches of a generation (chunk_sizes) are evaluated in
    that many processes; the candidates are drawn in this process alone, and every
    row of a batch is independent of the others, so the results are those of jobs = 1.
    """
    if jobs < 1:
        raise ValueError("jobs must be >= 1")
    parallel = _Parallel(jobs, on_samples) if jobs > 1 else None
    try:
        return _search(start, candidates, generations, seed, suite, names, chunk, progress,
                       on_samples, jobs, parallel)  # fmt: skip
    finally:
        if parallel is not None:
            parallel.close()


def _search(
    start: Params,
    candidates: int,
    generations: int,
    seed: int,
    suite: Sequence[Trial] | None,
    names: Sequence[str] | None,
    chunk: int,
    progress: Callable[[str], None] | None,
    on_samples: Callable[[int], None] | None,
    jobs: int,
    parallel: _Parallel | None,
) -> list[Result]:
    suite = list(suite) if suite is not None else default_suite()
    names = list(names) if names is not None else list(SEARCH_SPACE)
    rng = np.random.default_rng(seed)
    say = progress or (lambda msg: print(f"tune: {msg}", file=sys.stderr, flush=True))
    results: list[Result] = []
    start_values = values_of(start)
    for gen in range(generations):
        batch: list[tuple[Params, dict[str, float]]] = []
        if gen == 0:
            batch.append((start, start_values))
        elite = sorted(results, key=lambda r: r.figures.score)[: max(2, candidates // 8)]
        sigma = 0.08 / max(gen, 1)
        tries = 0
        while len(batch) < candidates and tries < 50 * candidates:
            tries += 1
            if gen == 0 and len(batch) % 2 == 1:
                vals = {nm: _from_unit(nm, rng.uniform()) for nm in names}
            else:
                base = start_values if gen == 0 else elite[int(rng.integers(len(elite)))].values
                vals = {nm: _from_unit(nm, _to_unit(nm, base[nm]) + rng.normal(0, sigma))
                        for nm in names}  # fmt: skip
            full = start_values | vals
            p = _valid(start, full)
            if p is not None:
                batch.append((p, full))
        figs: list[Figures] = []
        cut = 0
        batches = []
        for size in chunk_sizes(len(batch), chunk, jobs):
            batches.append([p for p, _ in batch[cut : cut + size]])
            cut += size
        if parallel is not None:
            figs = parallel.evaluate(batches, suite)
        else:
            for b in batches:
                figs += evaluate(b, suite, on_samples=on_samples)
        results += [Result(p, f, v) for (p, v), f in zip(batch, figs, strict=True)]
        best = min(results, key=lambda r: r.figures.score)
        f = best.figures
        say(
            f"generation {gen + 1}/{generations}: {len(batch)} candidates, best score "
            f"{f.score:.3f} (onset {f.onset:.2f}/{f.onset_worst:.2f} strides, pred "
            f"{f.rms_pred:.2f} deg, f {f.f_err:.2f} %, standing {f.standing:.3f}, "
            f"recovery {f.recovery:.2f} strides)"
        )
    return sorted(results, key=lambda r: r.figures.score)


def tuned_sections(params: Params, names: Sequence[str] | None = None) -> dict[str, Any]:
    """The config sections the tuner touches, as a TOML-ready dict."""
    names = list(names) if names is not None else list(SEARCH_SPACE)
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        sec, key, *_ = SEARCH_SPACE[name]
        v = getattr(getattr(params, sec), key)
        out.setdefault(sec, {})[key] = v if isinstance(v, int) else float(f"{v:.4g}")
    return out


# ---- the normalised variant: its five parameters on the gait families ----

# name -> (low, high, log scale); the keys of [oscillator]
NORMALISED_SPACE: dict[str, tuple[float, float, bool]] = {
    "lock_strides": (1.5, 4.0, True),
    "shape_strides": (1.0, 5.0, True),
    "periodicity_max": (0.25, 0.6, False),
    "amplitude_min": (0.03, 0.1, True),
    "meas_noise": (0.005, 0.04, True),
}


def normalised_candidates(start: Params, count: int, seed: int) -> list[Params]:
    """The start and count - 1 seeded uniform draws of NORMALISED_SPACE."""
    rng = np.random.default_rng(seed)
    out = [start]
    for _ in range(count - 1):
        vals = {}
        for name, (lo, hi, log) in NORMALISED_SPACE.items():
            u = float(rng.uniform())
            vals[name] = (
                math.exp(math.log(lo) + u * math.log(hi / lo)) if log else lo + u * (hi - lo)
            )
        out.append(apply_patch(start, {"oscillator": vals}))
    return out


@dataclass
class FamilyResult:
    params: Params
    scores: dict[str, Any]  # family -> controller.gait_eval.Scores
    total: float  # the sum of Scores.score over the families (lower is better)


def search_normalised(
    start: Params,
    candidates: int,
    seed: int,
    families: Sequence[str],
    jobs: int = 1,
    on_done: Callable[[int], None] | None = None,
) -> list[FamilyResult]:
    """Every candidate on every family (controller/gait_eval.py through the control
    law, scalar), in `jobs` processes; best (lowest summed score) first. on_done(1) per
    (candidate, family) evaluated. Each evaluation is a function of its inputs alone:
    any jobs gives the same results."""
    from controller.gait_eval import evaluate_params

    cands = normalised_candidates(start, candidates, seed)
    tasks = [(c, f) for c in range(len(cands)) for f in families]
    got: dict[tuple[int, str], Any] = {}
    if jobs > 1:
        with ProcessPoolExecutor(jobs) as ex:
            futs = {ex.submit(evaluate_params, cands[c], f, seed): (c, f) for c, f in tasks}
            for fut in as_completed(futs):
                got[futs[fut]] = fut.result()
                if on_done is not None:
                    on_done(1)
    else:
        for c, f in tasks:
            got[(c, f)] = evaluate_params(cands[c], f, seed)
            if on_done is not None:
                on_done(1)
    out = []
    for c, p in enumerate(cands):
        scores = {f: got[(c, f)] for f in families}
        out.append(FamilyResult(p, scores, sum(s.score() for s in scores.values())))
    return sorted(out, key=lambda r: r.total)


def normalised_sections(params: Params) -> dict[str, Any]:
    """The normalised variant's tuned keys (three significant figures) and the variant
    itself, TOML-ready: the file selects what it was tuned for."""
    o = params.oscillator
    body: dict[str, Any] = {"variant": "normalised"}
    body |= {k: float(f"{getattr(o, k):.3g}") for k in NORMALISED_SPACE}
    return {"oscillator": body}
