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

    ρ² = lowpass[c (q(t) - q(t - T))²] / (2 lowpass[(q - α_0)²] + 2 meas_noise²)

(0 for a periodic angle, about 1 for one unrelated to the angle a stride ago; low passes
over RHO_STRIDES), with T a stride as ω times it or as the phase does (the time since
φ_1 was a cycle behind), whichever repeats better: the assistance shifts the leg's
timing, which the phase takes up within a fraction of a stride and ω only over
lock_strides. The assistance changes the leg's path too, and the estimator is told
the share w_A the law applied: c = 1 - (w_A(t) - w_A(t - T)) where more is applied
than a stride ago (an onset compared with the unassisted stride before it is no change
of gait), else 1 (assistance falls when the prediction fails, as at a change of gait:
that is no excuse). ω learns at the same c, so that the phase the assistance's rise
adds to the leg goes to φ, not into an overshoot of ω; and only once the pool has
carried a stride's amplitude for PHASE_FIRST_STRIDES (the phase of a pool that has just
found a stride is anywhere, and its error drags ω either way: the phase locks first,
as the faster loop). Walking also needs the
fundamental to carry at least amplitude_min and to dominate every harmonic (a pool
locked to ω_true / j has its harmonic j above the fundamental). Once that harmonic
carries RESEAT_RATIO x the fundamental after a stride of learning (the fit of a partial
stride is no evidence) the pool is re-seated: ω x j, oscillator j i becomes oscillator
i. The gate opens only while ρ <= periodicity_max and both hold (over GATE_STRIDES) and
closes as fast. Standing still, sitting, standing up or sitting down never repeat at a
stride's lag, so they get no assistance however well the pool follows the angle. What
does repeat without being walking (a chair-stand test, a leg swung while seated) flexes
the hip beyond any gait: walking also needs that the hip was not held beyond FLEXION_MAX
(for POSTURE_HOLD) within the last stride; held there the pool starts anew at the cadence
last walked, and ω is not learnt until the hip has been upright for a stride (a squat is
no stride). A leg stopped where the stride passes (late stance, for up to 0.4 s at a
patient's slow cadence) matches the angle a stride ago: walking also needs the leg to
move, over a tenth of a stride, at least MOTION_MIN of what it moved a stride ago (a
leg that fails that is still, and the gate closes within STILL_S), and what sees a stop
(the comparison, the gate's closing) reacts no slower than at REACT_HZ. With two hips,
walking also needs them to alternate (`hips`, from ControlLaw: a chair stand from a
high seat never passes FLEXION_MAX, and one leg cannot tell it from a stair stride), and
while they move together the pool starts anew at the cadence last walked, as when held
beyond FLEXION_MAX (a sit from a high seat, learnt as a stride, dragged ω to its lower
bound; a rise, learnt as 45° of amplitude, was still in the pool a stride into the walk
after it, and the walk took four strides to assist).
While the periodicity test fails the memory n is back at FASTEST_STRIDES (the pool
relearns from scratch), and once the leg is still (no amplitude left) ω is the one
averaged over the last stride walked: the next start is expected at the user's own
cadence. A sample whose |p| exceeds
OUTLIER_SIGMA x the RMS innovation (with meas_noise) while walking is a sensor spike: it
teaches nothing. w_A itself is the law's: p_weight is the RMS innovation over
P_WEIGHT_STRIDES, judged against assistance.p_max; its low pass runs at c too (the
assistance's rise moves the leg off the path learnt without it), but at no less than
SAME_MIN_P of its rate (a stop at an onset must still withdraw the assistance).

Parameters: n, omega_init, omega_min, omega_max (shared with the other variants),
meas_noise, lock_strides, shape_strides, periodicity_max, amplitude_min.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from controller.bilateral import ALTERNATE, TOGETHER
from controller.config import OscillatorParams

TWO_PI = 2.0 * math.pi
_sin, _cos, _sqrt, _fmod = math.sin, math.cos, math.sqrt, math.fmod
SQRT2 = math.sqrt(2.0)
OUTLIER_SIGMA = 6.0  # |p| beyond 6 RMS innovations while walking: a sensor spike
GATE_STRIDES = 0.25  # the gate opens or closes fully within a quarter stride
RHO_STRIDES = 0.3  # the periodicity test's low passes, strides
P_WEIGHT_STRIDES = 0.25  # the RMS innovation for w_A, strides
SAME_MIN_P = 0.5  # the least share of the innovation that counts while assistance rises
FASTEST_STRIDES = 0.5  # the waveform is not learnt from less than half a stride
# The stop is found no slower than at this stride frequency: at a patient's cadence
# (0.45-0.7 Hz) windows in strides take seconds. It sets the periodicity comparison's
# low passes and the gate's closing (it still opens at the stride's pace); not the
# innovation for w_A, which the assistance's own rise raises (faster, it withdrew the
# assistance at onsets in closed loop)
REACT_HZ = 1.0
# A walking leg moves: over RATE_STRIDES, in the mean square (over the periodicity
# window), at least MOTION_MIN of what it moved a stride ago. A leg stopped where the
# stride passes (late stance, at a slow cadence for up to 0.4 s) matches the angle a
# stride ago but no longer moves. Only less motion counts: more is a faster or assisted
# stride, and noise adds motion (it can hide a stop, never end a walk). Walking, with
# the gate open, moved at least 0.42 of a stride ago on every family but the stop ramps
# (the change from stairs to level walking included); at 0.5 the re-lock after stairs
# failed in closed loop
RATE_STRIDES = 0.1
MOTION_MIN = 0.3
# A leg found still (the test above) loses the assistance within STILL_S, not over the
# gate's quarter stride: found 0.22-0.27 s after a stop at the standing posture (where a
# slow stride turns), the gate's own pace left assistance 0.4-0.5 s after the stop. A
# still leg is no stride to lose, and walking never failed the test with the gate open
STILL_S = 0.1
# ω is learnt only once the pool has carried a stride's amplitude for this long: before,
# the phase of a pool that has just found a stride is anywhere, and e cos φ_1 drags ω
# either way (from 0.71 to 0.50 Hz for the user's 0.83 in the first 1.5 strides after a
# rise). The phase loop settles far faster than ω's; a quarter stride lets it pull in.
# Chosen on the families, seeds 0-3 (0.1-0.35 all lowered the mean onset, 2.60 -> 2.29-2.40
# strides); checked on seeds 4-7 (mean onset 2.78 -> 2.37, worst 4.77 -> 4.49)
PHASE_FIRST_STRIDES = 0.25
MAX_STEP_PERIODS = 4.0  # the longest Euler step, in control periods
# the per-sample forms of the constants above
OUTLIER_SIGMA2 = OUTLIER_SIGMA**2
INV_GATE_STRIDES = 1.0 / GATE_STRIDES
INV_RHO_STRIDES = 1.0 / RHO_STRIDES
INV_P_WEIGHT_STRIDES = 1.0 / P_WEIGHT_STRIDES
INV_TWO_PI = 1.0 / TWO_PI
# No gait flexes the hip this far: level walking peaks at 25-35°, stair ascent at ~63°
# (Riener, Rabuffetti & Frigo 2002, Gait & Posture 15:32, flexing more on steeper
# stairs; Protopapadaki et al. 2007, Clin Biomech 22:203), while sitting is ~85° and a
# rise from a chair passes 95-100° at seat-off (Janssen, Bussmann & Stam 2002, Phys Ther
# 82:866; Schenkman et al. 1990, Clin Biomech 5:173). The joint zero is the upright hip.
FLEXION_MAX = math.radians(80.0)
POSTURE_HOLD = 0.05  # s beyond it: longer than a sensor spike, far shorter than a sit
# Nor does any gait hold the hip this flexed on average over a stride: level walking about
# 10-15°, stair ascent about 35° (42° on Riener et al.'s steepest, 42° stairs), a severe
# crouch gait about 46° (Steele et al. 2010, J Biomech 43:2099), about 10° more with a
# walker in front.
# A hip whose learnt stride mean α_0 is beyond it is seated: a high seat or a stool
# holds it at 60-80° (below FLEXION_MAX), and legs swung from there alternate at a
# stride's pace as walking does (assisted at 60-70° with up to 16° of assistance
# position). Walking again needs α_0 back below MEAN_FLEXION_ON: a gait whose mean
# wanders about the bound would switch its assistance on and off mid-walk
MEAN_FLEXION_MAX = math.radians(58.0)
MEAN_FLEXION_ON = math.radians(55.0)
RESEAT_RATIO = 2.0  # harmonic j above twice the fundamental: locked to ω_true / j (in hip
# gait the second harmonic is below a third of the fundamental; any fit of a partial
# stride early in a start can briefly put a harmonic just above it)


@dataclass(slots=True)
class NormalisedState:
    phi: list[float]
    omega: float
    alpha: list[float]  # alpha[0] the offset, alpha[1..N] the amplitudes
    num: float = 0.0  # lowpass (q(t) - q(t - T))², T = 2π/ω
    num_p: float = 0.0  # lowpass (q(t) - q(t - T'))², T' a cycle of φ_1 ago
    motion: float = 0.0  # lowpass (q(t) - q(t - RATE_STRIDES T))²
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
    upright: float = 1.0  # strides since the hip was last held beyond FLEXION_MAX (at a
    # reset none is known: a seated hip is found within POSTURE_HOLD, long before a stride)
    flexed: float = 0.0  # s for which it has been beyond it
    perched: bool = False  # the stride mean is beyond MEAN_FLEXION_MAX (until _ON)
    history: list[float] = field(default_factory=list)  # ring buffer of q, one per sample
    applied: list[float] = field(default_factory=list)  # ... and of the assistance's share
    moved: list[float] = field(default_factory=list)  # ... and of the motion
    phases: list[float] = field(default_factory=list)  # ... and of the unwrapped φ_1
    head: int = 0
    cycle: float = 0.0  # φ_1 unwrapped (rad)
    count: int = 0  # samples since the start
    tail: int = 0  # the sample (count) one estimated stride ago: φ_1 then = cycle - 2π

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
        # what advance() reads every sample, in one tuple (one load, not fourteen)
        self._k = (self.r, self.a_min, self.a_min2, self.wn_t, self.shape_strides,
                   self.omega_min, self.omega_max, 2.0 * self.rho2_max, self.n, self.size,
                   self.kk, self.inv_k, self._sines, self._cosines)  # fmt: skip

    def _initial(self) -> NormalisedState:
        om = min(max(self.params.omega_init, self.omega_min), self.omega_max)
        return NormalisedState(
            phi=[0.0] * self.n,
            omega=om,
            omega_walk=om,
            alpha=[0.0] * (self.n + 1),
            history=[0.0] * self.size,
            applied=[0.0] * self.size,
            moved=[0.0] * self.size,
            phases=[0.0] * self.size,
        )

    def set_params(self, params: OscillatorParams) -> None:
        """New parameters between cycles; the state is kept (N must not change)."""
        if params.n != self.n:
            raise ValueError("oscillator.n cannot change without a reset")
        size = self.size
        self._set(params)
        s = self.state
        # within the new bounds at once: the stride ago is looked up at ω, in a memory
        # of q sized for omega_min (an ω below a raised omega_min indexed beyond it)
        s.omega = min(max(s.omega, self.omega_min), self.omega_max)
        s.omega_walk = min(max(s.omega_walk, self.omega_min), self.omega_max)
        if self.size != size:  # omega_min changed: a longer or shorter memory of q
            s.history = [s.history[(s.head - 1) % size]] * self.size
            s.applied = [s.applied[(s.head - 1) % size]] * self.size
            s.moved = [s.motion] * self.size
            s.phases = [s.cycle] * self.size
            s.head = s.count = s.tail = 0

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

    def step(
        self,
        q: float,
        horizon: float,
        applied: float = 0.0,
        interval: float | None = None,
        hips: int = ALTERNATE,
    ) -> tuple[float, float, float, float, float]:
        return self.advance(q, horizon, applied, interval, hips)

    def advance(
        self,
        q: float,
        horizon: float,
        applied: float = 0.0,
        interval: float | None = None,
        hips: int = ALTERNATE,
    ) -> tuple[float, float, float, float, float]:
        """One sample: (qhat, qpred, p, p_weight, gate) from the current state, then
        one Euler step. `applied`: the share of the assistance the law applied at the
        previous sample (w_A, 0 while assistance is off), 0..1. `interval`: the time
        since the previous sample (s; None: one period), the step's length.
        `hips`: whether this hip and the other alternate, move together or neither
        (controller/bilateral.py; ALTERNATE where there is no other hip)."""
        s = self.state
        dt = nominal = self.dt
        if interval is not None and interval != dt and interval > 0.0:
            # a late SYNC: the estimator's clock is the user's, not the sample count. The
            # gains were derived for steps far below a stride; a stall beyond
            # MAX_STEP_PERIODS is a fault for the supervisor, not a step to take whole
            dt = interval if interval < MAX_STEP_PERIODS * dt else MAX_STEP_PERIODS * dt
        sin, cos = _sin, _cos
        (r, a_min, a_min2, wn_t, shape_strides, om_min, om_max, rho2x2, n, size, kk, inv_k,
         sines, cosines) = self._k  # fmt: skip
        if not s.started:
            s.started = True
            s.alpha[0] = q
            s.history = [q] * size
        phi, alpha, om = s.phi, s.alpha, s.omega
        w_h = om * horizon
        qhat = qpred = alpha[0]
        a_sum = 0.0
        a1 = alpha[1]
        # the fundamental dominates hip flexion: a harmonic j carrying more than the
        # fundamental means the pool is locked to ω_true / j (re-seated below)
        j_lock, a_top = 0, a1
        for k, ph in enumerate(phi):
            sp = sin(ph)
            sines[k] = sp
            cosines[k] = cos(ph)
            a = alpha[k + 1]
            qhat += a * sp
            qpred += a * sin(ph + kk[k] * w_h)
            a_sum += a
            if a > a_top:  # the first of equals
                j_lock, a_top = k + 1, a
        p = q - qhat
        spt = om * INV_TWO_PI  # strides per second
        sps = dt * spt  # strides per sample

        # --- the walking mode: does the angle repeat from one stride to the next? ---
        # "A stride ago" twice: as ω times it, and as the phase does (the sample where
        # φ_1 was a cycle behind). The assistance shifts the leg's timing at once, which
        # the phase follows within a fraction of a stride and ω only over lock_strides;
        # the test passes on either reading.
        hist, shares, phases = s.history, s.applied, s.phases
        head = s.head
        per = 1.0 / (nominal * spt)  # samples of the nominal period per stride
        # a stride ago as ω times it; in (-size, size): Python's index wraps
        lag_w = head - int(per + 0.5)
        count = s.count
        tail = s.tail
        if tail <= count - size:
            tail = count - size + 1
        cycle = s.cycle
        target = cycle - TWO_PI
        while tail + 1 < count and phases[(tail + 1) % size] <= target:
            tail += 1
        s.tail = tail
        lag_p = tail % size
        # The assistance moves the leg too: where more of it is applied than a stride
        # ago, part of the difference is the device's own doing (an onset compared with
        # the unassisted stride before it is no change of gait), and the comparison
        # counts only for the share that was there then. Less assistance than a stride
        # ago is no excuse: it falls when the prediction fails, as at a change of gait.
        rise = applied - shares[lag_p]
        same = 1.0 - rise if rise > 0.0 else 1.0
        d = q - hist[lag_w]
        d_p = q - hist[lag_p]
        v = q - hist[head - int(RATE_STRIDES * per + 0.5)]  # over RATE_STRIDES
        hist[head] = q
        shares[head] = applied
        phases[head] = cycle
        s.head = head + 1 if head + 1 < size else 0
        s.count = count + 1
        a_rho = sps * INV_RHO_STRIDES
        # strides per sample for what sees a stop: no fewer than at REACT_HZ
        sps_r = sps if spt > REACT_HZ else dt * REACT_HZ
        a_r = sps_r * INV_RHO_STRIDES
        a_same = a_r * same
        num = s.num
        num = s.num = num + a_same * (d * d - num)
        num_p = s.num_p
        num_p = s.num_p = num_p + a_same * (d_p * d_p - num_p)
        if num_p < num:
            num = num_p
        x0 = q - alpha[0]
        den = s.den
        den = s.den = den + a_rho * (x0 * x0 - den)
        e2 = s.e2
        p2 = p * p
        spike = s.walking and p2 > OUTLIER_SIGMA2 * (e2 + r)
        if not spike:
            # the assistance's rise moves the leg off the path learnt without it, as it
            # should (towards qpred): that innovation counts for the share that was there
            # a stride ago as well, but at least for SAME_MIN_P, so that a stop at an onset
            # (which the discounted periodicity test cannot see) still withdraws it
            a_e = same if same > SAME_MIN_P else SAME_MIN_P
            s.e2 = e2 + sps * INV_P_WEIGHT_STRIDES * a_e * (p2 - e2)
        periodic = num <= rho2x2 * (den + r)
        # a still leg is no stride, wherever it stands: it moves far less than then
        moved = s.moved
        motion = s.motion
        motion = s.motion = motion + a_r * (v * v - motion)
        m_ago = moved[lag_w]
        m_p = moved[lag_p]
        if m_p < m_ago:
            m_ago = m_p
        moved[head] = motion
        still = motion < MOTION_MIN * m_ago
        if still:
            periodic = False
        # a hip flexed beyond any gait's within the last stride is sitting, standing up
        # or sitting down, however periodic (a chair-stand test repeats at 0.4-0.8 Hz)
        if q < FLEXION_MAX:
            s.flexed = 0.0
            upright = s.upright + sps
        else:  # held beyond: a spike there (at the top of a stair stride) is no posture
            flexed = s.flexed = s.flexed + dt
            upright = 0.0 if flexed >= POSTURE_HOLD else s.upright + sps
        s.upright = upright
        # both hips moving together is standing up, sitting down or a squat, however
        # periodic and whatever the flexion (a chair stand from a high seat peaks below
        # FLEXION_MAX). It closes the gate, and the pool starts anew meanwhile (below)
        a0 = alpha[0]
        perched = s.perched = a0 > MEAN_FLEXION_MAX or (s.perched and a0 >= MEAN_FLEXION_ON)
        walking = (
            periodic
            and a1 >= a_min
            and not j_lock
            and upright >= 1.0
            and hips == ALTERNATE
            and not perched
        )
        s.walking = walking
        gate = s.gate
        if walking:
            g = gate + sps * INV_GATE_STRIDES
            s.gate = g if g < 1.0 else 1.0
        else:
            close = sps_r * INV_GATE_STRIDES
            if still and dt / STILL_S > close:  # a leg that has stopped: within STILL_S
                close = dt / STILL_S
            g = gate - close
            s.gate = g if g > 0.0 else 0.0

        # --- learning, gains from the settling times ---
        memory = s.memory + sps if periodic else FASTEST_STRIDES
        if memory > shape_strides:
            memory = shape_strides
        s.memory = memory
        phi1 = phi[0]
        if spike:
            s.spikes += 1
            for k in range(n):
                phi[k] += dt * kk[k] * om
        else:
            wn = wn_t * spt
            lam = a1 * a1 / (a1 * a1 + a_min2) if a1 > 0.0 else 0.0
            e = p / (a_sum if a_sum > a_min else a_min)
            kp = 2.0 * SQRT2 * wn * lam * e
            # ω is the user's cadence: the phase the assistance's rise adds to the leg
            # is the phase's to take up, not ω's (ω would overshoot and ring for strides)
            om_new = om + dt * 2.0 * wn * wn * lam * same * e * cosines[0]
            # nor is a posture (standing up, a squat) a stride; and the phase locks first
            if upright < 1.0 or s.active < PHASE_FIRST_STRIDES:
                om_new = om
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
        s.cycle = cycle + phi[0] - phi1
        # strides (at the estimated ω) for which the pool has carried a stride's amplitude
        s.active = s.active + sps if a_top >= a_min else 0.0
        if (
            j_lock
            and s.active >= 1.0
            and a_top > RESEAT_RATIO * max(a1, a_min)
            and j_lock * om <= om_max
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
            # φ_1 a stride ago: that of oscillator j, which ran j times faster
            shift = phi[0] - j_lock * old_phi[0]
            s.cycle = j_lock * s.cycle + shift
            for i in range(size):
                phases[i] = j_lock * phases[i] + shift
        if walking:
            s.omega_walk += sps * (om - s.omega_walk)  # over a stride
        elif a_top < a_min:
            # a still leg: no stride to lock to. The next start is expected at the
            # cadence the user last walked with, not wherever the stop ramp left ω
            om = s.omega_walk
        if upright == 0.0 or hips == TOGETHER:
            # held beyond any gait's flexion, or both hips moving together: no stride of
            # the user's is being learnt. The pool starts anew from this posture, at the
            # cadence last walked (a squat taught as a stride dragged ω to its lower
            # bound, and the walk after it first assisted after 5.4 strides; a rise from a
            # chair, learnt as 45° of amplitude, left the walk after it predicted 16° RMS
            # off)
            om = s.omega_walk
            alpha[0] = q
            for k in range(1, n + 1):
                alpha[k] = 0.0
        if om < om_min:
            om = om_min
        elif om > om_max:
            om = om_max
        s.omega = om
        if phi[0] > TWO_PI:  # once a stride: sin and cos keep their precision meanwhile
            for k in range(n):
                phi[k] = _fmod(phi[k], TWO_PI)
        return qhat, qpred, p, _sqrt(s.e2), gate
