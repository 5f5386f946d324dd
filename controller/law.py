"""The paper's control law, per joint and for all joints at once.

Pure code: no I/O, no clocks, no threads. Angles in rad at the gear output, torques in
Nm on the motor side.

    tau_T = K_T * (q - q_M)                                   transparency ("paper")
    tau_A = K_A * (qpred - qhat)                              assistance
    w_A   = 0.5 * (1 - tanh((|p| - p_max) / epsilon))         weight
    tau   = sat(tau_T + u, ±torque_limit)                     command, u = w_A * tau_A

The "damped" transparency (the default; TransparencyLaw, derivation in
docs/control-loop.md) adds what a drive with one period of delay needs:

    a     = tanh(w_A tau_A / shift_torque)                    where assistance pushes
    e     = q - q_M + a b                                     set-point at that edge
    e     = e (1 - |a|)      if a e < 0                       gear wind-up: not undone
    tau_T = K_T e + D (q'_f - q'_M) + |a| J_ff N q''_f + F_ff tanh(N q'_f)
            + (1/eta - 1) |u| tanh(q'_f / v_s)                 the gear's loss on u

with u = w_A tau_A, low-passed by assistance.smoothing_tau where that is set (the
assistance as applied).

q'_f is the output velocity low-passed with velocity_tau, q'_M the motor's (its
encoder is finer) by backward difference; after a late cycle's jump the gap's own
low-passed rate stands in for q'_f - q'_M (TransparencyLaw.torque). Inside the play the rotor is a
mass on the spring K_T; D damps it relative to the link, not to the ground, so that it
follows the link instead of braking it, and the assistance is not halved.

Every hip joint gets the oscillator pool and the assistance; every other joint gets
transparency only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.bilateral import ALTERNATE, Alternation
from controller.config import GEAR_RATIO, Params, hip_joint
from controller.oscillators import make_pool, pool_class

MAX_ANGLE = 2.0 * math.pi  # rad: |q| beyond this is a sensor fault, not a hip angle
_isfinite, _tanh = math.isfinite, math.tanh


def transparency_torque(q: float, q_motor: float, k_t: float) -> float:
    return k_t * (q - q_motor)


def assistance_torque(qpred: float, qhat: float, k_a: float) -> float:
    return k_a * (qpred - qhat)


def assistance_weight(p_abs: float, p_max: float, epsilon: float) -> float:
    return 0.5 * (1.0 - math.tanh((p_abs - p_max) / epsilon))


class TransparencyLaw:
    """The transparency torque of one joint, with the velocity filters' state."""

    def __init__(self, params: Params, dt: float, joint_name: str | None = None) -> None:
        """`joint_name`: the joint whose gear it drives (default: the config's first)."""
        self.dt = dt
        self.joint_name = joint_name
        self.set_params(params)
        self.reset()

    def set_params(self, params: Params) -> None:
        t = params.transparency
        self.k_t = t.k_t if t.enabled else None  # None: transparency off
        self.damped = t.variant == "damped"
        self.d_t, self.ff_inertia, self.ff_friction = t.d_t, t.ff_inertia, t.ff_friction
        self.shift = t.backlash if t.assist_shift else 0.0
        self.shift_torque = t.shift_torque
        self.spike_rate = t.spike_rate
        self.velocity_tau = t.velocity_tau
        self.alpha = self.dt / (t.velocity_tau + self.dt)  # backward-Euler first order
        # the gear ratio only scales the feedforward (the rotor turns N times the link);
        # a joint without one in the config takes the drive's, this unit's 448/3
        joints = params.hardware.joints
        joint = next((j for j in joints if j.name == self.joint_name), None)
        if joint is None and joints:
            joint = joints[0]
        self.n = (joint.gear_ratio if joint else None) or GEAR_RATIO
        # The gear loses (1/eta - 1) of the torque it transmits while the motor drives
        # (eta = P_out / P_in, the datasheet's definition) and gives it back as drag when
        # the link drives the motor: friction that grows with the transmitted torque and
        # opposes the rotor's motion. What the assistance transmits is known, w_A tau_A,
        # so its loss is fed forward on the sign of the motion (the same smooth sign as
        # the coulomb feedforward), and the link gets the assistance as commanded.
        eta = joint.gear_efficiency if joint else 1.0
        self.loss = (1.0 / eta - 1.0) if t.ff_gear_loss else 0.0
        self.loss_sign_velocity = t.loss_sign_velocity
        # what torque() reads every sample, in one tuple (one load, not nine)
        self._k = (self.d_t, self.spike_rate, self.shift, self.shift_torque,
                   self.ff_inertia, self.ff_friction, self.n, self.loss,
                   self.loss_sign_velocity)  # fmt: skip

    def reset(self) -> None:
        """Forget the previous sample (after bad feedback: no velocity spike)."""
        self.q_prev: float | None = None
        self.qm_prev = 0.0
        self.v_f = 0.0  # q'_f, rad/s
        self.a_f = 0.0  # q''_f, rad/s^2
        self.v_gap = 0.0  # d(q - q_M)/dt low-passed, rad/s

    def torque(
        self, q: float, q_motor: float, assist: float, interval: float | None = None
    ) -> float:
        """tau_T (Nm motor side) from the angles, the assistance u applied and the time
        since the previous sample (s; None or not positive: one period)."""
        k_t = self.k_t
        if k_t is None:
            self.reset()
            return 0.0
        if not self.damped:
            return k_t * (q - q_motor)
        dt, alpha = self.dt, self.alpha
        if interval is not None and interval > 0.0 and interval != dt:
            # a late SYNC: the samples are further apart, and the velocities say so
            dt = interval
            alpha = dt / (self.velocity_tau + dt)
        d_t, spike_rate, shift, shift_torque, ff_inertia, ff_friction, n, loss, v_s = self._k
        q_prev = self.q_prev
        if q_prev is None:
            v_rel = v_f = a_f = 0.0
        else:
            qm_prev, v_f0 = self.qm_prev, self.v_f
            v_m = (q_motor - qm_prev) / dt
            v_f = v_f0 + alpha * ((q - q_prev) / dt - v_f0)
            a_f = self.a_f + alpha * ((v_f - v_f0) / dt - self.a_f)
            # Two estimates of the relative velocity: v_f - v_m is fine (the motor's
            # encoder) but an interval longer than the one measured (a SYNC delayed on
            # the bus, a drive's own jitter) makes both angles jump and v_m spike; the
            # gap's own rate is immune to that (the rotor moves with the link) but
            # carries the output encoder's coarseness. Where they disagree by more than
            # spike_rate, the jump is taken for such an artefact and the gap's rate,
            # low-passed like q'_f, stands in.
            v_a = v_f - v_m
            gap_rate = ((q - q_motor) - (q_prev - qm_prev)) / dt
            v_gap = self.v_gap = self.v_gap + alpha * (gap_rate - self.v_gap)
            v_rel = v_a if abs(v_a - gap_rate) < spike_rate else v_gap
        self.q_prev, self.qm_prev, self.v_f, self.a_f = q, q_motor, v_f, a_f
        e = q - q_motor
        # a: how far the assistance holds the rotor on one edge of the play (±1 on it)
        a = _tanh(assist / shift_torque) if assist else 0.0
        if shift and a:
            e += a * shift
            if a * e < 0.0:
                e *= 1.0 - abs(a)
        tau = k_t * e + d_t * v_rel
        if ff_inertia and a:
            # On an edge the gear's contact accelerates the rotor along with the link,
            # out of the assistance (6-7 % of it at walking accelerations); inside the
            # play the spring K_T does that, and the filtered acceleration's noise would
            # cost more chatter than the lag it removes (docs/control-loop.md).
            tau += abs(a) * ff_inertia * n * a_f
        if ff_friction:
            tau += ff_friction * _tanh(n * v_f)
        if loss and assist:
            # on a wider sign than the coulomb term's: up to a third of the assistance
            # switched at each reversal of the hip would be chatter
            tau += loss * abs(assist) * _tanh(v_f / v_s)
        return tau


def saturate(tau: float, limit: float) -> float:
    """Clip to ±limit; anything not finite becomes zero torque."""
    if not math.isfinite(tau):
        return 0.0
    if tau > limit:
        return limit
    if tau < -limit:
        return -limit
    return tau


@dataclass(slots=True)
class JointOutput:
    """One cycle of one joint: the recording's columns without the leg suffix."""

    q: float
    q_motor: float
    qhat: float
    qpred: float
    p: float
    w: float
    omega: float
    alpha: tuple[float, ...]
    tau_t: float
    tau_a: float
    tau: float
    assist: bool
    # the drive's reported torque (0x6077, Nm motor side) in the same cycle: not the
    # law's, the loop fills it in from the feedback (NaN where nothing was measured)
    tau_actual: float = math.nan


class JointLaw:
    """Transparency for one joint, plus oscillator assistance if it is a hip.

    The parameters step() needs are read once from `params` when it is set (here or
    through set_params), not through attribute chains every cycle: a new Params goes
    through set_params() or an assignment to `params`, never an in-place change.
    """

    def __init__(
        self, params: Params, side: str, hip: bool = True, joint_name: str | None = None
    ) -> None:
        """`joint_name`: the joint in the config (default: the hip of `side`)."""
        self.side = side
        self.dt = 1.0 / params.control.rate_hz
        self.pool = make_pool(params.oscillator, self.dt) if hip else None
        if joint_name is None:
            joint = hip_joint(params, side)
            joint_name = joint.name if joint else None
        self.transparency = TransparencyLaw(params, self.dt, joint_name)
        self.params = params
        self.assist_enabled = bool(getattr(params.assistance, side, False)) and hip
        self.nan_state = False  # the last step() found NaN in the estimator's state
        self.u = 0.0  # the assistance as applied, w_A tau_A low-passed (Nm motor side)
        self.applied = 0.0  # its share w_A (0 while off): the estimator hears of it

    @property
    def params(self) -> Params:
        return self._params

    @params.setter
    def params(self, params: Params) -> None:
        self._params = params
        a = params.assistance
        self._limit = params.control.torque_limit
        self.transparency.set_params(params)
        self._horizon, self._k_a = a.horizon, a.k_a
        self._p_max, self._epsilon = a.p_max, a.epsilon
        # first-order low-pass of the applied assistance (backward Euler; 0: off)
        self._smooth = self.dt / (a.smoothing_tau + self.dt)

    def set_params(self, params: Params) -> None:
        if self.pool is not None:
            # another variant starts anew, also between two of one class (paper and
            # robust are both OscillatorPool: the old variant's state was kept)
            if params.oscillator.variant != self._params.oscillator.variant or (
                pool_class(params.oscillator) is not type(self.pool)
            ):
                self.pool = make_pool(params.oscillator, self.dt)
            else:
                self.pool.set_params(params.oscillator)
            self.assist_enabled = bool(getattr(params.assistance, self.side))
        self.params = params

    def reset(self) -> None:
        if self.pool is not None:
            self.pool.reset()
        self.transparency.reset()
        self.u = 0.0
        self.applied = 0.0

    def step(
        self, q: float, q_motor: float, interval: float | None = None, hips: int = ALTERNATE
    ) -> JointOutput:
        """One cycle. `hips`: whether the hips alternate, move together or neither
        (controller/bilateral.py; ControlLaw tells each hip, ALTERNATE where there is no
        other to compare with)."""
        # The formulas are those of assistance_weight and assistance_torque, written out
        # (the same expressions in the same order, so the same floats): this runs per
        # joint every cycle; the transparency is TransparencyLaw's. The command
        # saturates once, in saturate(), the only torque limit on the way to the drives.
        self.nan_state = False
        if not (-MAX_ANGLE <= q <= MAX_ANGLE and -MAX_ANGLE <= q_motor <= MAX_ANGLE):
            # Bad feedback (NaN, inf, beyond any joint's travel): command nothing and
            # keep the learned state unpoisoned.
            self.transparency.reset()
            self.u = 0.0
            self.applied = 0.0
            return self._idle(q, q_motor)
        limit = self._limit
        pool = self.pool
        if pool is None:
            tau_t = self.transparency.torque(q, q_motor, 0.0, interval)
            tau = saturate(tau_t, limit)
            return JointOutput(q, q_motor, q, q, 0.0, 0.0, 0.0, (), tau_t, 0.0, tau, False)
        # ω and α as they were when qhat and qpred were computed (the row is coherent)
        s = pool.state
        omega = s.omega
        alpha = tuple(s.alpha)
        try:
            # pool.step()'s Estimate as a plain tuple (the same numbers, no NamedTuple)
            qhat, qpred, p, p_weight, gate = pool.advance(
                q, self._horizon, self.applied, interval, hips
            )
            diverged = not _isfinite(qhat + qpred + p_weight)
        except (ValueError, OverflowError):  # math domain error of a diverged state
            diverged = True
        if diverged:
            # NaN inside the estimator is a fault even though the law recovers from it on
            # its own (it resets the pool). Every one of ω, α and φ enters qpred, so NaN
            # there always diverges: it is looked for only then (φ keeps a NaN it had
            # before the step; ω and α are those from before it)
            self.nan_state = not _isfinite(omega + sum(alpha) + sum(s.phi))
            # gains beyond what explicit Euler at this rate tolerates (k·dt ~ 1): the
            # state diverged; start again from the initial conditions, no torque now
            self.reset()
            return self._idle(q, q_motor)
        w = 0.5 * (1.0 - _tanh((p_weight - self._p_max) / self._epsilon)) * gate
        tau_a = self._k_a * (qpred - qhat)
        assist = self.assist_enabled
        # The estimator's weight flickers above the gait's band (< 5 Hz): the applied
        # assistance u can be w_A tau_A low-passed (assistance.smoothing_tau; 0, the
        # default, passes it as it is), so that the flicker is not felt. Switched off,
        # it stops at once.
        u = self.u + self._smooth * (w * tau_a - self.u) if assist else 0.0
        self.u = u
        self.applied = w if assist else 0.0
        tau_t = self.transparency.torque(q, q_motor, u, interval)
        tau = saturate(tau_t + u, limit)
        return JointOutput(
            q, q_motor, qhat, qpred, p, w, omega, alpha,
            tau_t, tau_a, tau, assist,
        )  # fmt: skip

    def _idle(self, q: float, q_motor: float) -> JointOutput:
        if self.pool is None:
            return JointOutput(q, q_motor, q, q, 0.0, 0.0, 0.0, (), 0.0, 0.0, 0.0, False)
        s = self.pool.state
        qhat, qpred = self.pool.predict(self._horizon)
        return JointOutput(
            q, q_motor, qhat, qpred, 0.0, 0.0, s.omega, tuple(s.alpha), 0.0, 0.0, 0.0, False
        )


class ControlLaw:
    """All joints of the config; hips by side ("right", "left") in `legs`. With both hips
    present, each hip's estimator is told whether they alternate or move together
    (`alternation`)."""

    def __init__(self, params: Params) -> None:
        self.params = params
        self.nan_states: list[str] = []
        self.joints: dict[str, JointLaw] = {}
        self.legs: dict[str, JointLaw] = {}
        hips: dict[str, str] = {}
        for j in params.hardware.joints:
            if not j.present:
                continue
            law = JointLaw(params, j.side, hip=j.role == "hip", joint_name=j.name)
            self.joints[j.name] = law
            if j.role == "hip":
                self.legs[j.side] = law
                hips[j.side] = j.name
        # the hips' joint names (right, left), or None with fewer than two hips
        self._hips = (hips["right"], hips["left"]) if "right" in hips and "left" in hips else None
        self.alternation = Alternation(1.0 / params.control.rate_hz)

    def set_params(self, params: Params) -> None:
        for law in self.joints.values():
            law.set_params(params)
        self.params = params

    def reset(self) -> None:
        for law in self.joints.values():
            law.reset()
        self.alternation.reset()

    def step(
        self, q: dict[str, float], q_motor: dict[str, float], interval: float | None = None
    ) -> dict[str, JointOutput]:
        """q, q_motor by joint name -> output by joint name; `interval`: the time since
        the previous sample (s; default one period). `nan_states` then names the joints
        whose estimator held NaN before this step (a fault for the supervisor)."""
        out = {}  # a plain loop: a dict comprehension is a function call per cycle
        nan_states: list[str] = []
        verdict = ALTERNATE  # no other hip to compare with
        names = self._hips
        if names is not None:
            q_r, q_l = q[names[0]], q[names[1]]
            test = self.alternation
            if -MAX_ANGLE <= q_r <= MAX_ANGLE and -MAX_ANGLE <= q_l <= MAX_ANGLE:
                verdict = test.update(q_r, q_l)
            else:  # bad feedback (the law idles that joint): the last verdict stands
                verdict = test.verdict
        for name, law in self.joints.items():
            out[name] = law.step(q[name], q_motor[name], interval, verdict)
            if law.nan_state:
                nan_states.append(name)
        self.nan_states = nan_states
        return out
