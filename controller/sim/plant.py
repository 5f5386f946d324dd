"""The mechanics behind one simulated drive: motor, gear with backlash, link, human.

    motor (motor side)   J_m dw_m/dt = tau_m - tau_c / N - F(w_m)
                         (tau_m: the command after the motor's limit, through the
                          drive's current loop, a first-order lag `current_lag_s`)
    link (output side)   J_l dw/dt   = tau_c + tau_h - m g l sin(q - q_com) - c w
    gear contact         tau_c = k_g e + d_g (w_M - w)   only while |q_M - q| > b
                         (e = penetration beyond the play b, q_M = theta_m / N;
                          inside the play nothing is transmitted, and the contact only
                          pushes: a separating damper must not pull)
    gear friction        F(w) = (F_c + (1/eta - 1) |tau_c| / N) tanh(w / w_s) + c_v w
                         (losses grow with the transmitted torque: a driving motor
                          delivers eta of its torque, P_out / P_in = eta as the
                          datasheet defines it; tanh smooths the coulomb step so that
                          the integrator stays stable at w = 0)

Semi-implicit Euler with `substeps` steps per call; the friction is linearised about
the current speed and taken implicitly, so the light rotor (J_m ~ 1e-5 kg m^2) does not
limit the step. Angles are continuous (never wrapped): quantisation to encoder counts is
the drive's job. `step()` is called by the simulated drive on every SYNC, so a headless
run is deterministic.
"""

from __future__ import annotations

import math

from controller.config import GEAR_RATIO, SimParams
from controller.sim.human import Human

# The stiffest mode (gear contact against link and rotor, ~300 rad/s) stays well inside
# semi-implicit Euler's stability limit (omega * h < 2) with h <= 0.5 ms.
MAX_SUBSTEP_S = 0.0005


def eccentric_equilibrium(sim: SimParams) -> float:
    """Where the released link comes to rest without friction: q = com_angle (rad)."""
    return sim.com_angle


class JointPlant:
    """One joint: motor + gear (ratio N, backlash ±b) + link pendulum + optional human.

    The parameters step() needs are read once from `sim` when it is set, not from the
    model every call: new parameters go through an assignment to `sim`, never an
    in-place change of the model.
    """

    def __init__(
        self,
        sim: SimParams,
        gear_ratio: float = GEAR_RATIO,
        human: Human | None = None,
        q0: float = 0.0,
    ) -> None:
        self.sim = sim
        self.gear_ratio = gear_ratio
        self.human = human
        self.t = 0.0
        self.output_angle = q0  # rad at the gear output (the link)
        self.output_velocity = 0.0
        self.motor_angle = q0 * gear_ratio  # rad at the motor shaft: centred in the play
        self.motor_velocity = 0.0
        self.torque_actual = 0.0  # Nm motor side, after the motor's limit (and current lag)
        self._tau_lagged = 0.0
        self.interaction_torque = 0.0  # Nm output side, human on the link (step mean)
        self.contact_torque = 0.0  # Nm output side, gear on the link (step mean)
        self.human_work = 0.0  # J done by the human on the link since start (< 0: assisted)
        # a torque-driven user (Human.torque_driven): their leg's angle and velocity, and
        # per step the mean biological hip moment, normative moment and power (Nm, W)
        self.leg_angle = q0
        self.leg_velocity = 0.0
        self.human_moment = 0.0
        self.normative_moment = 0.0
        self.user_power = 0.0  # from the device into the user through the cuff
        # A held motor shaft (brake / non-backdrivable drive): the `pendulum-stiff` case.
        self.motor_locked = False

    @property
    def sim(self) -> SimParams:
        return self._sim

    @sim.setter
    def sim(self, sim: SimParams) -> None:
        """Replacing the parameters recomputes what step() reads from them."""
        self._sim = sim
        self._mgl = sim.link_mass * sim.gravity * sim.com_distance
        # step()'s constants as plain floats: read once here, not from the pydantic
        # model on every call (the same values, so the same floats)
        self._constants = (
            sim.backlash,
            sim.gear_stiffness,
            sim.gear_damping,
            sim.link_inertia,
            sim.motor_inertia,
            sim.link_damping,
            sim.friction_coulomb,
            sim.friction_viscous,
            sim.friction_smoothing,
            1.0 / sim.gear_efficiency - 1.0,  # loss per unit of transmitted torque
            sim.com_angle,
            sim.motor_torque_limit,
            sim.current_lag_s,
        )
        self._dt: float | None = None  # the dt that _n_sub and _h were computed for

    @property
    def motor_output_angle(self) -> float:
        """q_M: the motor angle seen at the output (rad)."""
        return self.motor_angle / self.gear_ratio

    def step(self, torque_motor_nm: float, dt: float) -> None:
        """Advance by dt (s) with the motor torque (Nm, motor side) held constant."""
        b, k_g, d_g, j_l, j_m, c_l, f_c, c_v, w_s, loss, q_com, lim, lag = self._constants
        tau_cmd = torque_motor_nm if math.isfinite(torque_motor_nm) else 0.0
        tau_cmd = lim if tau_cmd > lim else -lim if tau_cmd < -lim else tau_cmd
        tau_m = self._tau_lagged if lag > 0.0 else tau_cmd

        if dt != self._dt:
            # at least `substeps`, and never a step longer than MAX_SUBSTEP_S (slow rates)
            self._n_sub = max(self._sim.substeps, math.ceil(dt / MAX_SUBSTEP_S - 1e-9))
            self._h = dt / self._n_sub
            self._dt = dt
        n_sub, h = self._n_sub, self._h
        n = self.gear_ratio
        mgl = self._mgl
        locked = self.motor_locked
        human = self.human
        leg = human is not None and human.torque_driven
        ddq_ref = m_n = i_u = k_p = d_p = 0.0
        if leg:
            assert human is not None
            q_ref, dq_ref, ddq_ref, m_n = human.leg_target(self.t)
            k_h, d_h = human.stiffness, human.damping
            i_u, k_p, d_p = human.leg_inertia, human.hip_stiffness, human.hip_damping
        elif human is not None:
            q_ref, dq_ref, k_h, d_h = human.target(self.t)
        else:
            q_ref = dq_ref = k_h = d_h = 0.0
        q_u, w_u = self.leg_angle, self.leg_velocity
        sum_m = sum_u = 0.0

        q, w = self.output_angle, self.output_velocity
        th, wm = self.motor_angle, self.motor_velocity
        sin, tanh = math.sin, math.tanh
        sum_h = sum_c = sum_p = 0.0
        s = 0.0
        lag_gain = h / (lag + h)  # backward Euler of the current loop's first-order lag
        for _ in range(n_sub):
            if lag > 0.0:
                tau_m += lag_gain * (tau_cmd - tau_m)
            delta = th / n - q
            if delta > b:
                e = delta - b
            elif delta < -b:
                e = delta + b
            else:
                e = 0.0
            tau_c = 0.0
            if e != 0.0:
                tau_c = k_g * e + d_g * (wm / n - w)
                if tau_c * e < 0.0:  # separating: a contact does not pull
                    tau_c = 0.0
            if leg:
                # the user's leg: feedback around the gait, the world, the cuff
                tau_h = k_h * (q_u - q) + d_h * (w_u - w)
                m_fb = k_p * (q_ref + dq_ref * s - q_u) + d_p * (dq_ref + ddq_ref * s - w_u)
                w_u += h * (m_fb + i_u * ddq_ref - tau_h) / i_u
                q_u += h * w_u
                sum_m += m_n + m_fb
                sum_u -= tau_h * w_u
            else:
                tau_h = k_h * (q_ref + dq_ref * s - q) + d_h * (dq_ref - w)
            sum_p += tau_h * w
            w += h * (tau_c + tau_h - mgl * sin(q - q_com) - c_l * w) / j_l
            q += h * w
            if locked:
                wm = 0.0
            else:
                f_mag = f_c + loss * abs(tau_c) / n
                th_s = tanh(wm / w_s)
                fric = f_mag * th_s + c_v * wm
                dfric = f_mag * (1.0 - th_s * th_s) / w_s + c_v
                wm += h * (tau_m - tau_c / n - fric) / (j_m + h * dfric)
                th += h * wm
            sum_h += tau_h
            sum_c += tau_c
            s += h
        self.output_angle, self.output_velocity = q, w
        self.motor_angle, self.motor_velocity = th, wm
        self._tau_lagged = tau_m
        self.torque_actual = tau_m
        self.interaction_torque = sum_h / n_sub
        self.contact_torque = sum_c / n_sub
        self.human_work += sum_p * h
        if leg:
            self.leg_angle, self.leg_velocity = q_u, w_u
            self.human_moment = sum_m / n_sub
            self.normative_moment = m_n
            self.user_power = sum_u / n_sub
        self.t += dt
