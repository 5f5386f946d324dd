"""The simulated exoskeleton: one JointPlant + Human per joint, behind simulated drives.

`SimulatedExoskeleton` builds, per present joint of the config, the plant
(controller/sim/plant.py) and the user (controller/sim/human.py) for a named scenario, and the
SimulatedDrive nodes (controller/sim/drive.py) that speak CANopen for them on a
python-can `virtual` bus; the master is the same DriveNetwork that runs real drives.
`PlantNetwork` is the same plants without CAN (feedback straight from the plant): the
baseline that shows what the CAN layer costs (bench/bench_run.py).

Scenarios (`exoassist run --scenario`):
- walk, speed-change, stop-go, stand, asymmetric: controller/sim/gait.py's named gaits; the
  user walks the link along them through the cuff
- family: the user walks the true angles of the evaluation family `sim.family`
  (controller/sim/gait_families.py, drawn with `sim.seed`): cadence steps, ramps,
  stairs, stop-and-go, a sit-to-stand, ... (the closed-loop gait evaluation)
- pendulum: the user holds the link 20° beyond its eccentric equilibrium and lets go at
  0.5 s; the link should swing and settle at `sim.com_angle`
  (see DRIVE_MODES for running it passive, transparent or stiff)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from controller.config import JointParams, Params
from controller.sim.gait import SCENARIOS as GAIT_SCENARIOS
from controller.sim.gait import scenario as gait_scenario
from controller.sim.human import Human
from controller.sim.od import FACTORY
from controller.sim.plant import JointPlant

PENDULUM_DEFLECTION = math.radians(20.0)
PENDULUM_RELEASE_S = 0.5
SCENARIOS = (*GAIT_SCENARIOS, "family", "pendulum")

# How the drive takes part (`exoassist run --drive`):
#   config       as configured (transparency, and assistance per leg)
#   passive      zero torque: the drive is backdriven through the gear, as if disabled
#   transparent  transparency only, assistance off
#   assist       transparency + assistance on both legs
#   stiff        (sim only) the motor shaft held: a non-backdrivable drive; the link
#                moves within the backlash only
DRIVE_MODES = ("config", "passive", "transparent", "assist", "stiff")


def drive_mode_patch(mode: str) -> dict[str, Any]:
    """The parameter patch that puts the controller into a drive mode."""
    if mode not in DRIVE_MODES:
        raise ValueError(f"unknown drive mode {mode!r}; known: {', '.join(DRIVE_MODES)}")
    if mode in ("passive", "stiff"):
        return {"transparency": {"enabled": False}, "assistance": {"right": False, "left": False}}
    if mode == "transparent":
        return {"transparency": {"enabled": True}, "assistance": {"right": False, "left": False}}
    if mode == "assist":
        return {"transparency": {"enabled": True}, "assistance": {"right": True, "left": True}}
    return {}


@dataclass
class SimJoint:
    joint: JointParams
    plant: JointPlant
    human: Human


def build_joints(
    params: Params,
    scenario: str,
    duration: float,
    drive_mode: str = "config",
    repeat: bool = False,
) -> dict[str, SimJoint]:
    """Plant + human per present joint for `scenario` lasting `duration` s (`repeat`:
    the gait starts over after `duration`, for open-ended runs such as `serve`)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; known: {', '.join(SCENARIOS)}")
    sim = params.sim
    rate = params.control.rate_hz
    out: dict[str, SimJoint] = {}
    spec = None
    trace = None
    if scenario == "family":
        from controller.sim.gait_families import family

        # the family has its own length: past its end the user holds the last posture
        # (every family ends standing), or, with `repeat`, starts it over
        trace = family(sim.family, seed=sim.seed, rate_hz=rate)
    elif scenario != "pendulum":
        # a little longer than the run, so the reference never runs out mid-cycle
        spec = gait_scenario(
            scenario,
            duration + (0.0 if repeat else 1.0),
            seed=sim.seed,
            speed=sim.walk_speed,
            asymmetry=sim.asymmetry,
            leg_length=sim.leg_length,
        )
    for j in params.hardware.joints:
        if not j.present:
            continue
        if scenario == "pendulum":
            q0 = sim.com_angle + PENDULUM_DEFLECTION
            human = Human.holding(sim, q0, release_at=PENDULUM_RELEASE_S)
        elif j.role == "hip" and trace is not None:
            human = Human.walking_family(sim, trace, j.side, repeat=repeat)
            q0 = human.target(0.0)[0]
        elif j.role == "hip" and spec is not None:
            human = Human.walking(sim, spec, j.side, rate, repeat=repeat)
            q0 = human.target(0.0)[0]
        else:  # knees: the synthetic gait is hip-only; the user keeps the knee still
            q0 = 0.0
            human = Human.holding(sim, q0)
        plant = JointPlant(sim, FACTORY.gear_ratio, human, q0=q0)  # the drive's 0x3003
        plant.motor_locked = drive_mode == "stiff"
        out[j.name] = SimJoint(j, plant, human)
    return out


def interaction_by_leg(joints: dict[str, SimJoint]) -> dict[str, float]:
    """The user's cuff torque at each hip (Nm), from the last step."""
    return {
        sj.joint.side: sj.plant.interaction_torque
        for sj in joints.values()
        if sj.joint.role == "hip"
    }


@dataclass(slots=True)
class PlantFeedback:
    """The fields of the drive layer's JointFeedback, read straight off the plant."""

    q: float
    q_motor: float
    torque_actual: float
    statusword: int = 0x1237  # Operation enabled, voltage enabled, remote, target reached
    state: str = "Operation enabled"
    fresh: bool = True


class PlantNetwork:
    """The plants without CAN: cycle() steps each plant one period with the torque and
    returns exact angles. Only for measuring what the CAN layer costs."""

    def __init__(self, params: Params, joints: dict[str, SimJoint]) -> None:
        self.joints = joints
        self.dt = 1.0 / params.control.rate_hz
        self.sync_interval = self.dt  # every step is one period

    def bring_up(self) -> None:
        pass

    def cycle(self, torques: dict[str, float]) -> dict[str, PlantFeedback]:
        out = {}
        dt = self.dt
        for name, sj in self.joints.items():
            pl = sj.plant
            pl.step(torques.get(name, 0.0), dt)
            out[name] = PlantFeedback(pl.output_angle, pl.motor_output_angle, pl.torque_actual)
        return out

    def events(self) -> list[Any]:
        return []

    degraded = False  # no heartbeats or bus to lose

    def persistent_faults(self) -> list[Any]:
        return []

    def disable_all(self) -> None:
        pass

    def fault_reset(self) -> None:
        pass

    def close(self) -> None:
        pass


class SimulatedExoskeleton:
    """The plants and users of a scenario behind SimulatedDrives on a `virtual` bus."""

    def __init__(
        self,
        params: Params,
        scenario: str = "stop-go",
        duration: float = 120.0,
        *,
        drive_mode: str = "config",
        repeat: bool = False,
        channel: str | None = None,
        wall_clock: bool = False,
    ) -> None:
        from controller.sim.channel import SimulatedBus

        self.params = params
        self.scenario = scenario
        self.joints = build_joints(params, scenario, duration, drive_mode, repeat)
        plants = {name: sj.plant for name, sj in self.joints.items()}
        self.bus = SimulatedBus(params, channel, plants, wall_clock=wall_clock)

    def master_network(self) -> Any:
        """The master DriveNetwork on its own end of the channel, pumped by this bus."""
        return self.bus.master_network()

    def pump(self) -> None:
        self.bus.pump()

    def drive(self, name: str) -> Any:
        """The SimulatedDrive of a joint (for fault injection)."""
        return self.bus.drive(name)

    def plant(self, name: str) -> JointPlant:
        return self.joints[name].plant

    def interaction(self) -> dict[str, float]:
        return interaction_by_leg(self.joints)

    def human_work(self) -> dict[str, float]:
        """Work the user has done on each hip link since start (J; < 0: assisted)."""
        return {
            sj.joint.side: sj.plant.human_work
            for sj in self.joints.values()
            if sj.joint.role == "hip"
        }

    def probe(self) -> SimProbe:
        return SimProbe(self.joints)

    def close(self) -> None:
        self.bus.close()


SIM_SIGNALS = ("cuff", "contact", "user_power", "moment", "leg_velocity", "normative", "phase")


class SimProbe:
    """Samples what only the simulator knows, per hip, once per control cycle (call
    sample() after each cycle): the cuff torque on the link (Nm), the gear's contact
    torque referred to the motor side (Nm), the power into the user through the cuff
    (W), the user's biological hip moment, leg velocity, normative moment and stride
    phase (torque-driven user; zeros otherwise)."""

    def __init__(self, joints: dict[str, SimJoint]) -> None:
        self._hips = [
            (sj.joint.side, sj.plant, sj.human) for sj in joints.values() if sj.joint.role == "hip"
        ]
        self._rows: dict[str, list[tuple[float, ...]]] = {side: [] for side, _, _ in self._hips}

    def sample(self, _k: int = 0) -> None:
        for side, pl, human in self._hips:
            self._rows[side].append(
                (
                    pl.interaction_torque,
                    pl.contact_torque / pl.gear_ratio,
                    pl.user_power,
                    pl.human_moment,
                    pl.leg_velocity,
                    pl.normative_moment,
                    human.phase(pl.t),
                )
            )

    def columns(self) -> dict[str, dict[str, np.ndarray]]:
        """side -> signal (SIM_SIGNALS) -> samples."""
        out = {}
        for side, rows in self._rows.items():
            a = np.asarray(rows, dtype=float).reshape(-1, len(SIM_SIGNALS))
            out[side] = {name: a[:, i] for i, name in enumerate(SIM_SIGNALS)}
        return out
