"""The configuration and runtime parameters: one set of pydantic models.

The config loader (TOML), the HTTP API and the dashboard all validate through these
models, so a value that is rejected in one place is rejected everywhere. SI units:
rad, s, Nm on the motor side. Every model forbids unknown keys and NaN/infinity, and
reads neither a boolean nor a string as a number.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path
from types import UnionType
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from controller.resources import shipped_dir

GEAR_RATIO = 448.0 / 3.0
DEFAULT_CONFIG = shipped_dir("controller", "configs") / "default.toml"
LEGS = ("right", "left")


def _numeric_field(annotation: Any) -> tuple[bool, frozenset[str]]:
    """Whether a field takes numbers (float, int or a Literal of them, alone or in a union
    such as control.cpu's), and the words it also takes (its string Literal values)."""
    origin = get_origin(annotation)
    if origin is Annotated:
        return _numeric_field(get_args(annotation)[0])
    if origin is Literal:
        values = get_args(annotation)
        numeric = any(isinstance(v, int | float) and not isinstance(v, bool) for v in values)
        return numeric, frozenset(v for v in values if isinstance(v, str))
    if origin in (Union, UnionType):
        parts = [_numeric_field(arg) for arg in get_args(annotation)]
        return any(n for n, _ in parts), frozenset().union(*(words for _, words in parts))
    return annotation in (int, float), frozenset()


def _excerpt(value: str, limit: int = 20) -> str:
    # an error never repeats more than a short excerpt of what it was given
    return json.dumps(value if len(value) <= limit else value[:limit] + "...")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, validate_assignment=True)

    @field_validator("*", mode="before")
    @classmethod
    def _numbers_are_numbers(cls, value: Any, info: ValidationInfo) -> Any:
        """Refuse a boolean or a string where a number belongs. Pydantic's lax mode reads
        `torque_limit = true` as 1.0 (the maximum) and "1000" as 1000; both are a slip
        in a file, a --set or a JSON body, never what the user meant. Lax mode stays on
        for the rest: an int for a float (rate_hz = 1000), a dict for a section."""
        if info.field_name is None or not isinstance(value, bool | str):
            return value
        numeric, words = _numeric_field(cls.model_fields[info.field_name].annotation)
        if not numeric or (isinstance(value, str) and value in words):
            return value
        given = ("true" if value else "false") if isinstance(value, bool) else _excerpt(value)
        wanted = ", ".join(["a number", *(f'"{w}"' for w in sorted(words))])
        wanted = " or ".join(wanted.rsplit(", ", 1))
        raise PydanticCustomError(
            "number_type", "{wanted}, not {given}", {"wanted": wanted, "given": given}
        )


class ControlParams(_Section):
    rate_hz: float = Field(1000.0, ge=50.0, le=2000.0, description="control rate, Hz")
    torque_limit: float = Field(
        0.275, gt=0.0, le=1.0, description="saturation of the commanded torque, Nm motor side"
    )
    # How a paced loop waits for its next deadline (docs/control-loop.md has the figures):
    # "spin" busy-waits the whole period (one core stays busy, the caches stay warm, no
    # wake-up to miss); "sleep" sleeps until shortly before the deadline, then spins;
    # "auto" spins when the loop runs SCHED_FIFO with its interpreter to itself (its own
    # process, or a headless run), else sleeps (under the fair scheduler a spinner gets
    # sliced; in the web side's interpreter it would hold the GIL).
    pacing: Literal["auto", "spin", "sleep"] = "auto"
    # the CPU the loop's own process runs on, all others left to the web side: "auto"
    # the highest one if there are two or more (controller/realtime.py); "off" (the
    # default) none: with browsers on the same 2-CPU machine, pinning measured more late
    # cycles (docs/control-loop.md)
    cpu: Annotated[int, Field(ge=0, le=1023)] | Literal["auto", "off"] = "off"
    # PM QoS (controller/realtime.py): 0 keeps idle CPUs polling, so that the loop's
    # wake-up takes microseconds instead of a halted CPU's (a VM's: milliseconds)
    cpu_latency_us: Annotated[int, Field(ge=0, le=10_000)] | Literal["off"] = Field(
        0, description='CPU wake-up latency requested while paced, us ("off": none)'
    )


class TransparencyParams(_Section):
    """The transparency law (controller/law.py; the defaults are derived in
    docs/control-loop.md, "Transparency on a delayed drive")."""

    enabled: bool = True
    # "paper": tau_T = K_T (q - q_M) alone; "damped": plus D (q'_f - q'_M), the
    # optional feedforward, and the set-point shift toward the edge assistance pushes on
    variant: Literal["paper", "damped"] = "damped"
    k_t: float = Field(20.0, ge=0.0, le=200.0, description="K_T, Nm (motor side) per rad")
    d_t: float = Field(
        0.2, ge=0.0, le=5.0, description="D on the relative velocity, Nm s/rad (motor side)"
    )
    velocity_tau: float = Field(
        0.01, gt=0.0, le=0.1, description="low-pass of the output velocity q'_f, s"
    )
    spike_rate: float = Field(
        1.0,
        gt=0.0,
        le=100.0,
        description="relative-velocity estimates this far apart: a jump, rad/s",
    )
    # the rotor's (sim.motor_inertia, docs/simulator.md), where assistance holds an edge
    ff_inertia: float = Field(
        9.3e-6,
        ge=0.0,
        le=1e-3,
        description="rotor inertia fed forward on an edge of the play (0: off), kg m^2",
    )
    # the motor's coulomb friction (docs/simulator.md): fed forward on the link's motion
    ff_friction: float = Field(
        0.004, ge=0.0, le=0.05, description="rotor coulomb friction fed forward (0: off), Nm"
    )
    ff_gear_loss: bool = Field(
        True,
        description="the gear's loss on the assistance fed forward (joints' gear_efficiency)",
    )
    loss_sign_velocity: float = Field(
        0.2, gt=0.0, le=5.0, description="link speed over which the loss feedforward turns, rad/s"
    )
    assist_shift: bool = Field(
        True, description="damped: the set-point moves to the edge the assistance pushes on"
    )
    backlash: float = Field(
        math.radians(0.5), ge=0.0, le=0.05, description="the gear's half-play b, rad"
    )
    shift_torque: float = Field(
        0.02, gt=0.0, le=0.5, description="w_A tau_A at which the shift is tanh(1) of b, Nm"
    )


class AssistanceParams(_Section):
    # K_A and Δt: chosen on the simulated 1.0 m/s walk for the user's effort (docs/
    # control-loop.md, "Assistance that reaches the link"; bench/bench_transparency.py)
    k_a: float = Field(0.35, ge=0.0, le=10.0, description="K_A, Nm (motor side) per rad")
    horizon: float = Field(0.2, ge=0.0, le=0.5, description="prediction horizon Δt, s")
    # p_max and epsilon: tuned with the oscillator (docs/oscillators.md)
    p_max: float = Field(0.0627, gt=0.0, le=0.5, description="|p| below which w_A > 0.5, rad")
    epsilon: float = Field(0.0104, gt=0.0, le=0.2, description="width of the w_A transition, rad")
    smoothing_tau: float = Field(
        0.0, ge=0.0, le=0.2, description="low-pass of the applied assistance w_A tau_A, s"
    )
    right: bool = True
    left: bool = True


class OscillatorParams(_Section):
    """The adaptive-oscillator pool; defaults from `exoassist tune` (docs/oscillators.md)."""

    variant: Literal["paper", "robust", "normalised"] = "normalised"
    n: int = Field(4, ge=1, le=8, description="number of oscillators (harmonics)")
    # with scale_gains (robust) the three gains apply at ω = gain_omega_ref
    k_phi: float = Field(28.5, ge=0.0, le=1000.0, description="phase coupling gain, 1/(rad s)")
    k_omega: float = Field(48.3, ge=0.0, le=1000.0, description="frequency gain, 1/(rad s^2)")
    k_alpha: float = Field(1.252, ge=0.0, le=200.0, description="amplitude gain, 1/s")
    omega_init: float = Field(4.459, gt=0.0, le=30.0, description="initial ω, rad/s")
    omega_min: float = Field(1.9, gt=0.0, le=30.0, description="lower ω bound (robust), rad/s")
    omega_max: float = Field(9.926, gt=0.0, le=30.0, description="upper ω bound (robust), rad/s")
    # --- robust additions; each one can be switched off (see docs/oscillators.md) ---
    clamp_omega: bool = Field(True, description="robust: keep ω within [omega_min, omega_max]")
    amplitude_max: float = Field(1.2, gt=0.0, le=5.0, description="robust: |α_i| bound, rad")
    init_offset: bool = Field(True, description="robust: α_0 starts at the first sample of q")
    gate_standing: bool = Field(True, description="robust: freeze learning, fade out assistance")
    standing_speed: float = Field(
        0.1501, gt=0.0, le=5.0, description="robust: joint speed above which the user moves, rad/s"
    )
    activity_tau: float = Field(
        0.2209, gt=0.0, le=5.0, description="robust: still for this long => standing, s"
    )
    gate_tau: float = Field(0.162, gt=0.0, le=5.0, description="robust: gate fade time constant, s")
    stop_detect: bool = Field(
        True, description="robust: standing at once when the leg is still but expected to move"
    )
    stop_tau: float = Field(0.0516, gt=0.0, le=1.0, description="robust: ... for this long, s")
    filter_p: bool = Field(True, description="robust: w_A from a low-passed |p|")
    p_filter_tau: float = Field(
        0.2535,
        gt=0.0,
        le=5.0,
        description="robust: |p| filter (falling, unless release_per_stride), s",
    )
    p_attack_tau: float = Field(
        0.282, gt=0.0, le=5.0, description="robust: |p| filter while |p| rises, s"
    )
    positive_amplitude: bool = Field(
        True, description="robust: keep α_i >= 0 by moving the sign into the phase"
    )
    lock_guard: bool = Field(True, description="robust: undo a lock to a sub-harmonic ω/j")
    lock_ratio: float = Field(
        1.5, gt=1.0, le=10.0, description="robust: α_j > lock_ratio * α_1 means a lock to ω/j"
    )
    lock_min_amplitude: float = Field(
        0.05, ge=0.0, le=1.0, description="robust: ... and α_j above this, rad"
    )
    restart_on_stop: bool = Field(
        True, description="robust: clean restart (last locked ω) when the user stops"
    )
    scale_gains: bool = Field(
        True, description="robust: gains per stride: k_phi, k_alpha x ω/ref, k_omega x (ω/ref)²"
    )
    gain_omega_ref: float = Field(
        6.283, gt=0.0, le=30.0, description="robust: ω at which the gains apply as set, rad/s"
    )
    error_boost: bool = Field(True, description="robust: larger k_alpha while |p| is large")
    boost_gain: float = Field(
        3.379, ge=1.0, le=20.0, description="robust: k_alpha factor at |p|_f >= boost_p"
    )
    boost_p: float = Field(
        0.2716, gt=0.0, le=1.0, description="robust: |p|_f of the full boost, rad"
    )

    start_boost: bool = Field(
        True, description="robust: larger gains after each start, annealed per stride"
    )
    start_gain: float = Field(2.0, ge=1.0, le=20.0, description="robust: gain factor at the start")
    start_strides: float = Field(
        2.0, gt=0.0, le=20.0, description="robust: decay of the start factor, strides"
    )
    release_per_stride: bool = Field(
        True, description="robust: |p| filter falls with p_release_strides x the stride period"
    )
    p_release_strides: float = Field(
        0.15, gt=0.0, le=5.0, description="robust: |p| filter fall time constant, strides"
    )
    relative_w: bool = Field(True, description="robust: w_A from |p|_f x w_amplitude_ref / α_1")
    w_amplitude_ref: float = Field(
        0.22, gt=0.0, le=5.0, description="robust: α_1 at which p_max applies as set, rad"
    )
    # --- normalised variant (controller/oscillator_normalised.py; also n, ω bounds) ---
    meas_noise: float = Field(
        0.027,
        gt=0.0,
        le=0.5,
        description="normalised: SD of the hip angle the periodic model does not explain, rad",
    )
    lock_strides: float = Field(
        2.8,
        gt=0.0,
        le=50.0,
        description="normalised: settling time of phase and ω after a change of cadence, strides",
    )
    shape_strides: float = Field(
        1.5, gt=0.0, le=50.0, description="normalised: waveform adaptation time constant, strides"
    )
    periodicity_max: float = Field(
        0.26,
        gt=0.0,
        le=1.0,
        description="normalised: assist while RMS(q(t) - q(t - stride)) / (√2 SD q) is below this",
    )
    amplitude_min: float = Field(
        0.031,
        ge=0.0,
        le=1.0,
        description="normalised: fundamental amplitude that counts as walking, rad",
    )

    @model_validator(mode="after")
    def _bounds_ordered(self) -> OscillatorParams:
        if self.omega_min >= self.omega_max:
            raise ValueError("oscillator.omega_min must be below oscillator.omega_max")
        return self


class SafetyParams(_Section):
    stale_cycles: int = Field(3, ge=1, le=100, description="cycles without feedback => fault")
    encoder_disagreement: float = Field(
        0.0349, gt=0.0, le=0.5, description="|q - q_M| beyond the backlash => fault, rad"
    )
    overrun_streak: int = Field(20, ge=1, le=10000, description="consecutive late cycles => fault")
    late_threshold_s: float = Field(0.0005, gt=0.0, le=0.1, description="a cycle this late is late")
    # The web side beats every 50 ms (app/api.py); a loop in its own process switches
    # assistance off once the newest beat is older than web_timeout_s, and latches a
    # "web" fault (zero torque) after web_fault_delay_s more of silence. Worst case from
    # the web side stopping to assistance off: web_timeout_s + 10 ms (the watchdog's
    # poll) + one cycle; to zero torque add web_fault_delay_s: the defaults hold the
    # 200 ms and 500 ms bars (zero torque at most 0.36 s after the last beat: at 0.25
    # a loaded machine's slower watchdog was once seen at 0.53 s). Two stages, because
    # a loaded machine can leave the web side unscheduled for ~150 ms: such a hiccup
    # costs the assistance, not the transparency the user walks with.
    web_timeout_s: float = Field(
        0.15, ge=0.06, le=2.0, description="web side silent this long => assistance off, s"
    )
    web_fault_delay_s: float = Field(
        0.2, ge=0.0, le=2.0, description="... and this much longer => zero torque (fault), s"
    )
    # While the web side starts (the dashboard, then the API's event loop: a few seconds
    # on a loaded machine) the control process beats for it, for at most web_start_s;
    # no leg is assisted until the API's own first beat. A start that hangs longer is a
    # web side that stopped: the silence's fault, as above
    web_start_s: float = Field(
        30.0, ge=1.0, le=600.0, description="the API's first beat within this, s"
    )


SIM_CHANNEL = "exoassist"  # the simulator's python-can `virtual` channel by default


class CanParams(_Section):
    # None (the default): the simulator's `virtual` bus on SIM_CHANNEL for kind = "sim";
    # python-can's own configuration (~/.canrc, /etc/can.conf, CAN_INTERFACE,
    # CAN_CHANNEL, CAN_BITRATE) for kind = "can", as python-can users expect
    interface: str | None = None
    channel: str | None = None
    bitrate: int = Field(1_000_000, ge=10_000, le=1_000_000)
    host_node_id: int = Field(127, ge=1, le=127, description="this host's heartbeat: 0x700 + id")
    sdo_timeout_s: float = Field(0.5, gt=0.0, le=10.0, description="SDO answer timeout, s")
    tpdo_timeout_periods: float = Field(
        0.8, gt=0.0, le=1.0, description="wait for the TPDOs answering a SYNC, control periods"
    )
    trace: str = Field(
        "",
        description="log the master's frames to this .blf/.asc/.log/.csv file (and each "
        "recording's to REC.blf beside it); empty: off",
    )


class JointParams(_Section):
    name: str = Field(..., min_length=1, max_length=32)
    side: Literal["right", "left"]
    role: Literal["hip", "knee"] = "hip"
    node_id: int = Field(..., ge=1, le=127)
    present: bool = True
    # The drive's own configuration (controller/canopen/drive_config.py): None takes the
    # drive's value at bring-up; a value given here must agree with it or bring-up stops,
    # naming both. Commission the drive once (EPOS Studio) instead of copying values here.
    gear_ratio: float | None = Field(None, gt=0.0, description="0x3003 gear reduction")
    motor_counts_per_rev: int | None = Field(
        None, ge=4, description="motor incremental encoder, quad counts (4 x 0x3010:01)"
    )
    output_counts_per_rev: int | None = Field(
        None, ge=4, description="absolute encoder at the output (2^single-turn bits, 0x3012:02)"
    )
    rated_torque: float | None = Field(None, gt=0.0, description="0x6076 motor rated torque, Nm")
    # Not in the drive's dictionary: the gearhead's datasheet value (maxon GP 42 C, three
    # stages: 72 % maximum efficiency, P_out / P_in while the motor drives). The hip
    # torque on screen and the assistance's loss feedforward use it.
    gear_efficiency: float = Field(
        0.72, gt=0.2, le=1.0, description="gearhead efficiency while driving (datasheet)"
    )
    # how the encoders are mounted: not the drive's to know
    motor_sign: Literal[-1, 1] = 1
    output_sign: Literal[-1, 1] = 1
    output_offset: float = Field(0.0, ge=-math.pi, le=math.pi, description="absolute zero, rad")


def _default_joints() -> list[JointParams]:
    return [
        JointParams(name="hip_right", side="right", role="hip", node_id=1),
        JointParams(name="hip_left", side="left", role="hip", node_id=2),
    ]


def _default_joint_tables() -> list[dict[str, Any]]:
    return [j.model_dump(exclude_defaults=True) for j in _default_joints()]


class HardwareParams(_Section):
    kind: Literal["sim", "can"] = "sim"
    can: CanParams = Field(default_factory=CanParams)
    heartbeat_ms: int = Field(100, ge=10, le=10000, description="host heartbeat period, ms")
    joints: list[JointParams] = Field(default_factory=_default_joints)

    @model_validator(mode="after")
    def _unique_joints(self) -> HardwareParams:
        names = [j.name for j in self.joints]
        nodes = [j.node_id for j in self.joints if j.present]
        if len(set(names)) != len(names):
            raise ValueError("hardware.joints: names must be unique")
        if len(set(nodes)) != len(nodes):
            raise ValueError("hardware.joints: node ids must be unique")
        hips = [(j.side) for j in self.joints if j.role == "hip"]
        if len(set(hips)) != len(hips):
            raise ValueError("hardware.joints: at most one hip per side")
        return self


class SimParams(_Section):
    """Plant and human of the simulator (see controller/sim/plant.py)."""

    # Every value is bounded by what a person and this actuator can be (the sources at
    # each key): the simulator integrates what it is given, and a value beyond them only
    # ends a run in an overflow. Within the bounds, _stable_step below keeps each
    # combination inside the integrator's stability limit.
    #
    # The link is the exoskeleton's thigh segment strapped to the user (the user's own
    # leg is the human's business): what the drive moves and the cuff must drag. Its mass
    # at most a whole adult thigh's (de Leva 1996: 14 % of body mass, 14 kg at 100 kg),
    # its centre of mass on the thigh (hip to knee about 0.25 x height, 0.45 m at 1.8 m)
    link_mass: float = Field(1.5, gt=0.0, le=15.0, description="exoskeleton link mass, kg")
    com_distance: float = Field(0.2, gt=0.0, le=0.5, description="hip axis to centre of mass, m")
    com_angle: float = Field(
        0.1, ge=-1.0, le=1.0, description="eccentric CoM: the link hangs at q = com_angle, rad"
    )
    # from a bare bar (0.3 kg, 0.2 m: 4e-3 kg m^2) up to a link bolted to the bench
    # (1e3: tests hold the link so); a heavy link only moves less, a light one limits
    # the step (_stable_step)
    link_inertia: float = Field(
        0.075, ge=1e-3, le=1e3, description="link inertia about the hip, kg m^2"
    )
    # a hip joint's bearings: a hundred times the default is a brake, not a bearing
    link_damping: float = Field(0.1, ge=0.0, le=10.0, description="passive joint damping, Nm s/rad")
    # 0: the link swings in a horizontal plane; Earth's is at most 9.83 m/s^2
    gravity: float = Field(9.81, ge=0.0, le=10.0, description="m/s^2")
    # planetary heads of the 40 mm class (docs/simulator.md: 5000 Nm/rad typical), a
    # decade either way
    gear_stiffness: float = Field(
        5000.0,
        ge=500.0,
        le=50_000.0,
        description="contact stiffness outside the backlash, Nm/rad output side",
    )
    gear_damping: float = Field(
        8.0, ge=0.0, le=80.0, description="contact damping, Nm s/rad output side"
    )
    # a numerical smoothing, not a property of the motor: below its no-load speed
    # (600 rad/s) and not so small that tanh becomes a step
    friction_smoothing: float = Field(
        0.1,
        ge=1e-3,
        le=100.0,
        description="motor speed over which coulomb friction builds up, rad/s",
    )
    backlash: float = Field(math.radians(0.5), ge=0.0, le=0.1, description="± half-play, rad")
    # the EC 45 flat's 9.3e-6 (docs/simulator.md); up to the EC 90 flat's class (3e-4)
    # with margin; transparency.ff_inertia has the same upper bound
    motor_inertia: float = Field(9.3e-6, ge=1e-6, le=1e-3, description="rotor + gear input, kg m^2")
    # maxon GP 42 C, three stages: 72 % maximum efficiency (docs/simulator.md); the same
    # lower bound as a joint's gear_efficiency
    gear_efficiency: float = Field(0.72, gt=0.2, le=1.0)
    # the motor's whole no-load torque is about 10 mNm (docs/simulator.md): ten times it
    friction_coulomb: float = Field(0.004, ge=0.0, le=0.1, description="motor side, Nm")
    # the motor's no-load friction less its coulomb part, over its no-load speed
    # (docs/simulator.md: maxon EC 45 flat datasheet class); nothing tuned
    friction_viscous: float = Field(1.0e-5, ge=0.0, le=1e-3, description="motor side, Nm s/rad")
    # where the drive limits the motor's current: 0x3001:02 = 9.52 A times the torque
    # constant 0x3001:05 = 107.6 mNm/A (maxon's DCF, the simulated drive's factory OD),
    # as 0x6071's ±2000 per mille of the 0.512 Nm rated torque; it was 0.5 (the rated
    # torque, which the drive exceeds up to twice). An EC 90 flat's stall torque is < 5 Nm
    motor_torque_limit: float = Field(
        1.0247, gt=0.0, le=5.0, description="motor side peak torque, Nm"
    )
    # the cuff and the soft tissue under it (docs/simulator.md: 200 Nm/rad), ten times
    human_stiffness: float = Field(
        200.0, ge=0.0, le=2000.0, description="human-leg coupling, Nm/rad"
    )
    human_damping: float = Field(4.0, ge=0.0, le=100.0, description="human-leg coupling, Nm s/rad")
    # The walking user (controller/sim/human.py, docs/simulator.md): "torque", a hip
    # driven by the normative biological moment plus impedance feedback around the
    # gait, whose effort changes with what the exoskeleton does; "position", the older
    # infinitely strong position source behind the cuff.
    human_model: Literal["torque", "position"] = "torque"
    body_mass: float = Field(75.0, gt=0.0, le=300.0, description="the user's mass, kg")
    # a whole leg about the hip, from a small child's (0.1) to beyond a heavy adult's
    leg_inertia: float = Field(
        1.5, ge=0.1, le=10.0, description="the user's leg about the hip, kg m^2"
    )
    hip_stiffness: float = Field(
        150.0, ge=0.0, le=5000.0, description="the user's feedback around the gait, Nm/rad"
    )
    hip_damping: float = Field(15.0, ge=0.0, le=500.0, description="... and its damping, Nm s/rad")
    # The simulated subject of the "walk" scenario (docs/simulator.md, "Subjects"): its
    # speed, how much smaller the left hip's range of motion is, and its leg length,
    # which sets cadence, range and hip moment by dynamic similarity (equal Froude
    # number v^2 / (g L), Alexander & Jayes 1983) around the normative data's 0.9 m.
    # The person's leg inertia is `leg_inertia` (it grows with m L^2: set both).
    walk_speed: float = Field(1.0, gt=0.0, le=2.5, description="walking speed (walk), m/s")
    asymmetry: float = Field(
        0.0, ge=0.0, le=0.6, description="left hip range of motion 1 - this of the right's (walk)"
    )
    leg_length: float = Field(
        0.9, ge=0.5, le=1.3, description="the subject's leg length (hip height), m"
    )
    # numpy's generators take a non-negative seed; TOML's integers are 64-bit
    seed: int = Field(1, ge=0, le=2**63 - 1)
    # The evaluation family the user of the "family" scenario walks (or stands, sits and
    # rises) along: controller/sim/gait_families.py, drawn with `seed` at the control
    # rate; the closed-loop evaluation of the estimators (bench/bench_gait.py).
    family: str = Field("steady", description="gait family of the family scenario")
    # How the simulated drive times a cycle (docs/simulator.md). "epos4": as a real
    # EPOS4 in CST, the encoders sampled at the SYNC and the torque of the RPDO before
    # it applied from the next SYNC on (one period from measurement to actuation);
    # "ideal": the older simulator that answered with the state after the torque's
    # step (no delay): kept only to show what it hid.
    drive_timing: Literal["epos4", "ideal"] = "epos4"
    current_lag_s: float = Field(
        0.0, ge=0.0, le=0.01, description="first-order lag of the drive's current loop, s"
    )
    # Late cycles (docs/simulator.md): a share of the SYNCs comes late by a uniform
    # 1-3 ms (by default), the plant holding the torque that much longer, the controller
    # none the wiser (its period is nominal). Deterministic from `seed`.
    late_fraction: float = Field(0.0, ge=0.0, le=0.5, description="share of late SYNCs")
    late_min_s: float = Field(0.001, ge=0.0, le=0.1, description="shortest lateness, s")
    late_max_s: float = Field(0.003, ge=0.0, le=0.1, description="longest lateness, s")
    # 2 at 1 kHz: the stiffest mode (gear contact, ~300 rad/s) at 0.15 rad per step; 4
    # gives the same transparency figures within 1 %
    substeps: int = Field(2, ge=1, le=100, description="physics steps per control cycle")

    @field_validator("family")
    @classmethod
    def _known_family(cls, name: str) -> str:
        # imported here: the families module imports this one (LEGS)
        from controller.sim.gait_families import FAMILIES

        if name not in FAMILIES:
            raise ValueError(f"unknown gait family {name!r}; known: {', '.join(FAMILIES)}")
        return name

    @model_validator(mode="after")
    def _stable_step(self) -> SimParams:
        """Refuse values that each lie within their bounds but together make the
        plant's explicit steps diverge (a stiff gear on a light link, say), which would
        end a run in an overflow instead of an error here.

        Per body (link, rotor, the user's leg) the stiffness and damping of everything
        acting on it over its inertia bound its fastest mode (Gershgorin: twice each
        coupling); semi-implicit Euler is stable for (omega h)^2 + 2 gamma h < 4, and
        these values may use half of that, at the longest step the plant takes."""
        # imported here: the plant imports this module (SimParams)
        from controller.sim.plant import MAX_SUBSTEP_S as h

        k_g, d_g = self.gear_stiffness, self.gear_damping
        k_h, d_h = self.human_stiffness, self.human_damping
        mgl = self.link_mass * self.gravity * self.com_distance
        gear, cuff = ["gear_stiffness", "gear_damping"], ["human_stiffness", "human_damping"]
        # body: (stiffness, damping, inertia, its key, the keys acting on it)
        bodies = {
            "link": (2 * (k_g + k_h) + mgl, 2 * (d_g + d_h) + self.link_damping,
                     self.link_inertia, "link_inertia", gear + cuff),
            # the rotor in output coordinates, through the sim drive's gear
            "rotor": (2 * k_g, 2 * d_g, self.motor_inertia * GEAR_RATIO**2,
                      "motor_inertia", gear),
        }  # fmt: skip
        if self.human_model == "torque":
            bodies["user's leg"] = (2 * k_h + self.hip_stiffness, 2 * d_h + self.hip_damping,
                                    self.leg_inertia, "leg_inertia",
                                    [*cuff, "hip_stiffness", "hip_damping"])  # fmt: skip
        for body, (stiffness, damping, inertia, key, acting) in bodies.items():
            factor = (stiffness * h * h + 2 * damping * h) / inertia / 2.0
            if factor > 1.0:
                raise PydanticCustomError(
                    "unstable_sim",
                    "{key} {inertia} is {factor} times too small for the stiffness and "
                    "damping on the {body} at the simulator's {step_ms} ms step (the run "
                    "would diverge): raise it or lower {acting}",
                    {
                        "key": key,
                        "inertia": f"{getattr(self, key):g}",
                        "factor": f"{factor:.2g}",
                        "body": body,
                        "step_ms": f"{h * 1000.0:g}",
                        "acting": ", ".join(acting[:-1]) + " or " + acting[-1],
                    },
                )
        return self


class Params(_Section):
    control: ControlParams = Field(default_factory=ControlParams)
    transparency: TransparencyParams = Field(default_factory=TransparencyParams)
    assistance: AssistanceParams = Field(default_factory=AssistanceParams)
    oscillator: OscillatorParams = Field(default_factory=OscillatorParams)
    safety: SafetyParams = Field(default_factory=SafetyParams)
    hardware: HardwareParams = Field(default_factory=HardwareParams)
    sim: SimParams = Field(default_factory=SimParams)


# Sections that may change while the loop runs; the rest needs a restart.
TUNABLE_SECTIONS = ("control", "transparency", "assistance", "oscillator", "safety")
# Keys that must not change while the loop runs even inside a tunable section.
RESTART_KEYS = {
    ("control", "rate_hz"),
    ("control", "pacing"),
    ("control", "cpu_latency_us"),
    ("control", "cpu"),
    ("oscillator", "n"),
}


class ConfigError(ValueError):
    """A configuration or parameter change that was refused; the message says why."""


def deep_merge(base: dict[str, Any], patch: dict[str, Any]) -> dict[str, Any]:
    """`patch` merged into a copy of `base`. A list of named tables (hardware.joints) is
    patched element by element by name, or by position ("0"), from an object:
    {"joints": {"hip_right": {"rated_torque": 0.5}}}."""
    out = copy.deepcopy(base)
    for key, value in patch.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        elif isinstance(value, dict) and _is_named_list(out.get(key)):
            out[key] = _merge_by_name(key, out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _is_named_list(value: Any) -> bool:
    return isinstance(value, list) and all(isinstance(x, dict) and "name" in x for x in value)


def _merge_by_name(key: str, items: list[dict[str, Any]], patch: dict[str, Any]) -> list[Any]:
    names = [str(x["name"]) for x in items]
    for name, body in patch.items():
        if name in names:
            i = names.index(name)
        elif name.isdigit() and int(name) < len(items):
            i = int(name)
        else:
            raise ConfigError(f"{key}: no entry named {name!r} (there are: {', '.join(names)})")
        if not isinstance(body, dict):
            raise ConfigError(f"{key}.{name}: expected keys and values, e.g. {key}.{name}.key=1")
        items[i] = deep_merge(items[i], body)
    return items


def apply_patch(params: Params, patch: dict[str, Any], *, running: bool = False) -> Params:
    """Return a new validated Params with `patch` (nested sections) merged in.

    Raises ConfigError (with every problem named) and leaves `params` untouched.
    With running=True, only tunable sections and keys may change.
    """
    if not isinstance(patch, dict):
        raise ConfigError("a parameter patch is an object of sections")
    if running:
        for section, body in patch.items():
            if section not in TUNABLE_SECTIONS:
                raise ConfigError(f"{section}: cannot change while the controller runs")
            if isinstance(body, dict):
                for key in body:
                    if (section, key) in RESTART_KEYS and body[key] != getattr(
                        getattr(params, section), key, None
                    ):
                        raise ConfigError(f"{section}.{key}: cannot change while running")
    from pydantic import ValidationError

    try:
        return Params.model_validate(deep_merge(params.model_dump(), patch))
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc)) from None


def format_validation_error(exc: Any) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err.get("loc", ()))
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    return "; ".join(parts)


def parse_override(text: str) -> dict[str, Any]:
    """`section.key=value` (value in TOML syntax, bare words as strings) -> nested dict."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    path, raw = text.split("=", 1)
    keys = [k.strip() for k in path.split(".")]
    if len(keys) < 2 or not all(keys):
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    patch: dict[str, Any] = {keys[-1]: value}
    for key in reversed(keys[:-1]):
        patch = {key: patch}
    return patch


def load_params(path: str | Path | None = None, overrides: list[str] | None = None) -> Params:
    """Load a TOML config (default: configs/default.toml) and apply `--set` overrides."""
    if path is not None and not str(path):
        raise ConfigError("--config: empty path (name a TOML file)")  # Path("") is "."
    cfg_path = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        # TOML is UTF-8 by definition: not the locale's encoding; a BOM (Windows editors
        # write one) is not part of the text
        data = tomllib.loads(cfg_path.read_bytes().decode("utf-8-sig"))
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {cfg_path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{cfg_path}: a directory, not a config file") from None
    except OSError as exc:  # permission, a device, ...
        raise ConfigError(f"{cfg_path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{cfg_path}: not UTF-8 text (at byte {exc.start}); TOML files are UTF-8"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{cfg_path}: invalid TOML: {exc}") from None
    patches = [(text, parse_override(text)) for text in overrides or []]
    hw = data.get("hardware")
    by_name = any("joints" in patch.get("hardware", {}) for _, patch in patches)
    if by_name and not (isinstance(hw, dict) and "joints" in hw):
        # a joint addressed by name where the file keeps the default joints
        data = deep_merge(data, {"hardware": {"joints": _default_joint_tables()}})
    merged = data
    for _, patch in patches:
        merged = deep_merge(merged, patch)
    from pydantic import ValidationError

    try:
        return Params.model_validate(merged)
    except ValidationError as exc:
        problem = exc
    # Name the culprit: the file if it is wrong by itself, else the first --set that
    # makes it wrong (a --set that repairs a wrong file is accepted above).
    try:
        Params.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{cfg_path}: {format_validation_error(exc)}") from None
    for text, patch in patches:
        data = deep_merge(data, patch)
        try:
            Params.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"--set {text}: {format_validation_error(exc)}") from None
    raise ConfigError(f"{cfg_path}: {format_validation_error(problem)}")  # not reached


def hip_joint(params: Params, side: str) -> JointParams | None:
    """The hip joint of a side (right or left), present or not; None if there is none."""
    return next((j for j in params.hardware.joints if j.side == side and j.role == "hip"), None)


def without_assistance(params: Params) -> Params:
    """`params` with assistance off on every leg: how a control loop starts again after
    a crash (switched on again deliberately, leg by leg)."""
    legs = dict.fromkeys(LEGS, False)
    return params.model_copy(update={"assistance": params.assistance.model_copy(update=legs)})


def hip_legs(params: Params) -> list[str]:
    """The sides that have a present hip joint (they get the oscillator assistance), in
    the recording's leg order (right, then left)."""
    sides = {j.side for j in params.hardware.joints if j.role == "hip" and j.present}
    return [s for s in LEGS if s in sides]
