"""The simulated plant and human against independent expectations (physics by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.config import GEAR_RATIO, SimParams
from controller.sim.gait import scenario, synthesize
from controller.sim.human import Human
from controller.sim.plant import JointPlant, eccentric_equilibrium

DT = 1e-3
N = GEAR_RATIO


def test_backlash_transmits_nothing_inside_the_play() -> None:
    # no gravity, no friction: a motor torque spins the rotor through the play while the
    # link stays exactly still; the contact starts when q_M - q reaches the half-play b
    sim = SimParams(gravity=0.0, friction_coulomb=0.0, friction_viscous=0.0, link_damping=0.0)
    plant = JointPlant(sim)
    tau = 0.01
    t_contact = None
    for k in range(200):
        plant.step(tau, DT)
        if plant.contact_torque != 0.0 and t_contact is None:
            t_contact = (k + 1) * DT
            break
        assert plant.output_angle == 0.0 and plant.output_velocity == 0.0
    # free rotor: theta = tau t^2 / (2 J_m); contact when theta / N = b
    expected = math.sqrt(2.0 * sim.backlash * N * sim.motor_inertia / tau)
    assert t_contact is not None
    assert t_contact == pytest.approx(expected, abs=2 * DT)


def test_backdriving_moves_reflected_inertia() -> None:
    # in contact, motor + link accelerate together: alpha = N tau / (J_l + J_m N^2)
    sim = SimParams(
        gravity=0.0, friction_coulomb=0.0, friction_viscous=0.0, link_damping=0.0,
        gear_efficiency=1.0,
    )  # fmt: skip
    plant = JointPlant(sim)
    tau = 0.02
    for _ in range(300):  # through the play, contact transient dies out (gear damping)
        plant.step(tau, DT)
    w0 = plant.output_velocity
    for _ in range(100):
        plant.step(tau, DT)
    alpha = (plant.output_velocity - w0) / (100 * DT)
    expected = N * tau / (sim.link_inertia + sim.motor_inertia * N * N)
    assert alpha == pytest.approx(expected, rel=0.02)


def test_motor_torque_limit_and_nan_command() -> None:
    sim = SimParams()
    plant = JointPlant(sim)
    plant.step(10.0, DT)
    assert plant.torque_actual == sim.motor_torque_limit
    plant.step(-10.0, DT)
    assert plant.torque_actual == -sim.motor_torque_limit
    plant.step(math.nan, DT)
    assert plant.torque_actual == 0.0
    assert math.isfinite(plant.motor_angle) and math.isfinite(plant.output_angle)


def test_free_link_swings_at_pendulum_frequency_and_settles_at_eccentric_equilibrium() -> None:
    # a wide play and a held rotor leave the link free: small oscillations about
    # q = com_angle with omega_n = sqrt(m g l / J)
    sim = SimParams(backlash=0.1, link_damping=0.02)
    q_eq = eccentric_equilibrium(sim)
    plant = JointPlant(sim, q0=q_eq)
    plant.motor_locked = True
    plant.output_angle = q_eq + 0.03
    qs = []
    for _ in range(20000):
        plant.step(0.0, DT)
        qs.append(plant.output_angle)
    q = np.array(qs) - q_eq
    up = np.nonzero((q[:-1] < 0) & (q[1:] >= 0))[0]
    period = float(np.mean(np.diff(up))) * DT
    omega_n = math.sqrt(sim.link_mass * sim.gravity * sim.com_distance / sim.link_inertia)
    assert period == pytest.approx(2 * math.pi / omega_n, rel=0.01)
    # viscous decay of the amplitude: exp(-c t / (2 J))
    tail = np.abs(q[-int(period / DT) :])
    t_peak = (len(q) - len(tail) + int(np.argmax(tail)) + 1) * DT
    expected = 0.03 * math.exp(-sim.link_damping * t_peak / (2 * sim.link_inertia))
    assert tail.max() == pytest.approx(expected, rel=0.05)
    assert plant.contact_torque == 0.0  # never left the play


def test_angles_are_continuous_over_many_turns() -> None:
    sim = SimParams(gravity=0.0)
    plant = JointPlant(sim)
    prev = 0.0
    for _ in range(6000):
        plant.step(0.3, DT)
        # no jumps: each step moves by the speed times the step, nothing more
        assert abs(plant.output_angle - prev) <= abs(plant.output_velocity) * DT * 1.05 + 1e-12
        prev = plant.output_angle
    assert plant.output_angle > 4 * math.pi  # several turns, never wrapped
    assert abs(plant.motor_output_angle - plant.output_angle) < sim.backlash + 0.01


def test_human_holds_releases_and_walks() -> None:
    sim = SimParams()
    hold = Human.holding(sim, 0.3, release_at=1.0)
    assert hold.target(0.5) == (0.3, 0.0, sim.human_stiffness, sim.human_damping)
    assert hold.target(1.0)[2:] == (0.0, 0.0)

    spec = scenario("walk", 5.0)
    walker = Human.walking(sim, spec, "left", 1000.0)
    trace = synthesize(spec, 1000.0)
    for t in (0.0, 1.2345, 3.0):
        k = int(t * 1000)
        expected = trace.q_true["left"][k] + (t * 1000 - k) * (
            trace.q_true["left"][k + 1] - trace.q_true["left"][k]
        )
        assert walker.target(t)[0] == pytest.approx(expected, abs=1e-12)
    with pytest.raises(ValueError):
        Human(np.array([0.0, math.nan]), DT, 1.0, 1.0)


def test_walking_plant_tracks_gait_and_interaction_is_cuff_torque() -> None:
    # the position-source user: the cuff spring-damper from the reference itself
    sim = SimParams(human_model="position")
    spec = scenario("walk", 4.0)
    human = Human.walking(sim, spec, "right", 1000.0)
    plant = JointPlant(sim, human=human, q0=human.target(0.0)[0])
    errs = []
    for k in range(4000):
        t = k * DT
        q_ref, dq_ref, kh, dh = human.target(t)
        q, w = plant.output_angle, plant.output_velocity
        plant.step(0.0, DT)
        # the mean over the substeps is close to the spring-damper at the step start
        assert plant.interaction_torque == pytest.approx(
            kh * (q_ref - q) + dh * (dq_ref - w), abs=0.5
        )
        errs.append(plant.output_angle - human.target(t + DT)[0])
    assert max(abs(e) for e in errs) < math.radians(3.0)


def test_slow_control_rates_stay_stable() -> None:
    # at 50 Hz a 20 ms step would be far beyond the contact's stability limit: the
    # plant subdivides it; the walk stays on the gait and the play bounds q - q_M
    sim = SimParams(substeps=1)
    spec = scenario("walk", 4.0)
    human = Human.walking(sim, spec, "right", 50.0)
    plant = JointPlant(sim, human=human, q0=human.target(0.0)[0])
    for k in range(200):
        plant.step(0.0, 0.02)
        assert abs(plant.output_angle - human.target((k + 1) * 0.02)[0]) < math.radians(5)
        assert abs(plant.motor_output_angle - plant.output_angle) < sim.backlash + 0.01


def test_new_sim_params_and_dt_take_effect_at_once() -> None:
    # step() reads the parameters from a tuple built when `sim` is assigned and the
    # substeps from a cache keyed by dt: a replaced model or another dt must apply
    # from the next step, exactly as in a plant built with them
    def state(p: JointPlant) -> tuple[float, ...]:
        return (p.output_angle, p.output_velocity, p.motor_angle, p.motor_velocity,
                p.torque_actual, p.interaction_torque, p.contact_torque, p.human_work)  # fmt: skip

    old, new = SimParams(), SimParams(backlash=0.02, gear_damping=3.0, friction_coulomb=0.01,
                                      motor_torque_limit=0.2, substeps=3)  # fmt: skip
    spec = scenario("walk", 3.0)
    changed = JointPlant(old, human=Human.walking(old, spec, "right", 1000.0))
    for k in range(1000):
        changed.step(0.3 * math.sin(0.01 * k), DT)
    fresh = JointPlant(new, human=Human.walking(new, spec, "right", 1000.0))
    for name in (
        "t",
        "output_angle",
        "output_velocity",
        "motor_angle",
        "motor_velocity",
        "human_work",
        "leg_angle",
        "leg_velocity",
    ):  # fmt: skip  (the user's leg)
        setattr(fresh, name, getattr(changed, name))
    changed.sim = new
    for k in range(1000, 2000):
        dt = DT if k < 1500 else 0.0023  # a new dt: more substeps
        changed.step(0.3 * math.sin(0.01 * k), dt)
        fresh.step(0.3 * math.sin(0.01 * k), dt)
        assert state(changed) == state(fresh)
    assert changed.torque_actual <= new.motor_torque_limit


def test_torque_driven_user_without_a_device_produces_the_normative_moment() -> None:
    # no cuff (nothing attached): the leg follows the gait on M_n alone, so the
    # feedback stays near zero and M_bio = M_n (hip_moment.py), up to the integrator
    sim = SimParams(human_stiffness=0.0, human_damping=0.0)
    # (the gait a second longer than the steps: at its end the reference stops dead)
    human = Human.walking(sim, scenario("walk", 5.0), "right", 1000.0)
    assert human.torque_driven
    plant = JointPlant(sim, human=human, q0=human.target(0.0)[0])
    for k in range(4000):
        plant.step(0.0, DT)
        q_ref = human.leg_target((k + 1) * DT)[0]
        assert abs(plant.leg_angle - q_ref) < math.radians(0.5)
        assert plant.human_moment == pytest.approx(plant.normative_moment, abs=1.0)
    assert human.phase(4.0) > 2.5  # it walked: M_n went through strides


def test_torque_driven_user_pays_for_dragging_the_device() -> None:
    # the device attached and passive: the cuff torque on the leg (-tau_h) must be
    # made up by the user's own moment beyond the normative one, quasi-statically
    sim = SimParams()
    human = Human.walking(sim, scenario("walk", 7.0), "right", 1000.0)
    plant = JointPlant(sim, human=human, q0=human.target(0.0)[0])
    extra, cuff = [], []
    for _ in range(6000):
        plant.step(0.0, DT)
        extra.append(plant.human_moment - plant.normative_moment)
        cuff.append(plant.interaction_torque)
    e, c = np.array(extra[2000:]), np.array(cuff[2000:])
    assert np.sqrt(np.mean(c * c)) > 0.5  # the device is felt
    # the extra moment follows the cuff torque (the leg's own inertia is the rest)
    # (the rest, I (q''_u - q''_ref), is the leg's own inertia deviating from the gait)
    assert np.corrcoef(e, c)[0, 1] > 0.6


def test_a_driving_motor_delivers_the_gears_efficiency_of_its_torque() -> None:
    # the datasheet's efficiency is P_out / P_in while the motor drives: a rotor pushing a
    # heavy link forward through the gear gets eta of its torque to the link
    sim = SimParams(friction_coulomb=0.0, friction_viscous=0.0, link_inertia=1e3, link_mass=1e-3)
    plant = JointPlant(sim, GEAR_RATIO)
    plant.output_velocity = 0.2  # rad/s: the rotor at 30 rad/s, far beyond the smoothing
    plant.motor_velocity = 0.2 * GEAR_RATIO
    plant.motor_angle = (sim.backlash + 1e-4) * GEAR_RATIO  # on the pushing edge
    delivered = []
    for _ in range(2000):
        plant.step(0.1, 0.001)
        delivered.append(plant.contact_torque / GEAR_RATIO)
    assert np.mean(delivered[-1000:]) == pytest.approx(sim.gear_efficiency * 0.1, rel=0.02)


def test_the_motor_delivers_what_the_drive_limits_its_current_to() -> None:
    """The simulated motor's peak torque is where the drive limits the current (its
    0x3001:02 times its torque constant 0x3001:05), as far as 0x6071 can command (±2000
    per mille of the rated torque): a control.torque_limit up to 1 Nm is delivered. It
    was the rated torque, 0.5 Nm, and a torque limit above it was commanded, recorded,
    and not delivered."""
    from controller.canopen import od
    from controller.sim.od import FACTORY

    v = FACTORY.values()
    current = v[od.OUTPUT_CURRENT_LIMIT] * od.CURRENT_UNIT
    peak = current * v[od.TORQUE_CONSTANT] * od.TORQUE_CONSTANT_UNIT
    assert SimParams().motor_torque_limit == pytest.approx(peak, rel=1e-4)
    rated = v[od.MOTOR_RATED_TORQUE] * od.RATED_TORQUE_UNIT
    assert peak == pytest.approx(od.TARGET_TORQUE_LIMIT / 1000 * rated, rel=1e-3)
    assert SimParams().motor_torque_limit >= 1.0  # the highest control.torque_limit
