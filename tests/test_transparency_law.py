"""The damped transparency law (controller/law.py TransparencyLaw) by hand, and through
the real loop on the honest simulator: no chatter, assistance that reaches the link, a
user whose effort it lowers."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from app.cli import main
from controller.config import Params, apply_patch
from controller.law import TransparencyLaw
from controller.measures import chatter, delivered_fraction, hip_work, metabolic_proxy

DT = 1e-3


def _law(patch: dict | None = None) -> TransparencyLaw:
    return TransparencyLaw(apply_patch(Params(), patch or {}), DT)


def test_the_paper_variant_is_k_t_times_the_gap_exactly() -> None:
    law = _law({"transparency": {"variant": "paper", "k_t": 17.0}})
    for q, qm in ((0.1, 0.095), (-0.3, -0.2991), (0.0, 0.0)):
        assert law.torque(q, qm, 0.05) == 17.0 * (q - qm)


def test_damping_acts_on_the_relative_velocity_not_the_motors() -> None:
    d = 0.2
    patch = {"transparency": {"d_t": d, "k_t": 0.0, "ff_friction": 0.0}}
    # the rotor moves inside the play, the link stands: damping opposes the rotor
    law = _law(patch)
    law.torque(0.0, 0.0, 0.0)
    tau = law.torque(0.0, 0.001, 0.0)  # q'_M = 1 rad/s, q'_f = 0
    assert tau == pytest.approx(-d * 1.0)
    # the rotor moves with the link (both at 1 rad/s): no damping torque, once the
    # link's velocity filter has caught up, whatever the speed
    law = _law(patch)
    taus = [law.torque(k * 0.001, k * 0.001, 0.0) for k in range(500)]
    assert abs(taus[-1]) < 1e-9
    assert max(abs(t) for t in taus) <= d * 1.0


def test_a_late_cycle_jump_of_both_angles_is_no_velocity_spike() -> None:
    # a SYNC 3 ms late: link and rotor moved 4 ms' worth while the law assumes 1 ms;
    # v_f - v_m would read 3 rad/s of relative motion, the gap did not move at all
    law = _law({"transparency": {"k_t": 0.0, "ff_friction": 0.0}})
    for k in range(300):
        law.torque(k * 0.001, k * 0.001, 0.0)
    q = 299 * 0.001 + 0.004
    assert law.torque(q, q, 0.0) == 0.0


def test_a_late_interval_that_the_master_measured_reads_the_true_velocity() -> None:
    # the rotor moves 1 rad/s against a standing link; a SYNC 3 ms late is 4 ms of it,
    # told to the law: the damper sees the same 1 rad/s, not 4 (nor the gap's fallback)
    d = 0.2
    law = _law({"transparency": {"k_t": 0.0, "ff_friction": 0.0, "d_t": d}})
    for k in range(300):
        law.torque(0.0, k * 0.001, 0.0)
    tau = law.torque(0.0, 299 * 0.001 + 0.004, 0.0, 0.004)
    assert tau == pytest.approx(-d * 1.0, rel=1e-6)
    # the link's own velocity filter steps by the longer interval too
    patch = {"k_t": 0.0, "d_t": 0.0, "ff_friction": 0.0, "ff_gear_loss": False,
             "assist_shift": False, "ff_inertia": 1e-5}  # fmt: skip
    law = _law({"transparency": patch})
    for k in range(300):  # assistance holds the rotor on an edge: the inertia term is on
        law.torque(k * 0.001, k * 0.001, 0.1)
    assert abs(law.torque(0.299 + 0.004, 0.299 + 0.004, 0.1, 0.004)) < 1e-9  # no acceleration


def test_the_rotors_inertia_is_fed_forward_where_assistance_holds_an_edge_only() -> None:
    j = 1e-5
    patch = {"k_t": 0.0, "d_t": 0.0, "ff_friction": 0.0, "ff_gear_loss": False,
             "assist_shift": False, "ff_inertia": j}  # fmt: skip
    law, free = _law({"transparency": patch}), _law({"transparency": patch})
    acc = 2.0  # rad/s^2 at the link, from rest
    for k in range(1000):  # 1 s: the filters have long settled on the ramp of velocity
        q = 0.5 * acc * (k * DT) ** 2
        tau = law.torque(q, q, 0.1)  # tanh(0.1 / shift_torque) ~ 1: on the edge
        tau_free = free.torque(q, q, 0.0)
    assert tau == pytest.approx(j * law.n * acc, rel=0.02)  # J_m N q'' on the motor side
    assert tau_free == 0.0  # inside the play the spring carries the rotor


def test_the_gears_loss_on_the_assistance_is_fed_forward_on_the_motion() -> None:
    eta = Params().hardware.joints[0].gear_efficiency
    patch = {"transparency": {"k_t": 0.0, "d_t": 0.0, "ff_friction": 0.0, "ff_inertia": 0.0,
                              "assist_shift": False}}  # fmt: skip
    law = _law(patch)
    for k in range(200):  # the link moves forward at 1 rad/s, >> loss_sign_velocity
        tau = law.torque(k * 0.001, k * 0.001, 0.1)
    assert tau == pytest.approx((1.0 / eta - 1.0) * 0.1, rel=1e-3)
    law.reset()
    for k in range(200):  # backwards: the gear's loss now helps the assistance along
        tau = law.torque(-k * 0.001, -k * 0.001, 0.1)
    assert tau == pytest.approx(-(1.0 / eta - 1.0) * 0.1, rel=1e-3)
    off = _law({"transparency": {**patch["transparency"], "ff_gear_loss": False}})
    for k in range(200):
        assert off.torque(k * 0.001, k * 0.001, 0.1) == 0.0


def test_assistance_at_the_pushing_edge_is_not_cancelled() -> None:
    p = Params()
    b, k_t = p.transparency.backlash, p.transparency.k_t
    law = _law({"transparency": {"d_t": 0.0, "ff_friction": 0.0}})
    assist = 0.2  # >> shift_torque: the set-point sits on the edge
    # the motor ahead of the link by b: on the edge it pushes on
    tau_edge = law.torque(0.1, 0.1 + b, assist)
    assert abs(tau_edge) < 0.01 * k_t * b
    # the paper law would pull it back by K_T b (about 0.17 Nm), cancelling most of it
    paper = _law({"transparency": {"variant": "paper"}})
    assert paper.torque(0.1, 0.1 + b, assist) == pytest.approx(-k_t * b)
    # beyond the edge (the gear winding up under the load): hardly undone
    law.reset()
    assert abs(law.torque(0.1, 0.1 + 1.5 * b, assist)) < 0.02 * k_t * b
    # behind the edge the term pushes the motor toward it
    law.reset()
    assert law.torque(0.1, 0.1, assist) > 0.9 * k_t * b
    # no assistance: centred in the play again
    law.reset()
    assert law.torque(0.1, 0.1 + b, 0.0) == pytest.approx(-k_t * b)


def test_measures_by_hand() -> None:
    t = np.arange(0, 10, DT)
    rms, hz = chatter(0.01 * np.sin(2 * math.pi * 20 * t) + 0.2 * np.sin(2 * math.pi * t), DT)
    assert rms == pytest.approx(0.01 / math.sqrt(2), rel=1e-3) and hz == pytest.approx(20.0)
    cmd = np.sin(2 * math.pi * t)
    assert delivered_fraction(cmd, 0.5 * cmd + 0.1 * np.cos(2 * math.pi * t)) == pytest.approx(
        0.5, abs=1e-3
    )
    # moment in phase with velocity over half a cycle, against it over the other half
    m = np.sin(2 * math.pi * t)
    v = np.abs(np.sin(2 * math.pi * t))
    w_pos, w_neg = hip_work(m, v, DT)
    # each positive half-second holds the integral of sin^2 over it, 0.25 J; ten of them
    assert w_pos == pytest.approx(-w_neg, rel=1e-3) and w_pos == pytest.approx(2.5, rel=1e-3)
    assert metabolic_proxy(2.5, -1.2, 1.0) == pytest.approx(2.5 / 0.25 + 1.2 / 1.2)


def _measures(tmp_path, name: str, *args: str) -> dict:
    out = tmp_path / f"{name}.json"
    with contextlib.redirect_stdout(io.StringIO()):
        rc = main(["run", "--scenario", "walk", "--duration", "12", "--metrics", str(out), *args])
    assert rc == 0
    return json.loads(out.read_text())["measures"]


def test_on_the_honest_simulator_the_paper_law_chatters_and_the_damped_one_does_not(
    tmp_path,
) -> None:
    paper = _measures(
        tmp_path, "p", "--drive", "transparent", "--set", "transparency.variant=paper"
    )
    damped = _measures(tmp_path, "d", "--drive", "transparent")
    passive = _measures(tmp_path, "0", "--drive", "passive")
    for leg in ("right", "left"):
        # the backlash limit cycle near sqrt(K_T / (J_m N)) (~19 Hz) with one period delay
        assert paper[leg]["chatter_rms"] > 0.05 and 12.0 < paper[leg]["chatter_hz"] < 30.0
        assert damped[leg]["chatter_rms"] <= 0.01  # the transparency bar
        assert damped[leg]["interaction_rms"] <= passive[leg]["interaction_rms"] / 4
        # the drive reports what it applied, two cycles after the command (EPOS4 timing)
        assert damped[leg]["tau_actual_rms_error"] < 1e-3


def test_assistance_reaches_the_link_and_lowers_the_users_positive_work(tmp_path) -> None:
    transparent = _measures(tmp_path, "t", "--drive", "transparent")
    assist = _measures(tmp_path, "a", "--drive", "assist")
    unshifted = _measures(
        tmp_path, "u", "--drive", "assist", "--set", "transparency.assist_shift=false"
    )
    for leg in ("right", "left"):
        a, t, u = assist[leg], transparent[leg], unshifted[leg]
        # without the shift the transparency term cancels much of it (the known
        # cancellation); with it, the gear's loss and the rotor's inertia fed forward,
        # the bar of 0.8 arrives
        assert a["delivered_fraction"] >= 0.8
        assert a["delivered_fraction"] > u["delivered_fraction"] + 0.2
        assert a["positive_work_j"] < 0.85 * t["positive_work_j"]
        assert a["metabolic_proxy_w"] < t["metabolic_proxy_w"]
        assert a["assist_power_w"] > 0.0 > t["assist_power_w"]
        assert a["chatter_rms"] <= 0.02  # the bar with assistance


def test_the_peak_moment_is_the_mean_of_each_strides_peak() -> None:
    from controller.measures import stride_peak

    t = np.arange(0.0, 3.5, 0.001)  # 3.5 strides at 1 Hz, the peaks 10, 20, 30 (and 40)
    amp = 10.0 * (1.0 + np.floor(t))
    x = amp * np.sin(2.0 * np.pi * t)
    # the last, unfinished stride is left out; one sample of 99 moves the mean by 23
    assert stride_peak(x, t) == pytest.approx(20.0, rel=1e-4)
    x[1500] = 99.0
    assert stride_peak(x, t) == pytest.approx((10.0 + 99.0 + 30.0) / 3.0, rel=1e-4)
    assert stride_peak(x[:500], t[:500]) == pytest.approx(10.0, rel=1e-4)  # < 1 stride
