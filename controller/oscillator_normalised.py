"""The "normalised" oscillator variant: amplitude-normalised adaptive oscillators whose
gains follow from settling times in strides, and a walking mode from the periodicity of
the hip angle (docs/oscillators.md explains the choice and the parameters).

Estimate, as the other variants (N oscillators, φ_k, ω, α):

    qhat  = α_0 + sum_k α_k sin φ_k,   qpred = α_0 + sum_k α_k sin(φ_k + k ω horizon)
    p     = q - qhat,  e = p / A,  A = max(sum_k α_k, amplitude_min)

Learning (explicit Euler at the control period, derivatives at the old state):

    dφ_k/dt = k ω + K_φ λ e cos φ_k        dω/dt = K_ω λ e cos φ_1
    dα_0/dt = K_α p / 2                    dα_k/dt = (K_α / k) p sin φ_k

The gains are derived, not tuned. For q = A sin θ the normalised error is e ≈ cos²φ (θ -
φ), ½ (θ - φ) over a stride, so phase and frequency form a second-order loop
s² + (K_φ/2) s + K_ω/2 with ω_n² = K_ω/2 and 2 ζ ω_n = K_φ/2. With ζ = 1/√2 it settles
(to 2 %) in 4 / (ζ ω_n) = lock_strides strides: ω_n = 4√2 / (lock_strides T),
K_φ = 2√2 ω_n, K_ω = 2 ω_n², T = 2π/ω the stride period. The amplitudes converge at
K_α/2 (sin² averages ½): K_α = 2 / (T n), n the strides of memory, growing from
FASTEST_STRIDES at each (re)start to shape_strides (a running mean of all the strides
since the start, then an exponential window: the schedule of a recursive least-squares
fit with forgetting). Harmonic k learns k times slower: hip flexion is dominated by its
fundamental (the second harmonic is below a third of it), so at a start the fundamental
takes the stride before a harmonic can (equal rates let the fit of the first partial
stride put it in a harmonic). λ = α_1² / (α_1² + amplitude_min²) keeps phase and ω
still while there is no stride to lock to (standing: only sway and noise). A normalised error is
what makes one set of gains fit 30° of level walking and 60° of stairs alike.

Walking is a mode, not a threshold on speed: the user walks while the hip angle repeats
from one estimated stride to the next,

    ρ² = lowpass[(q(t) - q(t - T))²] / (2 lowpass[(q - α_0)²] + 2 meas_noise²)

(0 for a periodic angle, about 1 for one unrelated to the angle a stride ago; low passes
over RHO_STRIDES), the fundamental carries at least amplitude_min and dominates every
harmonic (a pool locked to ω_true / j has its harmonic j above the fundamental). Once
that harmonic carries RESEAT_RATIO x the fundamental after a stride of learning (the fit
of a partial stride is no evidence) the pool is re-seated: ω x j, oscillator j i becomes
oscillator i. The gate
opens only while ρ <= periodicity_max and both hold (over GATE_STRIDES) and closes as
fast. Standing still, sitting, standing up or sitting down never repeat at a stride's
lag, so they get no assistance however well the pool follows the angle; while the test
fails the memory n is back at FASTEST_STRIDES (the pool relearns from scratch), and once
the leg is still (no amplitude left) ω is the one averaged over the last stride walked:
the next start is expected at the user's own cadence. A sample whose |p| exceeds
OUTLIER_SIGMA x the RMS innovation (with meas_noise) while walking is a sensor spike: it
teaches nothing. w_A itself is the law's: p_weight is the RMS innovation over
P_WEIGHT_STRIDES, judged against assistance.p_max.

Parameters: n, omega_init, omega_min, omega_max (shared with the other variants),
meas_noise, lock_strides, shape_strides, periodicity_max, amplitude_min.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from controller.config import OscillatorParams

TWO_PI = 2.0 * math.pi
SQRT2 = math.sqrt(2.0)
OUTLIER_SIGMA = 6.0  # |p| beyond 6 RMS innovations while walking: a sensor spike
GATE_STRIDES = 0.25  # the gate opens or closes fully within a quarter stride
RHO_STRIDES = 0.3  # the periodicity test's low passes, strides
P_WEIGHT_STRIDES = 0.25  # the RMS innovation for w_A, strides
FASTEST_STRIDES = 0.5  # the waveform is not learnt from less than half a stride
RESEAT_RATIO = 2.0  # harmonic j above twice the fundamental: locked to ω_true / j (in hip
# gait the second harmonic is below a third of the fundamental; any fit of a partial
# stride early in a start can briefly put a harmonic just above it)


@dataclass
class NormalisedState:
    phi: list[float]
    omega: float
    alpha: list[float]  # alpha[0] the offset, alpha[1..N] the amplitudes
    num: float = 0.0  # lowpass (q(t) - q(t - T))²
    den: float = 0.0  # lowpass (q - α_0)²
    e2: float = 1.0  # lowpass p² (rad²); starts large: no assistance at reset
    memory: float = FASTEST_STRIDES  # strides the amplitudes average over
    gate: float = 0.0
    walking: bool = False
    started: bool = False
    spikes: int = 0
    omega_walk: float = 0.0  # ω averaged over the last stride while walking
    active: float = 0.0  # strides with an amplitude of at least amplitude_min
    relocks: int = 0  # re-seats of a pool locked to a fraction of the stride
    history: list[float] = field(default_factory=list)  # ring buffer of q, one per sample
    head: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


class NormalisedPool:
    """The normalised variant for one joint, with the interface of OscillatorPool."""

    def __init__(self, params: OscillatorParams, dt: float) -> None:
        self.dt = dt
        self._set(params)
        self.state = self._initial()

    def _set(self, params: OscillatorParams) -> None:
        self.params = params
        self.n = params.n
        self.omega_min, self.omega_max = params.omega_min, params.omega_max
        self.r = params.meas_noise**2
        self.wn_t = 4.0 * SQRT2 / params.lock_strides  # ω_n x T
        self.shape_strides = max(params.shape_strides, FASTEST_STRIDES)
        self.rho2_max = params.periodicity_max**2
        self.a_min = params.amplitude_min
        self.a_min2 = params.amplitude_min**2
        self.size = math.ceil(TWO_PI / self.omega_min / self.dt) + 2
        self.kk = tuple(float(k) for k in range(1, self.n + 1))
        self.inv_k = tuple(1.0 / k for k in self.kk)
        self._sines = [0.0] * self.n  # scratch: sin and cos of the old phases
        self._cosines = [0.0] * self.n

    def _initial(self) -> NormalisedState:
        om = min(max(self.params.omega_init, self.omega_min), self.omega_max)
        return NormalisedState(
            phi=[0.0] * self.n,
            omega=om,
            omega_walk=om,
            alpha=[0.0] * (self.n + 1),
            history=[0.0] * self.size,
        )

    def set_params(self, params: OscillatorParams) -> None:
        """New parameters between cycles; the state is kept (N must not change)."""
        if params.n != self.n:
            raise ValueError("oscillator.n cannot change without a reset")
        size = self.size
        self._set(params)
        if self.size != size:  # omega_min changed: a longer or shorter memory of q
            s = self.state
            s.history = [s.history[(s.head - 1) % size]] * self.size
            s.head = 0

    def reset(self) -> None:
        self.state = self._initial()

    def predict(self, horizon: float) -> tuple[float, float]:
        """(qhat, qpred) from the current state, without stepping."""
        s = self.state
        a = s.alpha
        qhat = qpred = a[0]
        w_h = s.omega * horizon
        for k, ph in enumerate(s.phi, start=1):
            qhat += a[k] * math.sin(ph)
            qpred += a[k] * math.sin(ph + k * w_h)
        return qhat, qpred

    def step(self, q: float, horizon: float) -> tuple[float, float, float, float, float]:
        return self.advance(q, horizon)

    def advance(self, q: float, horizon: float) -> tuple[float, float, float, float, float]:
        """One sample: (qhat, qpred, p, p_weight, gate) from the current state, then
        one Euler step."""
        s = self.state
        dt = self.dt
        sin, cos = math.sin, math.cos
        n = self.n
        if not s.started:
            s.started = True
            s.alpha[0] = q
            s.history = [q] * self.size
        phi, alpha, om = s.phi, s.alpha, s.omega
        kk = self.kk
        inv_k = self.inv_k
        sines, cosines = self._sines, self._cosines
        w_h = om * horizon
        qhat = qpred = alpha[0]
        a_sum = 0.0
        for k in range(n):
            ph = phi[k]
            sp = sin(ph)
            sines[k] = sp
            cosines[k] = cos(ph)
            a = alpha[k + 1]
            qhat += a * sp
            qpred += a * sin(ph + kk[k] * w_h)
            a_sum += a
        p = q - qhat
        period = TWO_PI / om
        spt = 1.0 / period  # strides per second

        # --- the walking mode: does the angle repeat at the estimated stride? ---
        hist = s.history
        size = self.size
        d = q - hist[(s.head - int(period / dt + 0.5)) % size]
        hist[s.head] = q
        s.head = s.head + 1 if s.head + 1 < size else 0
        a_rho = dt * spt / RHO_STRIDES
        s.num += a_rho * (d * d - s.num)
        x0 = q - alpha[0]
        s.den += a_rho * (x0 * x0 - s.den)
        e2 = s.e2
        spike = s.walking and p * p > OUTLIER_SIGMA * OUTLIER_SIGMA * (e2 + self.r)
        if not spike:
            s.e2 = e2 + dt * spt / P_WEIGHT_STRIDES * (p * p - e2)
        periodic = s.num <= self.rho2_max * 2.0 * (s.den + self.r)
        a1 = alpha[1]
        # the fundamental dominates hip flexion: a harmonic j carrying more than the
        # fundamental means the pool is locked to ω_true / j (re-seated below)
        j_lock = 0
        a_top = a1
        for k in range(1, n):
            if alpha[k + 1] > a_top:
                a_top = alpha[k + 1]
                j_lock = k + 1
        walking = periodic and a1 >= self.a_min and not j_lock
        s.walking = walking
        step_g = dt * spt / GATE_STRIDES
        gate = s.gate
        s.gate = min(1.0, gate + step_g) if walking else max(0.0, gate - step_g)

        # --- learning, gains from the settling times ---
        memory = s.memory + dt * spt if periodic else FASTEST_STRIDES
        if memory > self.shape_strides:
            memory = self.shape_strides
        s.memory = memory
        if spike:
            s.spikes += 1
            for k in range(n):
                phi[k] += dt * kk[k] * om
        else:
            wn = self.wn_t * spt
            lam = a1 * a1 / (a1 * a1 + self.a_min2) if a1 > 0.0 else 0.0
            e = p / (a_sum if a_sum > self.a_min else self.a_min)
            kp = 2.0 * SQRT2 * wn * lam * e
            om_new = om + dt * 2.0 * wn * wn * lam * e * cosines[0]
            ka = 2.0 * spt / memory * p
            alpha[0] += dt * 0.5 * ka
            d_a = dt * ka
            for k in range(n):
                ph = phi[k] + dt * (kk[k] * om + kp * cosines[k])
                a = alpha[k + 1] + d_a * sines[k] * inv_k[k]
                if a < 0.0:  # the same qhat with a positive amplitude: the phase and
                    a = -a  # frequency rules assume α_k > 0 and push the wrong way else
                    ph += math.pi
                phi[k] = ph
                alpha[k + 1] = a
            om = om_new
        # strides (at the estimated ω) for which the pool has carried a stride's amplitude
        s.active = s.active + dt * spt if a_top >= self.a_min else 0.0
        if (
            j_lock
            and s.active >= 1.0
            and a_top > RESEAT_RATIO * max(a1, self.a_min)
            and j_lock * om <= self.omega_max
        ):
            # oscillator j*i carries harmonic i of the true stride: it becomes oscillator i
            om = j_lock * om
            old_phi, old_alpha = phi[:], alpha[:]
            for k in range(n):
                src = j_lock * (k + 1)
                if src <= n:
                    phi[k] = old_phi[src - 1]
                    alpha[k + 1] = old_alpha[src]
                else:
                    phi[k] = (k + 1) * old_phi[j_lock - 1]
                    alpha[k + 1] = 0.0
            s.relocks += 1
        if walking:
            s.omega_walk += dt * spt * (om - s.omega_walk)  # over a stride
        elif a_top < self.a_min:
            # a still leg: no stride to lock to. The next start is expected at the
            # cadence the user last walked with, not wherever the stop ramp left ω
            om = s.omega_walk
        if om < self.omega_min:
            om = self.omega_min
        elif om > self.omega_max:
            om = self.omega_max
        s.omega = om
        for k in range(n):
            if phi[k] > TWO_PI:
                phi[k] = math.fmod(phi[k], TWO_PI)
        return qhat, qpred, p, math.sqrt(s.e2), gate
