"""The simulated user: holds the leg, lets it go, or walks it along a synthetic gait.

The user's own limb follows the reference angle (their muscles are their business); the
exoskeleton link is strapped to it through a compliant cuff, a spring-damper

    tau_h = k_h (q_ref - q) + d_h (dq_ref - dq)

so `tau_h` is the interaction torque the user feels: what it takes to drag the
exoskeleton along (the transparency measure, `interaction_rms` in the metrics).

A walking user can instead be torque-driven (`sim.human_model = "torque"`): their leg
(inertia I, angle q_u) is moved by the biological hip moment

    M_bio = M_n(phase, speed) + K_p (q_ref - q_u) + K_d (dq_ref - dq_u)

against the world, M_env = M_n - I ddq_ref (what the normative moment balances when
the leg follows the gait, controller/sim/hip_moment.py), and the cuff:

    I ddq_u = M_bio - M_env - tau_h

Without the exoskeleton the leg follows q_ref with M_bio = M_n exactly; dragging the
device costs extra moment, and assistance in phase with M_n takes some of it: the
effort measures (controller/measures.py) see what the device changes.
"""

from __future__ import annotations

import math

import numpy as np

from controller.config import SimParams
from controller.sim.gait import REFERENCE_LEG_LENGTH, GaitSpec, similar_speed, synthesize
from controller.sim.gait_families import FamilyTrace
from controller.sim.hip_moment import normative_flexion_moment


class Human:
    """A reference trajectory sampled every `dt` s, the cuff, and an optional release."""

    def __init__(
        self,
        q_ref: np.ndarray,
        dt: float,
        stiffness: float,
        damping: float,
        release_at: float | None = None,
        repeat: bool = False,
    ) -> None:
        q_ref = np.asarray(q_ref, dtype=float)
        if q_ref.ndim != 1 or len(q_ref) == 0 or not np.all(np.isfinite(q_ref)):
            raise ValueError("human reference: a non-empty 1-D array of finite angles")
        self._q = q_ref.tolist()  # plain floats: indexed once per control cycle
        self._dq = (np.gradient(q_ref, dt) if len(q_ref) > 1 else np.zeros(1)).tolist()
        self.dt = dt
        self.stiffness = stiffness
        self.damping = damping
        self.release_at = release_at
        # repeat: start over at the end (for open-ended runs: a gait that starts and
        # ends standing, such as stop-go, repeats without a jump)
        self.repeat = repeat
        self.period = len(self._q) * dt
        # torque-driven walking (set by walking()): the leg's reference acceleration,
        # the normative moment (Nm, flexion positive) and the stride phase per sample
        self.torque_driven = False
        self._ddq: list[float] = []
        self._m_norm: list[float] = []
        self._phase: list[float] = []
        self.leg_inertia = self.hip_stiffness = self.hip_damping = 0.0

    @classmethod
    def holding(cls, sim: SimParams, angle: float, release_at: float | None = None) -> Human:
        """Holds the link at `angle`; lets go at `release_at` s if given."""
        return cls(np.array([angle]), 1.0, sim.human_stiffness, sim.human_damping, release_at)

    @classmethod
    def walking(
        cls, sim: SimParams, spec: GaitSpec, leg: str, rate_hz: float, repeat: bool = False
    ) -> Human:
        """Walks the link along the noise-free synthetic gait of `leg`."""
        trace = synthesize(spec, rate_hz)
        phase = trace.phase[leg]
        # per body mass the moment scales with g L at equal Froude number
        # (controller/sim/gait.py similar_speed)
        scale = spec.leg_length / REFERENCE_LEG_LENGTH
        v = similar_speed(trace.speed, spec.leg_length)
        moment = sim.body_mass * scale * normative_flexion_moment(phase, v)
        return cls._following(sim, trace.q_true[leg], phase, moment, rate_hz, repeat)

    @classmethod
    def walking_family(
        cls, sim: SimParams, trace: FamilyTrace, leg: str, repeat: bool = False
    ) -> Human:
        """Walks (or stands, sits, rises) the link along an evaluation family's true
        angle of `leg` (controller/sim/gait_families.py), at the family's own rate.

        The torque-driven user's normative moment is the level-walking one at the
        family's stride phase and speed, faded in and out with the gait envelope; on
        stairs and in postures (sit-to-stand) it is 0. The user's leg follows the
        reference either way (M_n cancels from its motion: M_bio - M_env = K_p e +
        K_d de + I ddq_ref), so the kinematics are honest for every family; the effort
        measures are only meaningful where `trace.level_only`."""
        phase = trace.phase[leg]
        moment = sim.body_mass * trace.envelope * normative_flexion_moment(phase, trace.speed)
        return cls._following(sim, trace.q_true[leg], phase, moment, trace.rate_hz, repeat)

    @classmethod
    def _following(
        cls,
        sim: SimParams,
        q: np.ndarray,
        phase: np.ndarray,
        moment: np.ndarray,
        rate_hz: float,
        repeat: bool,
    ) -> Human:
        """A user whose limb follows `q` (rad per sample at `rate_hz`), with the stride
        phase per sample and, torque-driven, the normative moment (Nm)."""
        human = cls(q, 1.0 / rate_hz, sim.human_stiffness, sim.human_damping, repeat=repeat)
        human._phase = np.asarray(phase, dtype=float).tolist()
        if sim.human_model == "torque":
            dt = 1.0 / rate_hz
            dq = np.asarray(human._dq)
            human._ddq = (np.gradient(dq, dt) if len(dq) > 1 else np.zeros(1)).tolist()
            human._m_norm = np.asarray(moment, dtype=float).tolist()
            human.torque_driven = True
            human.leg_inertia = sim.leg_inertia
            human.hip_stiffness, human.hip_damping = sim.hip_stiffness, sim.hip_damping
        return human

    def _index(self, t: float) -> int:
        if self.repeat:
            t = math.fmod(t, self.period)
        return min(int(t / self.dt + 1e-9), len(self._q) - 1)

    def leg_target(self, t: float) -> tuple[float, float, float, float]:
        """Torque-driven: (q_ref, dq_ref, ddq_ref, M_n) at time t, held per sample."""
        k = self._index(t)
        if k >= len(self._q) - 1 and not self.repeat:
            return self._q[-1], 0.0, 0.0, 0.0
        return self._q[k], self._dq[k], self._ddq[k], self._m_norm[k]

    def phase(self, t: float) -> float:
        """The stride phase (strides, unwrapped) at time t; 0 for a holding user."""
        return self._phase[self._index(t)] if self._phase else 0.0

    def target(self, t: float) -> tuple[float, float, float, float]:
        """(q_ref, dq_ref, k_h, d_h) at time t; after the release the cuff is slack."""
        if self.release_at is not None and t >= self.release_at:
            return 0.0, 0.0, 0.0, 0.0
        if self.repeat:
            t = math.fmod(t, self.period)
        x = t / self.dt  # samples since the start of the reference
        k = int(x + 1e-9)
        q_ref = self._q
        if k >= len(q_ref) - 1:
            return q_ref[-1], 0.0, self.stiffness, self.damping
        q0 = q_ref[k]
        q = q0 + (x - k) * (q_ref[k + 1] - q0)
        return q, self._dq[k], self.stiffness, self.damping
