"""A pool of adaptive oscillators that learns a periodic joint angle (docs/oscillators.md).

    dphi_i/dt   = i*omega + k_phi * p * cos(phi_i)            i = 1..N
    domega/dt   = k_omega * p * cos(phi_1)
    dalpha_0/dt = k_alpha * p
    dalpha_i/dt = k_alpha * p * sin(phi_i)
    p = q - qhat,  qhat = alpha_0 + sum_i alpha_i sin(phi_i)
    qpred = alpha_0 + sum_i alpha_i sin(phi_i + i*omega*horizon)

`OscillatorPool` is the scalar form run by the control loop (plain floats and `math`:
for N <= 8 this is several times faster than numpy, see bench/bench_law.py).
`controller/oscillator_batch.py` holds the same rules over a numpy batch for tuning;
tests/test_oscillators.py binds the two together sample for sample.

Variants (oscillator.variant):
- "paper": the rules above, explicit Euler, derivatives at the old state, phi = 0,
  alpha = 0, omega = omega_init. Nothing else.
- "robust": the same rules plus, each switchable (docs/oscillators.md explains why):
  clamp_omega        omega kept in [omega_min, omega_max]; |alpha_i| <= amplitude_max
                     (i >= 1); phases wrapped to (-2π, 2π)
  init_offset        alpha_0 starts at the first sample (no strides spent on posture)
  gate_standing      a walking detector drives a gate g in [0, 1]: the user walks as soon
                     as the joint speed (derivative of q low-passed at SPEED_FILTER_TAU)
                     exceeds standing_speed, and stands once it has stayed below it for
                     activity_tau s (hip speed is near zero only briefly at the turning
                     points of a stride); g follows with gate_tau. The learning of ω,
                     phases and amplitudes is scaled by g (ω does not drift to 0 while the
                     user stands) and w_A is multiplied by g. With stop_detect, the user
                     also stands as soon as the leg has been still for stop_tau while the
                     pool expects it to move (|d qhat/dt| > STOP_SPEED_RATIO x
                     standing_speed): a sudden stop is caught before the prediction,
                     which keeps oscillating, pushes a standing leg. At each start the
                     filtered |p| is raised to P_START, so that a long stand (during
                     which qhat = α_0 = q and |p|_f decays to 0) does not hand out
                     assistance before the pool has tracked anything
  filter_p           w_A from a low-passed |p| (p crosses zero twice a stride, so w_A from
                     the raw |p| flickers); the filter rises with p_attack_tau and falls
                     with p_filter_tau (an attack shorter than the release withdraws
                     assistance faster when the pool loses track; the tuned default is
                     symmetric, see docs/oscillators.md)
  scale_gains        the gains are per stride, not per second: k_phi and k_alpha are
                     multiplied by r = ω/gain_omega_ref and k_omega by r² (the rule of thumb
                     with T a fixed number of strides); slow walking then
                     does not adapt the amplitudes within a stride, fast walking locks in
                     as few strides as slow walking
  error_boost        while the filtered |p| is large, k_alpha is multiplied by
                     b = 1 + (boost_gain - 1) * min(1, |p|_f / boost_p): the amplitudes are
                     learnt fast after a start and gently once the pool is locked (the
                     steady-state prediction is then set by the plain gain; boosting k_phi
                     and k_omega as well was tried and made some starts unstable)
  positive_amplitude alpha_i < 0 is stored as -alpha_i with phi_i + π (the same qhat); the
                     phase and frequency rules assume alpha_i > 0 and push the wrong way
                     otherwise, which made the first strides after a reset slow
  lock_guard         if oscillator j >= 2 carries clearly more amplitude than the first
                     (lock_ratio), the pool has locked to 1/j of the stride frequency
                     (hip gait is dominated by its fundamental): ω is multiplied by j and
                     oscillator j*i takes over as oscillator i (the largest such j wins)
  restart_on_stop    when the walking detector sees the user stop, the pool returns to
                     its initial conditions (α_i = 0, φ_i = 0, g = 0; α_0 keeps tracking
                     q), except that ω becomes the ω averaged (LOCKED_OMEGA_TAU) while the
                     pool was locked (filtered |p| below LOCKED_FRACTION of α_1) in the
                     last strides; the next start is then a clean start from
                     the user's own stride frequency, and while standing qhat = α_0 ≈ q,
                     so tau_A is zero (needs gate_standing). A pool that has not locked
                     since its last start is not restarted (a pause in the first strides
                     is not a stop worth forgetting anything for)
  start_boost        after each start (needs gate_standing) k_phi, k_alpha and k_omega
                     are multiplied by 1 + (start_gain - 1) exp(-n / start_strides), n the
                     strides since the start counted at the learnt ω (an annealed
                     schedule: fast acquisition of amplitude, phase and ω in the first
                     strides, the tuned gains once locked)
  release_per_stride the |p| filter falls with p_release_strides x 2π/ω instead of
                     p_filter_tau: the same share of a stride at every speed (a fixed
                     time in seconds lags a third of a stride at 1.8 m/s)
  relative_w         w_A from |p|_f x w_amplitude_ref / α_1 (α_1 at least AMPLITUDE_FLOOR):
                     the match is judged relative to the learnt fundamental amplitude,
                     p_max (rad) applies as set at α_1 = w_amplitude_ref; a leg swinging
                     twice as far tolerates twice the absolute error

Order of one robust sample (the batch form follows it exactly): start-up, estimate,
walking detector and gate, |p| filter, Euler step (start_boost on the gains), positive
amplitudes, lock guard, clamps and phase wrap, restart on stop, relative_w.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

from controller.bilateral import ALTERNATE
from controller.config import OscillatorParams
from controller.oscillator_normalised import NormalisedPool

TWO_PI = 2.0 * math.pi
SPEED_FILTER_TAU = 0.03  # s: low-pass of q whose derivative is the walking detector's speed
STOP_SPEED_RATIO = 3.0  # stop_detect: expected speed above 3 x standing_speed, leg still
LOCKED_FRACTION = 0.1  # restart_on_stop: the pool counts as locked while |p|_f < 0.1 α_1
P_START = 0.2  # rad: the filtered |p| at each start (gate_standing with filter_p)
AMPLITUDE_FLOOR = 0.05  # rad: relative_w divides by at least this sum of amplitudes
LOCKED_OMEGA_TAU = 1.0  # s: restart_on_stop remembers ω averaged over this while locked


@dataclass
class PoolState:
    """Everything that evolves; plain data so it can be copied, reset and serialised."""

    phi: list[float]
    omega: float
    alpha: list[float]  # alpha[0] is the offset, alpha[1..N] the harmonic amplitudes
    p_filt: float = 1.0  # low-passed |p| (robust); starts large: no assistance at reset
    q_lp: float = 0.0  # q low-passed at SPEED_FILTER_TAU (walking detector)
    still: float = math.inf  # s since the joint speed last exceeded standing_speed
    mismatch: float = 0.0  # s the leg has been still while the pool expected motion
    walking: bool = False
    gate: float = 0.0  # 0 standing .. 1 walking (robust); 1 in the paper variant
    started: bool = False
    relocks: int = 0  # how often the lock guard re-seated the pool
    omega_locked: float = 0.0  # ω averaged while locked (restart_on_stop)
    locked_once: bool = False  # locked since the last (re)start: a stop restarts the pool
    since_start: float = math.inf  # strides (at the learnt ω) since the last start

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PoolParams:
    """OscillatorParams resolved for the inner loop (variant flags folded in)."""

    n: int
    k_phi: float
    k_omega: float
    k_alpha: float
    omega_init: float
    omega_min: float
    omega_max: float
    amplitude_max: float
    clamp_omega: bool
    init_offset: bool
    gate_standing: bool
    filter_p: bool
    positive_amplitude: bool
    lock_guard: bool
    restart_on_stop: bool
    stop_detect: bool
    stop_tau: float
    scale_gains: bool
    gain_omega_ref: float
    error_boost: bool
    boost_gain: float
    boost_p: float
    lock_ratio: float
    lock_min_amplitude: float
    standing_speed: float
    activity_tau: float
    gate_tau: float
    p_filter_tau: float
    p_attack_tau: float
    start_boost: bool
    start_gain: float
    start_strides: float
    release_per_stride: bool
    p_release_strides: float
    relative_w: bool
    w_amplitude_ref: float

    @classmethod
    def from_params(cls, p: OscillatorParams) -> PoolParams:
        robust = p.variant == "robust"
        return cls(
            n=p.n,
            k_phi=p.k_phi,
            k_omega=p.k_omega,
            k_alpha=p.k_alpha,
            omega_init=p.omega_init,
            omega_min=p.omega_min,
            omega_max=p.omega_max,
            amplitude_max=p.amplitude_max,
            clamp_omega=robust and p.clamp_omega,
            init_offset=robust and p.init_offset,
            gate_standing=robust and p.gate_standing,
            filter_p=robust and p.filter_p,
            positive_amplitude=robust and p.positive_amplitude,
            lock_guard=robust and p.lock_guard and p.n >= 2,
            restart_on_stop=robust and p.restart_on_stop and p.gate_standing,
            stop_detect=robust and p.stop_detect,
            stop_tau=p.stop_tau,
            scale_gains=robust and p.scale_gains,
            gain_omega_ref=p.gain_omega_ref,
            error_boost=robust and p.error_boost,
            boost_gain=p.boost_gain,
            boost_p=p.boost_p,
            lock_ratio=p.lock_ratio,
            lock_min_amplitude=p.lock_min_amplitude,
            standing_speed=p.standing_speed,
            activity_tau=p.activity_tau,
            gate_tau=p.gate_tau,
            p_filter_tau=p.p_filter_tau,
            p_attack_tau=p.p_attack_tau,
            start_boost=robust and p.start_boost and p.gate_standing,
            start_gain=p.start_gain,
            start_strides=p.start_strides,
            release_per_stride=robust and p.release_per_stride,
            p_release_strides=p.p_release_strides,
            relative_w=robust and p.relative_w,
            w_amplitude_ref=p.w_amplitude_ref,
        )


class Estimate(NamedTuple):
    qhat: float
    qpred: float
    p: float
    p_weight: float  # the |p| that w_A is computed from (raw or filtered)
    gate: float  # multiplies w_A (1 unless the standing gate is on)


_estimate = tuple.__new__  # Estimate from a tuple without the Python-level __new__


def initial_state(pp: PoolParams) -> PoolState:
    omega = pp.omega_init
    if pp.clamp_omega:
        omega = min(max(omega, pp.omega_min), pp.omega_max)
    gate = 0.0 if pp.gate_standing else 1.0
    return PoolState(
        phi=[0.0] * pp.n, omega=omega, alpha=[0.0] * (pp.n + 1), gate=gate, omega_locked=omega
    )


class OscillatorPool:
    """N adaptive oscillators for one joint, stepped once per control cycle.

    The constants of step() that depend only on the parameters and dt (dt / tau
    products, slopes, negated bounds) are computed once, whenever `pp` or `dt` is
    replaced (set_params assigns `pp`), not every cycle. Each is the sub-expression
    step() evaluated before (`dt / tau * x` is `(dt / tau) * x`), so the floats are the
    same.
    """

    def __init__(self, params: OscillatorParams, dt: float) -> None:
        self._dt = dt
        self.pp = PoolParams.from_params(params)
        self.state = initial_state(self.pp)
        self._sines: list[float] = []  # scratch of step(): sin and cos of the old phases
        self._cosines: list[float] = []

    @property
    def pp(self) -> PoolParams:
        return self._pp

    @pp.setter
    def pp(self, pp: PoolParams) -> None:
        self._pp = pp
        self._derive()

    @property
    def dt(self) -> float:
        return self._dt

    @dt.setter
    def dt(self, dt: float) -> None:
        self._dt = dt
        self._derive()

    def _derive(self) -> None:
        pp, dt = self._pp, self._dt
        self._harmonic = tuple(float(i) for i in range(1, pp.n + 1))  # i = 1..N
        self._a_speed = dt / SPEED_FILTER_TAU
        self._a_gate = dt / pp.gate_tau
        self._a_attack = dt / pp.p_attack_tau
        self._a_filter = dt / pp.p_filter_tau
        self._a_locked = dt / LOCKED_OMEGA_TAU
        self._release = pp.p_release_strides * TWO_PI  # x 1/ω: the release time constant
        self._v_stop = STOP_SPEED_RATIO * pp.standing_speed
        self._boost_slope = pp.boost_gain - 1.0
        self._start_slope = pp.start_gain - 1.0

    def set_params(self, params: OscillatorParams) -> None:
        """New gains/bounds between cycles; the state is kept (N must not change)."""
        pp = PoolParams.from_params(params)
        if pp.n != self.pp.n:
            raise ValueError("oscillator.n cannot change without a reset")
        if not pp.gate_standing:
            self.state.gate = 1.0
        self.pp = pp

    def reset(self) -> None:
        self.state = initial_state(self.pp)

    def predict(self, horizon: float) -> tuple[float, float]:
        """(qhat, qpred) from the current state, without stepping."""
        s = self.state
        a = s.alpha
        qhat = a[0]
        qpred = a[0]
        w_h = s.omega * horizon
        for i, ph in enumerate(s.phi, start=1):
            qhat += a[i] * math.sin(ph)
            qpred += a[i] * math.sin(ph + i * w_h)
        return qhat, qpred

    def step(
        self,
        q: float,
        horizon: float,
        applied: float = 0.0,
        interval: float | None = None,
        hips: int = ALTERNATE,
    ) -> Estimate:
        """One sample: estimate from the current state, then one Euler step."""
        return _estimate(Estimate, self.advance(q, horizon, applied, interval, hips))

    def advance(
        self,
        q: float,
        horizon: float,
        applied: float = 0.0,
        interval: float | None = None,
        hips: int = ALTERNATE,
    ) -> tuple[float, float, float, float, float]:
        """step() with the estimate as a plain tuple (qhat, qpred, p, p_weight, gate):
        what the control law calls every cycle. `applied` (the share of the assistance
        applied at the previous sample), `interval` (the time since it) and `hips`
        (whether the two hips alternate or move together) are the normalised
        variant's; the paper's and robust pools, kept as they were for comparison,
        ignore them and step on the nominal period."""
        s = self.state
        pp = self._pp
        dt = self._dt
        sin = math.sin
        cos = math.cos
        if not s.started:
            s.started = True
            s.q_lp = q
            if pp.init_offset:
                s.alpha[0] = q

        phi = s.phi
        alpha = s.alpha
        omega = s.omega
        harmonic = self._harmonic  # float(k + 1): i * x is the same float as (k + 1) * x
        n = len(phi)
        if len(self._sines) != n:
            self._sines = [0.0] * n
            self._cosines = [0.0] * n
        sines = self._sines
        cosines = self._cosines
        w_h = omega * horizon
        qhat = alpha[0]
        qpred = alpha[0]
        for k in range(n):
            ph = phi[k]
            sp = sin(ph)
            sines[k] = sp
            cosines[k] = cos(ph)
            a = alpha[k + 1]
            qhat += a * sp
            qpred += a * sin(ph + harmonic[k] * w_h)
        p = q - qhat

        # --- robust: walking detector, gate and filtered |p| (paper: g = 1, raw |p|) ---
        g = 1.0
        was_walking = s.walking
        if pp.gate_standing:
            dq = q - s.q_lp
            speed = dq / SPEED_FILTER_TAU  # d/dt of the low-passed q
            s.q_lp += self._a_speed * dq
            moving = abs(speed) > pp.standing_speed
            still = 0.0 if moving else s.still + dt
            if pp.stop_detect:
                # the leg is still while the pool expects it to move fast: a stop
                mismatch = 0.0
                if not moving:
                    # d(qhat)/dt at the learnt frequency: the speed the pool expects
                    # (only needed while the leg is still)
                    vhat = 0.0
                    for k in range(n):
                        vhat += harmonic[k] * alpha[k + 1] * cosines[k]
                    vhat *= omega
                    if abs(vhat) > self._v_stop:
                        mismatch = s.mismatch + dt
                s.mismatch = mismatch
                if mismatch >= pp.stop_tau:
                    still = max(still, pp.activity_tau)
            s.still = still
            walking = s.walking = still < pp.activity_tau
            if walking and not was_walking:
                # a start: assistance is earned by tracking, however long the user stood
                s.p_filt = max(s.p_filt, P_START)
                s.since_start = 0.0
            g = s.gate = s.gate + self._a_gate * ((1.0 if walking else 0.0) - s.gate)
        # ω within its bounds (it is, with clamp_omega): the stride period of the rules
        # below (the test first: min(max()) costs two calls, and ω is nearly always in)
        omega_min = pp.omega_min
        omega_max = pp.omega_max
        if omega_min <= omega <= omega_max:
            omega_b = omega
        else:
            omega_b = min(max(omega, omega_min), omega_max)
        abs_p = abs(p)
        if pp.filter_p:
            p_f = s.p_filt
            if abs_p > p_f:
                a_f = self._a_attack  # dt / p_attack_tau
            elif pp.release_per_stride:
                a_f = dt / (self._release / omega_b)  # a fixed part of a stride
            else:
                a_f = self._a_filter  # dt / p_filter_tau
            p_w = s.p_filt = p_f + a_f * (abs_p - p_f)
        else:
            p_w = abs_p

        # --- explicit Euler, every derivative at the old state ---
        if pp.scale_gains:
            r = omega / pp.gain_omega_ref
            kp = pp.k_phi * r * p * g
            ka = pp.k_alpha * r * p
            ko = pp.k_omega * (r * r)
        else:
            kp = pp.k_phi * p * g
            ka = pp.k_alpha * p
            ko = pp.k_omega
        if pp.error_boost:
            x = p_w / pp.boost_p
            b = 1.0 + self._boost_slope * (x if x < 1.0 else 1.0)  # min(1, |p|_f / boost_p)
            ka = ka * b
        if pp.start_boost:
            # annealed: start_gain at each start, back to the plain gains within strides
            f = 1.0 + self._start_slope * math.exp(-s.since_start / pp.start_strides)
            kp = kp * f
            ka = ka * f
            ko = ko * f
            s.since_start += dt * omega_b / TWO_PI
        ka_i = ka * g
        d_alpha = dt * ka_i  # dt * ka_i * sin(phi_i) is (dt * ka_i) * sin(phi_i)
        omega_new = omega + dt * ko * p * g * cosines[0]
        alpha[0] += dt * ka

        # One pass over the oscillators: the Euler step of oscillator i, then what the
        # robust additions do with oscillator i alone on the new state (positive
        # amplitude; the lock guard's test, in the order i = 2..N; whether a clamp has
        # anything to do). The re-seat and the clamps follow: the same operations in
        # the same order as one pass per addition, with one loop instead of three.
        positive = pp.positive_amplitude
        guard = pp.lock_guard
        clamp = pp.clamp_omega
        amax = pp.amplitude_max
        a_min = pp.lock_min_amplitude
        j_lock = 0
        a_lock = 0.0
        beyond = False  # an amplitude or phase the clamps may change (NaN counts)
        for k in range(n):
            ph = phi[k] + dt * (harmonic[k] * omega + kp * cosines[k])
            a = alpha[k + 1] + d_alpha * sines[k]
            if positive and a < 0.0:
                a = -a  # the same qhat with a positive amplitude
                ph += math.pi
            phi[k] = ph
            alpha[k + 1] = a
            if guard:
                # oscillator j >= 2 carries clearly more than the first: locked to ω/j
                if k == 0:
                    a_lock = pp.lock_ratio * a
                elif a > a_lock and a > a_min and harmonic[k] * omega_new <= omega_max:
                    j_lock = k + 1
                    a_lock = a
            if clamp and not (-amax <= a <= amax and -TWO_PI <= ph <= TWO_PI):
                beyond = True
        omega = omega_new

        # --- robust additions on the new state ---
        if j_lock:
            # lock_guard: oscillator j*i carries harmonic i of the true stride: re-seat
            omega = j_lock * omega
            for k in range(n):
                src = j_lock * (k + 1)
                if src <= n:
                    phi[k] = phi[src - 1]
                    alpha[k + 1] = alpha[src]
                else:
                    phi[k] = (k + 1) * phi[0]
                    alpha[k + 1] = 0.0
            s.relocks += 1
        if clamp:
            if not omega_min <= omega <= omega_max:
                omega = min(max(omega, omega_min), omega_max)
            if beyond or j_lock:  # otherwise nothing is beyond a bound
                for k in range(n):
                    a = alpha[k + 1]
                    if a > amax:
                        alpha[k + 1] = amax
                    elif a < -amax:
                        alpha[k + 1] = -amax
                    ph = phi[k]
                    if ph > TWO_PI or ph < -TWO_PI:
                        phi[k] = math.fmod(ph, TWO_PI)
        if pp.restart_on_stop:
            if s.walking and g > 0.9 and p_w < LOCKED_FRACTION * alpha[1]:
                s.omega_locked += self._a_locked * (omega - s.omega_locked)
                s.locked_once = True
            elif was_walking and not s.walking and s.locked_once:  # the user stopped
                s.locked_once = False
                omega = s.omega_locked
                s.gate = 0.0  # amplitudes are zero: nothing left to fade, stop learning
                for k in range(n):
                    phi[k] = 0.0
                    alpha[k + 1] = 0.0
        s.omega = omega
        if pp.relative_w:
            # the match relative to the learnt amplitude: p_max applies at w_amplitude_ref
            a1 = abs(alpha[1])
            p_w = p_w * pp.w_amplitude_ref / (AMPLITUDE_FLOOR if a1 < AMPLITUDE_FLOOR else a1)
        return qhat, qpred, p, p_w, g


def pool_class(params: OscillatorParams) -> type[OscillatorPool] | type[NormalisedPool]:
    """The estimator class of `params.variant`."""
    return NormalisedPool if params.variant == "normalised" else OscillatorPool


def make_pool(params: OscillatorParams, dt: float) -> OscillatorPool | NormalisedPool:
    """The estimator of `params.variant` for one joint."""
    return pool_class(params)(params, dt)
