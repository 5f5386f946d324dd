"""Per-subject optimisation of the assistance, in the loop (docs/optimise.md).

Bayesian optimisation (optuna's samplers) over a box the clinician sets per parameter
(K_A, Δt, optionally p_max and K_T), inside hard safety bounds that are the config's own
pydantic fields (read from the fields: one owner for the numbers). One run is one
continuous walk: for each candidate the run

1. applies it through the loop's single parameter path (`update_params`, the same path
   and change log as a slider, source "optimise"),
2. waits until the estimator has locked (w_A >= 0.5 on every assisted leg),
3. lets `settle_strides` strides pass, then measures the cost over `measure_strides`,
4. tells the sampler and asks for the next candidate.

The first evaluation is the starting parameters themselves (the `default_cost`); the
budget counts the candidates after it. If the starting point lies in the box the
sampler learns from it too.

Safe by construction: no candidate outside the box reaches the loop (`Box.check`
raises, whoever proposed it, optuna included); a fault, an e-stop, the subject stopping
(no gait lock), or an abort ends the run at once and puts back the starting values of
the optimised keys with one update through the same path: the loop takes it at the
top of its next cycle. Assistance that the loop switched off on a fault stays off: a
restore never switches anything on.

The run is a state machine stepped once per control cycle (`OptimiseRun.step`) with
the cycle's telemetry row and the loop's mode; it touches the loop only through
controller/interface.py's ControlInterface. The costs (`COSTS`):

- metabolic (simulator, the default): the simulated user's metabolic proxy (W, mean of
  the legs), controller/measures.py's metabolic_proxy of the hip's positive and
  negative work;
- positive_work (simulator): the user's positive hip work per stride (J, mean of legs);
- interaction (any device): the interaction effort the device can compute without a
  cuff sensor, the RMS of the transparency torque tau_T = K_T (q - q_M) + ... (Nm
  motor side, mean of the legs): how hard the user pushes the link across the play;
- rating (any device): a clinician's rating supplied from outside (`submit_rating`),
  lower is better; the run waits for it after each measurement.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import annotated_types
import numpy as np

from controller.config import ConfigError, Params
from controller.interface import ControlInterface
from controller.measures import hip_work, metabolic_proxy, rms, strides

log = logging.getLogger("exoassist.optimise")

Cost = Literal["metabolic", "positive_work", "interaction", "rating"]
COSTS: tuple[Cost, ...] = ("metabolic", "positive_work", "interaction", "rating")
SIM_COSTS = ("metabolic", "positive_work")
COST_UNITS = {"metabolic": "W", "positive_work": "J", "interaction": "Nm", "rating": ""}
Sampler = Literal["gp", "tpe", "random"]
SAMPLERS: tuple[Sampler, ...] = ("gp", "tpe", "random")


def gp_available() -> bool:
    """Whether optuna's GPSampler can run here: torch and scipy, the `gp` extra."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("torch", "scipy"))


def default_sampler() -> Sampler:
    """GP where the `gp` extra is installed (it met the bench's targets), else TPE."""
    return "gp" if gp_available() else "tpe"


SOURCE = "optimise"

# The keys a box may hold: the assistance's gains and, optionally, the transparency's
OPTIMISABLE = ("assistance.k_a", "assistance.horizon", "assistance.p_max", "transparency.k_t")
# The box of a run that names none: K_A up to three times its default, Δt up to 0.35 s
# (beyond that the prediction runs past the next gait event; docs/optimise.md)
DEFAULT_BOX: dict[str, tuple[float, float]] = {
    "assistance.k_a": (0.1, 1.5),
    "assistance.horizon": (0.0, 0.35),
}
LOCK_W = 0.5  # w_A at or above this on every assisted leg: the estimator has locked
LOCK_HOLD_STRIDES = 1.0
# the walk's first lock: the oscillators are still learning the subject's frequency and
# w_A comes and goes for a few strides
FIRST_LOCK_STRIDES = 4.0
SPEED_TAU_S = 0.5  # low-pass of the hip's speed for "the subject walks"
# the hip angle's slow mean and mean deviation, for counting strides from the angle
# itself (LockStats.omega_ratio): a few strides long, so that one stride barely moves it
CADENCE_TAU_S = 2.0
CADENCE_HYSTERESIS = 0.5  # x the mean deviation: a crossing must pass this far each way
# The candidates re-checked lie at least this share of the box apart in some gain: a
# search that has converged on the lock's edge measures many near-copies of one setting,
# and they hold or lose the lock together (three within 1 % of K_A's range all lost it
# when switched on anew, bench/RESULTS.md), so a second copy re-checks nothing new
CHECK_SPREAD = 0.05


class RunStopped(Exception):
    """Why a run ended before its budget: a fault, an e-stop, no gait lock, an abort."""


def hard_bounds(key: str) -> tuple[float, float, bool, bool]:
    """(low, high, low open, high open) of a parameter, from its pydantic field."""
    if key not in OPTIMISABLE:
        raise ConfigError(f"{key}: cannot be optimised (choose from {', '.join(OPTIMISABLE)})")
    section, name = key.split(".")
    model = Params.model_fields[section].annotation
    info = model.model_fields[name]  # type: ignore[union-attr]
    lo, hi, lo_open, hi_open = -math.inf, math.inf, False, False
    for m in info.metadata:
        if isinstance(m, annotated_types.Ge):
            lo = float(m.ge)  # type: ignore[arg-type]
        elif isinstance(m, annotated_types.Gt):
            lo, lo_open = float(m.gt), True  # type: ignore[arg-type]
        elif isinstance(m, annotated_types.Le):
            hi = float(m.le)  # type: ignore[arg-type]
        elif isinstance(m, annotated_types.Lt):
            hi, hi_open = float(m.lt), True  # type: ignore[arg-type]
    return lo, hi, lo_open, hi_open


def get_value(params: Params, key: str) -> float:
    section, name = key.split(".")
    return float(getattr(getattr(params, section), name))


def nested(point: Mapping[str, float]) -> dict[str, dict[str, float]]:
    """{"assistance.k_a": 1.0} -> {"assistance": {"k_a": 1.0}} (a parameter patch)."""
    out: dict[str, dict[str, float]] = {}
    for key, value in point.items():
        section, name = key.split(".")
        out.setdefault(section, {})[name] = float(value)
    return out


MIN_RANGE = 1e-6  # a box's range, relative to max(1, |low|, |high|)


@dataclass(frozen=True)
class Box:
    """Per parameter, the closed range [low, high] a candidate must lie in; validated
    against the hard bounds when made (ConfigError naming the key and the bound)."""

    ranges: Mapping[str, tuple[float, float]]

    def __post_init__(self) -> None:
        if not self.ranges:
            raise ConfigError("the box is empty: give at least one parameter's range")
        for key, (lo, hi) in self.ranges.items():
            b_lo, b_hi, lo_open, hi_open = hard_bounds(key)
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ConfigError(f"{key}: the range must be finite numbers")
            if not lo < hi:
                raise ConfigError(f"{key}: the range's low end {lo} must be below its high {hi}")
            if hi - lo < MIN_RANGE * max(1.0, abs(lo), abs(hi)):
                # nothing a drive could tell apart, and optuna's samplers turn a range of
                # a few denormals into NaN candidates
                raise ConfigError(
                    f"{key}: the range {lo}:{hi} is too narrow to search; leave {key} out "
                    "of the box to hold it at its value"
                )
            if lo < b_lo or (lo_open and lo <= b_lo):
                raise ConfigError(f"{key}: {lo} is below the safety bound {b_lo}")
            if hi > b_hi or (hi_open and hi >= b_hi):
                raise ConfigError(f"{key}: {hi} is above the safety bound {b_hi}")
        object.__setattr__(
            self, "ranges", {k: (float(a), float(b)) for k, (a, b) in self.ranges.items()}
        )

    @property
    def keys(self) -> list[str]:
        return list(self.ranges)

    def contains(self, point: Mapping[str, float]) -> bool:
        return set(point) == set(self.ranges) and all(
            math.isfinite(v) and self.ranges[k][0] <= v <= self.ranges[k][1]
            for k, v in point.items()
        )

    def check(self, point: Mapping[str, float]) -> dict[str, float]:
        """The point as floats if it lies in the box; else RuntimeError (a bug: the
        candidate never reaches the loop)."""
        p = {k: float(v) for k, v in point.items()}
        if not self.contains(p):
            raise RuntimeError(
                f"candidate outside the box, refused: {p} not in {dict(self.ranges)}"
            )
        return p

    def distance(self, a: Mapping[str, float], b: Mapping[str, float]) -> float:
        """The largest difference of two points in any parameter, as a share of that
        parameter's range."""
        return max(abs(a[k] - b[k]) / (hi - lo) for k, (lo, hi) in self.ranges.items())

    def to_json(self) -> dict[str, list[float]]:
        return {k: [lo, hi] for k, (lo, hi) in self.ranges.items()}

    @classmethod
    def parse(cls, specs: list[str]) -> Box:
        """From `key=low:high` texts (the CLI's --box), e.g. assistance.k_a=0.2:1.5."""
        ranges: dict[str, tuple[float, float]] = {}
        for text in specs:
            key, sep, rng = text.partition("=")
            lo_s, sep2, hi_s = rng.partition(":")
            try:
                if not (sep and sep2):
                    raise ValueError
                ranges[key.strip()] = (float(lo_s), float(hi_s))
            except ValueError:
                raise ConfigError(f"--box {text!r}: expected key=low:high") from None
        return cls(ranges)


@dataclass
class Evaluation:
    params: dict[str, float]
    cost: float
    t_start: float  # controller time at which the candidate was applied, s
    t_end: float  # ... and at which its measurement ended
    strides: float  # strides measured
    baseline: bool = False  # the starting parameters
    failed: str | None = None  # why no cost could be measured (the lock lost)
    confirm: bool = False  # a re-check of a candidate, after the search (not told)
    lock: dict[str, float | None] = field(default_factory=dict)  # LockStats.to_json()

    @property
    def marginal(self) -> bool:
        """Measured, but w_A fell below LOCK_W at some moment while settling or measuring
        (a lock nearly lost): part of the cost is then that of faded-out assistance, and
        such a setting is the one that loses the lock when switched on anew."""
        below = self.lock.get("below_s")
        return below is not None and below > 0.0

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "params": self.params,
            "cost": self.cost if math.isfinite(self.cost) else None,
        }
        if self.failed is not None:
            out["failed"] = self.failed
        if self.confirm:
            out["confirm"] = True
        if self.marginal:
            out["marginal"] = True
        if self.lock:
            out["lock"] = self.lock
        return out


def lock_constraint(ev: Evaluation) -> float:
    """LOCK_W - w_min of an evaluation: at or below 0 (feasible) where w_A never fell
    below LOCK_W while it settled and was measured (not marginal); LOCK_W where it
    failed or nothing was measured."""
    w_min = ev.lock.get("w_min")
    if ev.failed is not None or w_min is None:
        return LOCK_W
    return LOCK_W - float(w_min)


class LockStats:
    """How firmly the estimator held its lock while a setting was measured (settle and
    measure phases), from telemetry any device has:

    - w_min, w_mean: the assistance weight w_A (the least of the assisted legs);
    - below_s: time with w_A below LOCK_W (the lost-lock rule needs lost_lock_s of it
      in one piece; this adds up the short dips as well);
    - p_rms: the estimation error p = q - qhat, RMS over the legs, rad;
    - omega_ratio: the oscillators' stride frequency (ω / 2π) over the stride frequency
      counted from the hip angle itself (its upward crossings of its slow mean), on the
      first assisted leg: a lock on a harmonic or a drifting ω departs from 1.

    None where not measured (no cycle, or fewer than three crossings)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._n = 0
        self._w_min = math.inf
        self._w_sum = 0.0
        self._below = 0.0
        self._p2 = 0.0
        self._crossings: list[float] = []  # the ω phase (strides) at each crossing

    def sample(self, w: float, p2: float, dt: float) -> None:
        self._n += 1
        self._w_min = min(self._w_min, w)
        self._w_sum += w
        self._p2 += p2
        if w < LOCK_W:
            self._below += dt

    def crossing(self, omega_strides: float) -> None:
        self._crossings.append(omega_strides)

    def to_json(self) -> dict[str, float | None]:
        if self._n == 0:
            return {}
        c = self._crossings
        ratio = (c[-1] - c[0]) / (len(c) - 1) if len(c) >= 3 else None
        return {
            "w_min": self._w_min,
            "w_mean": self._w_sum / self._n,
            "below_s": self._below,
            "p_rms": math.sqrt(self._p2 / self._n),
            "omega_ratio": ratio,
        }


class OptimiseSettings:
    """A run's settings, validated once (ConfigError naming the problem)."""

    def __init__(
        self,
        box: Box,
        budget: int,
        *,
        cost: str = "metabolic",
        sampler: str | None = None,
        seed: int = 0,
        settle_strides: float = 2.0,
        measure_strides: float = 5.0,
        lock_timeout_s: float = 10.0,
        lost_lock_s: float = 1.0,
        confirm: int = 2,
        confirm_top: int = 3,
        lock_constraint: bool = False,
    ) -> None:
        if not isinstance(box, Box):
            raise ConfigError("the box must be a Box")
        if not (isinstance(budget, int) and 1 <= budget <= 500):
            raise ConfigError("the budget must be a whole number of evaluations, 1 to 500")
        if cost not in COSTS:
            raise ConfigError(f"unknown cost {cost!r}; choose from {', '.join(COSTS)}")
        if sampler is None:
            sampler = default_sampler()
        if sampler not in SAMPLERS:
            raise ConfigError(f"unknown sampler {sampler!r}; choose from {', '.join(SAMPLERS)}")
        if sampler == "gp" and not gp_available():
            raise ConfigError(
                "the gp sampler needs torch and scipy: pip install 'exoassist[gp]', "
                "or choose the tpe sampler"
            )
        if not (isinstance(confirm, int) and 0 <= confirm <= 20):
            raise ConfigError("confirm: re-checks per candidate, a whole number 0 to 20")
        if not (isinstance(confirm_top, int) and 1 <= confirm_top <= 10):
            raise ConfigError("confirm top: candidates re-checked, a whole number 1 to 10")
        for name, v, lo in (
            ("settle strides", settle_strides, 0.0),
            ("measured strides", measure_strides, 1.0),
            ("lock timeout", lock_timeout_s, 0.5),
            ("lost-lock time", lost_lock_s, 0.05),
        ):
            if not (math.isfinite(v) and lo <= v <= 1000.0):
                raise ConfigError(f"{name}: {v} is not between {lo} and 1000")
        self.box = box
        self.budget = budget
        self.cost: Cost = cost
        self.sampler: Sampler = sampler  # checked above
        self.seed = int(seed)
        self.settle_strides = float(settle_strides)
        self.measure_strides = float(measure_strides)
        self.lock_timeout_s = float(lock_timeout_s)
        self.lost_lock_s = float(lost_lock_s)
        self.confirm = confirm
        self.confirm_top = confirm_top
        # optionally the samplers model the lock (lock_constraint()) as a constraint
        # apart from the cost. Off: on the bench it gained for one subject what it lost
        # for another, since the lock that fails is the one switched on anew, which the
        # search's own measurements do not see (bench/RESULTS.md, docs/optimise.md)
        self.lock_constraint = bool(lock_constraint)

    @property
    def max_checks(self) -> int:
        """The most re-checks a run makes: `confirm` of each of at most `confirm_top`
        candidates (fewer when fewer beat the starting preset)."""
        return self.confirm * min(self.confirm_top, self.budget)


def make_sampler(name: str, seed: int, n_startup: int = 5) -> Any:
    """An optuna sampler by name; "gp" needs torch and scipy (optuna's GPSampler)."""
    import optuna

    if name == "gp":
        return optuna.samplers.GPSampler(seed=seed, n_startup_trials=n_startup)
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=n_startup)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ConfigError(f"unknown sampler {name!r}; choose from {', '.join(SAMPLERS)}")


class Proposer:
    """optuna's ask/tell over the box; every point it hands out is checked in the box."""

    def __init__(self, box: Box, sampler: str | Any, seed: int = 0) -> None:
        """`sampler`: a name of SAMPLERS, or an optuna sampler (the bench's grid)."""
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        self.box = box
        self._dists: dict[str, Any] = {
            k: optuna.distributions.FloatDistribution(lo, hi) for k, (lo, hi) in box.ranges.items()
        }
        chosen = make_sampler(sampler, seed) if isinstance(sampler, str) else sampler
        self.study = optuna.create_study(direction="minimize", sampler=chosen)
        self._trial: Any = None

    def ask(self) -> dict[str, float]:
        self._trial = self.study.ask(self._dists)
        return self.box.check(self._trial.params)

    def tell(self, cost: float, lock: float | None = None) -> None:
        """The cost of the last point asked; `lock`: its lock constraint (feasible at or
        below 0: lock_constraint()), which optuna's GP and TPE samplers model apart from
        the cost (the random sampler ignores it)."""
        if lock is not None:
            self._trial.set_constraint("lock", lock)
        self.study.tell(self._trial, cost)
        self._trial = None

    def add(self, point: Mapping[str, float], cost: float, lock: float | None = None) -> None:
        """A point measured outside ask() (the starting parameters, if in the box)."""
        import optuna

        self.study.add_trial(
            optuna.trial.create_trial(
                params=dict(self.box.check(point)),
                distributions=self._dists,
                value=cost,
                constraints=None if lock is None else {"lock": lock},
            )
        )


class Meter(Protocol):
    """Measures the cost of one evaluation: start(), sample(row) per cycle, cost()."""

    def start(self) -> None: ...
    def sample(self, row: Mapping[str, float]) -> None: ...
    def cost(self, dt: float) -> float | None:
        """The cost, or None while it is not known yet (a rating not given)."""
        ...


class SimEffortMeter:
    """The simulated user's effort from the simulator's probe (controller/sim)."""

    def __init__(self, sim: Any, cost: str) -> None:
        if cost not in SIM_COSTS:
            raise ConfigError(f"cost {cost!r} is not a simulator cost")
        self._sim = sim
        self._cost = cost
        self._probe: Any = None

    def start(self) -> None:
        self._probe = self._sim.probe()

    def sample(self, row: Mapping[str, float]) -> None:
        self._probe.sample()

    def cost(self, dt: float) -> float | None:
        values = []
        for s in self._probe.columns().values():
            w_pos, w_neg = hip_work(s["moment"], s["leg_velocity"], dt)
            if self._cost == "metabolic":
                values.append(metabolic_proxy(w_pos, w_neg, len(s["moment"]) * dt))
            else:
                n = strides(s["phase"])
                values.append(w_pos / n if n > 0 else math.nan)
        return float(np.mean(values)) if values else math.nan


class InteractionMeter:
    """RMS of the transparency torque per assisted leg (telemetry: any device)."""

    def __init__(self, legs: list[str]) -> None:
        self._legs = legs
        self._rows: dict[str, list[float]] = {}

    def start(self) -> None:
        self._rows = {leg: [] for leg in self._legs}

    def sample(self, row: Mapping[str, float]) -> None:
        for leg in self._legs:
            self._rows[leg].append(row[f"tau_t_{leg}"])

    def cost(self, dt: float) -> float | None:
        return float(np.mean([rms(np.asarray(v)) for v in self._rows.values()]))


class RatingMeter:
    """A clinician's rating of the evaluation just walked, given from outside."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._rating: float | None = None
        self.waiting = False

    def start(self) -> None:
        with self._lock:
            self._rating = None
            self.waiting = False

    def sample(self, row: Mapping[str, float]) -> None:
        pass

    def submit(self, value: float) -> None:
        if not (isinstance(value, int | float) and math.isfinite(value)):
            raise ConfigError("a rating is a finite number (lower is better)")
        with self._lock:
            if not self.waiting:
                raise ConfigError("no evaluation is waiting for a rating")
            self._rating = float(value)

    def cost(self, dt: float) -> float | None:
        with self._lock:
            self.waiting = True
            return self._rating


@dataclass
class RunState:
    """What a status read shows (the API, the dashboard, the progress bar)."""

    phase: str = "starting"  # lock, settle, measure, rating, paused, done, stopped
    evaluations: list[Evaluation] = field(default_factory=list)
    candidate: dict[str, float] | None = None
    stopped_reason: str | None = None


class OptimiseRun:
    """One optimisation run, stepped once per control cycle (see the module's doc)."""

    def __init__(
        self,
        control: ControlInterface,
        settings: OptimiseSettings,
        meter: Meter,
        *,
        on_evaluation: Callable[[Evaluation, OptimiseRun], None] | None = None,
        proposer: Proposer | None = None,
    ) -> None:
        self.control = control
        self.settings = settings
        self.meter = meter
        self.on_evaluation = on_evaluation
        params = control.params()
        self.dt = 1.0 / params.control.rate_hz
        self.box = settings.box
        self.legs = [leg for leg in ("right", "left") if getattr(params.assistance, leg)]
        if not self.legs:
            raise ConfigError("switch the assistance on (one leg at least) before optimising")
        # the subject walks while the joint's filtered speed stays above the speed at
        # which the oscillators call the user standing (one owner: their setting)
        self._standing_speed = params.oscillator.standing_speed
        self._speed = 1.0  # rad/s, low-passed |dq/dt| of the first assisted hip
        self._q_last: float | None = None
        self._ever_locked = False  # the first lock of the walk has been seen
        self._t_begin: float | None = None  # the first step's time
        self._measured = 0.0  # strides the last measurement covered
        self._held = 0.0  # strides the lock has held in the lock phase
        self._stride_step = 0.0
        # what an end restores: the optimised keys as they were
        self.start_point = {k: get_value(params, k) for k in self.box.keys}
        self.proposer = proposer or Proposer(self.box, settings.sampler, settings.seed)
        self.state = RunState()
        self._lock = threading.Lock()
        self._step_lock = threading.RLock()  # held by step(); abort() restores outside one
        self._abort: str | None = None
        self._pause = False
        self._point: dict[str, float] = dict(self.start_point)
        self._baseline = True
        self._phase = "lock"
        self._t0 = 0.0  # controller time of the candidate's application
        self._phase_t = 0.0  # ... of the current phase's start
        self._strides = 0.0  # strides in the current phase (from the oscillator's ω)
        self._unlocked_s = 0.0
        self._budget_used = 0
        self.finished = False
        # after the search: the best candidates re-checked, each switched on anew from
        # the starting values (what a clinician does with a recommended preset)
        self._confirming = False
        self._queue: list[dict[str, float]] = []
        self._checked: list[dict[str, float]] = []  # the candidates queued for re-checks
        self._stats = LockStats()
        self._omega_strides = 0.0  # strides counted from ω since the run began
        self._q_mean: float | None = None
        self._q_dev = 0.0
        self._armed = False

    # ---- from any thread ----
    def abort(self, reason: str = "aborted by the clinician") -> None:
        """End the run and put the starting values back now, from the caller's thread:
        the loop takes the restore at the top of its next cycle, whatever the pace of
        the thread that steps the run (the web side polls every 20 ms). While a step is
        under way (a sampler thinking) the step's thread ends the run at its next call."""
        with self._lock:
            if self._abort is None:
                self._abort = reason
        if self._step_lock.acquire(blocking=False):
            try:
                self._stop(reason)
            finally:
                self._step_lock.release()

    def pause(self, paused: bool) -> None:
        """Pause: the current evaluation is thrown away, the starting values restored at
        the next cycle; resume starts the next candidate afresh."""
        with self._lock:
            self._pause = paused

    # ---- results ----
    @property
    def confirming(self) -> bool:
        """The search is over and its best candidates are being re-checked."""
        return self._confirming

    @property
    def evaluations(self) -> list[Evaluation]:
        return list(self.state.evaluations)

    def _start_in_box(self) -> Evaluation | None:
        """The starting preset's measurement (the run's one baseline evaluation) where it
        lies in the box and has a cost: the bar a candidate must beat, and a setting the
        run may recommend (one outside the box never is)."""
        for e in self.state.evaluations:
            if e.baseline and self.box.contains(e.params) and math.isfinite(e.cost):
                return e
        return None

    def search_best(self) -> Evaluation | None:
        """The least cost measured in the search (the starting preset included when it
        lies in the box): the least of many noisy measurements, some of them on the
        edge of the lock, so a candidate to re-check rather than a result."""
        cands = [
            e
            for e in self.state.evaluations
            if not e.baseline and not e.confirm and math.isfinite(e.cost)
        ]
        start = self._start_in_box()
        pool = cands + ([start] if start is not None else [])
        return min(pool, key=lambda e: e.cost) if pool else None

    def confirmations(self) -> list[dict[str, Any]]:
        """Per re-checked candidate: its search cost, the re-checks' costs (None: the
        lock lost), their mean and SD, how many were marginal (w_A dipped below LOCK_W),
        and whether every re-check held the lock without a dip."""
        out: list[dict[str, Any]] = []
        for point in self._checked:
            checks = [e for e in self.state.evaluations if e.confirm and e.params == point]
            search = [
                e.cost
                for e in self.state.evaluations
                if not e.confirm and not e.baseline and e.params == point
            ]
            ok = [e.cost for e in checks if math.isfinite(e.cost)]
            out.append(
                {
                    "params": dict(point),
                    "search_cost": search[0] if search else None,
                    "costs": [e.cost if math.isfinite(e.cost) else None for e in checks],
                    "mean": float(np.mean(ok)) if ok else None,
                    "sd": float(np.std(ok, ddof=1)) if len(ok) > 1 else None,
                    "marginal": sum(1 for e in checks if e.marginal),
                    "held": bool(checks)
                    and all(math.isfinite(e.cost) and not e.marginal for e in checks),
                }
            )
        return out

    def best(self) -> Evaluation | None:
        """The recommendation. While the search runs, and without re-checks
        (`confirm` 0), the search's best. Once the re-checks are in: the re-checked
        candidate with the least mean cost among those that held the lock in every
        re-check without a dip of w_A below LOCK_W, its cost that mean (the search's
        own figure is biased low: it is a minimum), where that mean is below the
        starting preset's cost; else the starting preset (when in the box)."""
        return self._recommendation(self.confirmations())[0]

    def _recommendation(
        self, confirmed: list[dict[str, Any]]
    ) -> tuple[Evaluation | None, dict[str, Any] | None]:
        """best(), with the entry of `confirmed` (this run's confirmations()) that it
        rests on (None: the search's best, or the starting preset)."""
        if self.settings.confirm == 0 or not self.finished or self.state.stopped_reason is not None:
            return self.search_best(), None
        # the re-checks were due: with none queued (every candidate that beat the
        # starting preset dipped in the search) nothing better was confirmed
        start = self._start_in_box()
        held = [c for c in confirmed if c["held"]]
        if held:
            c = min(held, key=lambda c: c["mean"])
            if start is not None and start.cost <= c["mean"]:
                return start, None  # the re-checks did not beat the starting preset
            checks = [e for e in self.state.evaluations if e.confirm and e.params == c["params"]]
            rec = Evaluation(
                dict(c["params"]),
                float(c["mean"]),
                checks[0].t_start,
                checks[-1].t_end,
                sum(e.strides for e in checks),
                confirm=True,
            )
            return rec, c
        return start, None

    def default_cost(self) -> float | None:
        base = [e for e in self.state.evaluations if e.baseline and math.isfinite(e.cost)]
        return base[0].cost if base else None

    def summary(self) -> dict[str, Any]:
        """The SPEC's summary: best, default_cost, evaluations (candidates)."""
        confirmed = self.confirmations()
        # with the re-checks it rests on: the summary's one place for them
        best, held = self._recommendation(confirmed)
        return {
            "best": None
            if best is None
            else {
                "params": best.params,
                "cost": best.cost,
                "checks": None if held is None else {"costs": held["costs"], "sd": held["sd"]},
            },
            "default_cost": self.default_cost(),
            "evaluations": [e.to_json() for e in self.state.evaluations if not e.baseline],
            "box": self.box.to_json(),
            "cost": self.settings.cost,
            "sampler": self.settings.sampler,
            "stopped": self.state.stopped_reason,
            "confirmed": confirmed,
        }

    # ---- in the cycling thread (or the host's) ----
    def step(self, t: float, row: Mapping[str, float] | None, mode: str) -> bool:
        """One cycle's update; True once the run has ended (done or stopped)."""
        with self._step_lock:
            return self._step(t, row, mode)

    def _step(self, t: float, row: Mapping[str, float] | None, mode: str) -> bool:
        if self.finished:
            return True
        with self._lock:
            abort, paused = self._abort, self._pause
        if mode in ("fault", "estop"):
            abort = abort or ("e-stop" if mode == "estop" else "a fault") + ": run ended"
        elif mode == "stopped":
            abort = abort or "the control loop stopped"
        if abort is not None:
            self._stop(abort)
            return True
        if row is None:
            return False
        if not all(row[f"assist_{leg}"] for leg in self.legs):
            # switched off elsewhere (a clinician, the web side's watchdog): what would
            # be measured is no longer the candidate's assistance
            self._stop("the assistance was switched off")
            return True
        if paused:
            if self._phase != "paused":
                if self._confirming:
                    self._queue.insert(0, dict(self._point))  # re-checked after the resume
                self._restore()
                self._phase = "paused"
                self.state.phase = "paused"
            return False
        if self._phase == "paused":
            self._begin_candidate(t)
            return False
        if self.state.phase == "starting":
            self._begin_candidate(t, apply=False)
        leg = self.legs[0]
        self._stride_step = max(row[f"omega_{leg}"], 0.0) * self.dt / (2 * math.pi)
        self._strides += self._stride_step
        self._omega_strides += self._stride_step
        q = row[f"q_{leg}"]
        if self._q_last is not None:
            self._speed += (abs(q - self._q_last) / self.dt - self._speed) * self.dt / SPEED_TAU_S
        self._q_last = q
        crossed = self._cadence(q)
        walking = self._speed >= self._standing_speed
        locked = all(row[f"w_{leg}"] >= LOCK_W for leg in self.legs)
        s = self.settings
        if self._t_begin is None:
            self._t_begin = t
        # once the gait has been recognised, or after the time a first lock may take
        watching = self._ever_locked or t - self._t_begin > s.lock_timeout_s
        if not walking and watching:
            self._stop("the subject stopped walking")
            return True
        if self._phase == "relock":
            # a re-check starts from the starting values, locked again (or after the
            # lock timeout: the candidate is then switched on as it is)
            self._held = self._held + self._stride_step if locked else 0.0
            if self._held >= LOCK_HOLD_STRIDES or t - self._phase_t > s.lock_timeout_s:
                self._apply(self._point)
                self._t0 = t
                self._enter("lock", t)
            return self.finished
        if self._phase == "lock":
            # a lock counts once it has held for LOCK_HOLD_STRIDES (the first ones of a
            # walk come and go while the oscillators learn)
            self._held = self._held + self._stride_step if locked else 0.0
            hold = LOCK_HOLD_STRIDES if self._ever_locked else FIRST_LOCK_STRIDES
            timeout = s.lock_timeout_s * (1 if self._ever_locked else 3)
            if self._held >= hold:
                self._ever_locked = True
                self._enter("settle", t)
                self._stats.reset()
            elif t - self._phase_t > timeout:
                self._fail(t, f"no gait lock within {timeout:g} s")
            return self.finished
        self._unlocked_s = 0.0 if locked else self._unlocked_s + self.dt
        if self._phase in ("settle", "measure"):
            w = min(row[f"w_{leg}"] for leg in self.legs)
            p2 = float(np.mean([row[f"p_{leg}"] ** 2 for leg in self.legs]))
            self._stats.sample(w, p2, self.dt)
            if crossed:
                self._stats.crossing(self._omega_strides)
        if self._unlocked_s >= s.lost_lock_s:
            self._fail(t, "the gait lock was lost")
            return self.finished
        if self._phase == "settle":
            if self._strides >= s.settle_strides:
                self._enter("measure", t)
                self.meter.start()
        elif self._phase == "measure":
            self.meter.sample(row)
            if self._strides >= s.measure_strides:
                self._measured = self._strides
                self._enter("rating", t)
        if self._phase == "rating":
            cost = self.meter.cost(self.dt)
            if cost is not None:
                self._finish_evaluation(t, cost)
        return self.finished

    def _cadence(self, q: float) -> bool:
        """Whether the hip angle has just crossed its slow mean upwards (one a stride,
        with a hysteresis of half its mean deviation): strides counted without the
        oscillators, for LockStats.omega_ratio."""
        if self._q_mean is None:
            self._q_mean = q
        a = self.dt / CADENCE_TAU_S
        self._q_mean += (q - self._q_mean) * a
        dev = q - self._q_mean
        self._q_dev += (abs(dev) - self._q_dev) * a
        h = CADENCE_HYSTERESIS * self._q_dev
        if dev < -h:
            self._armed = True
        elif dev > h and self._armed:
            self._armed = False
            return True
        return False

    def _enter(self, phase: str, t: float) -> None:
        self._held = 0.0
        self._phase = phase
        self.state.phase = phase
        self._phase_t = t
        self._strides = 0.0

    def _begin_candidate(self, t: float, apply: bool = True) -> None:
        self._unlocked_s = 0.0
        self._t0 = t
        if self._confirming:
            # the starting values first, locked again; then the candidate ("relock")
            self._point = self._queue.pop(0)
            self.state.candidate = dict(self._point)
            self._restore()
            self._enter("relock", t)
            return
        if not self._baseline:
            # checked here too, whoever the proposer is: nothing outside the box is
            # applied, and the run ends as on an abort (the starting values back)
            try:
                self._point = self.box.check(self.proposer.ask())
            except RuntimeError as exc:
                self._stop(str(exc))
                return
        if apply:
            self._apply(self._point)
        self.state.candidate = dict(self._point)
        self._enter("lock", t)

    def _start_confirming(self) -> bool:
        """Queue the re-checks of the best candidates (interleaved, so that a slow drift
        of the walk does not favour one); False when there is nothing to re-check.
        Candidates whose search measurement was marginal come last: their cost is
        partly that of faded-out assistance, and they are the ones that lose the lock
        when switched on anew (bench/RESULTS.md), so they only take the places the
        others leave (their re-checks must hold without a dip like any other). Not
        re-checked: those that did not beat the starting preset (when it lies in the
        box), and one within CHECK_SPREAD of the box of a better one already queued."""
        s = self.settings
        start = self._start_in_box()
        bar = start.cost if start is not None else math.inf
        cands = sorted(
            (
                e
                for e in self.state.evaluations
                if not e.baseline and not e.confirm and math.isfinite(e.cost) and e.cost < bar
            ),
            key=lambda e: (e.marginal, e.cost),
        )
        top: list[dict[str, float]] = []
        for e in cands:
            if all(self.box.distance(e.params, p) >= CHECK_SPREAD for p in top):
                top.append(dict(e.params))
            if len(top) == s.confirm_top:
                break
        if s.confirm == 0 or not top:
            return False
        self._checked = top
        self._queue = [dict(p) for _ in range(s.confirm) for p in top]
        self._confirming = True
        return True

    def _apply(self, point: Mapping[str, float]) -> None:
        self.control.update_params(nested(point), SOURCE)

    def _restore(self) -> None:
        self._apply(self.start_point)

    def _fail(self, t: float, reason: str) -> None:
        """A candidate (or the starting preset) with which the estimator does not keep
        its lock while the subject walks: recorded without a cost and told to the
        sampler as the worst cost so far; the next candidate follows (each is inside
        the box, and w_A keeps fading the assistance out while the lock is missing)."""
        self._finish_evaluation(t, math.nan, failed=reason)
        if not self.finished:
            self._begin_candidate(t)

    def _finish_evaluation(self, t: float, cost: float, failed: str | None = None) -> None:
        ev = Evaluation(
            dict(self._point),
            float(cost),
            self._t0,
            t,
            self._measured if failed is None else 0.0,
            baseline=self._baseline,
            failed=failed,
            confirm=self._confirming,
            lock=self._stats.to_json(),
        )
        self._stats.reset()
        # a candidate without a cost must not look good to the sampler: it is told as
        # the worst cost measured so far (documented in docs/optimise.md)
        finite = [e.cost for e in self.state.evaluations if math.isfinite(e.cost)]
        told = cost if math.isfinite(cost) else (max(finite) if finite else 1e9)
        in_box = self.box.contains(ev.params)
        lock = lock_constraint(ev) if self.settings.lock_constraint else None
        if ev.confirm:
            pass  # a re-check: the sampler has this point already
        elif not self._baseline:
            self.proposer.tell(told, lock)
            self._budget_used += 1
        elif in_box and math.isfinite(cost):
            self.proposer.add(ev.params, cost, lock)  # the sampler learns from it: no budget
        self.state.evaluations.append(ev)
        self._baseline = False
        done = self._budget_used >= self.settings.budget and (
            not self._queue if self._confirming else not self._start_confirming()
        )
        if done:
            self._restore()
            self.finished = True
            self.state.phase = "done"
            self.state.candidate = None
        log.debug("evaluation %d: %s cost %.4g", len(self.state.evaluations), ev.params, cost)
        if self.on_evaluation is not None:
            self.on_evaluation(ev, self)
        if not done and failed is None:
            self._begin_candidate(t)  # (a failed one: _fail goes on)

    def _stop(self, reason: str) -> None:
        if self.finished:
            return
        self.finished = True
        self.state.phase = "stopped"
        self.state.stopped_reason = reason
        self.state.candidate = None
        log.warning("optimisation stopped: %s; starting values restored", reason)
        try:
            self._restore()
        except Exception as exc:  # the loop refused (stalled): said, not swallowed
            log.error("optimisation: restoring the starting values failed: %s", exc)
            self.state.stopped_reason = f"{reason}; restoring failed: {exc}"


# ---------------------------------------------------------------- on the simulator
STARTUP_S = 10.0  # the walk's first lock: standing 0.5 s, then the oscillators learn
CHUNK_S = 0.5
WALK_END_MARGIN_S = 5.0  # run_for() slices between which an abort from another thread is seen


def walk_duration(params: Params, settings: OptimiseSettings) -> float:
    """How long the simulated walk must last for the whole budget (s), with margin."""
    from controller.sim.gait import REFERENCE_LEG_LENGTH, similar_speed, stride_frequency

    sim = params.sim
    scale = math.sqrt(REFERENCE_LEG_LENGTH / sim.leg_length)
    period = 1.0 / (stride_frequency(float(similar_speed(sim.walk_speed, sim.leg_length))) * scale)
    per_eval = (settings.settle_strides + settings.measure_strides + 1.0) * period
    # a re-check also locks the starting values again first (a stride or two)
    per_check = per_eval + 2.0 * period
    return STARTUP_S + 1.3 * ((settings.budget + 1) * per_eval + settings.max_checks * per_check)


def optimise_sim(
    params: Params,
    settings: OptimiseSettings,
    *,
    on_evaluation: Callable[[Evaluation, OptimiseRun], None] | None = None,
    on_cycle: Callable[[OptimiseRun, ControlInterface], None] | None = None,
    proposer: Proposer | None = None,
    scenario: str = "walk",
    duration: float | None = None,
) -> OptimiseRun:
    """A whole run on the simulated subject of `params.sim` walking ("walk"), headless
    and deterministic (the loop unpaced, SYNC-driven). `on_cycle(run, loop)` is called
    after every cycle (tests inject faults and aborts there); `scenario` and
    `duration` (default: walk_duration()) choose another gait (stop-go: the subject
    stops)."""
    from controller.hardware import build_controller

    if params.hardware.kind != "sim":
        raise ConfigError("optimise on the simulator needs hardware.kind = sim")
    if settings.cost == "rating":
        raise ConfigError("the rating cost needs a clinician: start the run from the dashboard")
    if duration is None:
        duration = walk_duration(params, settings)
    loop, hw = build_controller(params, scenario=scenario, duration=duration, drive_mode="config")
    try:
        if settings.cost in SIM_COSTS:
            meter: Meter = SimEffortMeter(hw.sim, settings.cost)
        else:
            meter = InteractionMeter(
                [leg for leg in loop.leg_order if getattr(params.assistance, leg)]
            )
        run = OptimiseRun(loop, settings, meter, on_evaluation=on_evaluation, proposer=proposer)
        seq = 0

        def cycle(_k: int) -> None:
            nonlocal seq
            frames, seq = loop.telemetry(seq)
            row = frames[-1] if frames else None
            run.step(loop.t, row, loop.mode)
            if on_cycle is not None and not run.finished:
                on_cycle(run, loop)

        while not run.finished:
            # the subject stands still once the gait ends: the run sees it stop first
            if loop.t >= duration + WALK_END_MARGIN_S:
                run.abort("the simulated walk ended before the budget")
                run.step(loop.t, None, loop.mode)
                break
            loop.run_for(CHUNK_S, on_cycle=cycle)
        # one more cycle: the restore is taken at its top (and shows in the log)
        loop.run_for(loop.dt)
    finally:
        loop.close()
    return run
