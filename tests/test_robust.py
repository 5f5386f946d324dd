"""Acceptance of the robust oscillator pool (the config's robust values) on synthetic gait.

All runs use the real control law (JointLaw, scalar pool) at 1 kHz on controller/sim/gait.py
traces. Strides are counted with the gait's own stride phase (GaitTrace.phase, in
strides), so "2 strides" means two strides of the simulated walker at that speed.

Definitions used below:
- onset: metrics.sustained_onset (w_A > 0.5 held for 1 s) after the walking segment
  starts (the start of the 0.8 s ramp out of standing), in strides of that leg.
- prediction error: qpred(t) - q(t + horizon), RMS over steady walking (t >= 10 s).
- frequency error: mean ω over steady walking vs mean true 2π f_stride.
- back on track after a speed step: the last time, within 10 strides after the step
  starts, at which either the one-stride moving average of ω is more than 2 % from the
  one-stride moving average of the true ω, or w_A <= 0.5; counted in strides from the
  step start (the 0.8 s ramp included).
- standing ratio: RMS of the applied assistance torque w_A * tau_A while standing still
  (after walking) over its RMS in steady walking.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.config import Params, apply_patch
from controller.law import JointLaw
from controller.metrics import prediction_error, sustained_onset
from controller.oscillators import OscillatorPool
from controller.sim.gait import GaitSpec, Segment, stride_frequency, synthesize


def _robust() -> Params:
    """The defaults with the robust variant: these are its acceptance tests."""
    return apply_patch(Params(), {"oscillator": {"variant": "robust"}})


RATE = 1000.0
LEGS = ("right", "left")

# Targets of issue 2. Where the tuned defaults miss one, the test is marked xfail
# (strict: it fails loudly once the target is met) with the measured figure, and a
# separate regression bound holds what is achieved today. Nothing is loosened silently.
ONSET_TARGET = 2.0  # strides
ONSET_NOW = 2.75  # strides: a bound kept from before the target was met (now 1.77 worst)
RECOVERY_TARGET = 3.0  # strides (met: worst measured 2.44, 0.6 -> 1.5 m/s)
RESTART_NOW = 3.1  # strides: onset after 6 s standing, measured 2.18 (right leg)


def _missed(figure: str):
    return pytest.mark.xfail(strict=True, reason=f"target not met: measured {figure}")


def run(params: Params, spec: GaitSpec, legs=LEGS) -> tuple[object, dict[str, dict]]:
    """The law on a synthetic trace; per leg the recorded signals as arrays."""
    tr = synthesize(spec, RATE)
    out = {}
    for leg in legs:
        law = JointLaw(params, leg)
        rows = [law.step(float(x), float(x)) for x in tr.q[leg]]
        out[leg] = {
            "w": np.array([r.w for r in rows]),
            "omega": np.array([r.omega for r in rows]),
            "qhat": np.array([r.qhat for r in rows]),
            "qpred": np.array([r.qpred for r in rows]),
            "tau_a": np.array([r.w * r.tau_a for r in rows]),
            "alpha": np.array([r.alpha for r in rows]),
        }
    return tr, out


def onset_strides(tr, leg: str, w: np.ndarray, start: float) -> float:
    on = sustained_onset(tr.t, w, after=start)
    assert on is not None, "assistance never switched on"
    k0 = int(np.searchsorted(tr.t, start))
    return float(tr.phase[leg][int(np.searchsorted(tr.t, on))] - tr.phase[leg][k0])


def walk(speed: float, seconds: float, seed: int = 0) -> GaitSpec:
    return GaitSpec((Segment(0.5, 0.0), Segment(seconds - 0.5, speed)), seed=seed)


def _worst_onset(speed: float) -> float:
    worst = 0.0
    for seed in (0, 1):
        tr, out = run(_robust(), walk(speed, 8.0, seed))
        for leg in LEGS:
            worst = max(worst, onset_strides(tr, leg, out[leg]["w"], 0.5))
    print(f"onset at {speed} m/s: worst of 2 seeds x 2 legs {worst:.2f} strides")
    return worst


@pytest.mark.parametrize(
    "speed",
    [
        0.4,
        0.7,
        1.0,
        1.4,
        1.8,
    ],
)
def test_assistance_switches_on_within_two_strides(speed):
    assert _worst_onset(speed) <= ONSET_TARGET


@pytest.mark.parametrize("speed", [0.4, 0.7, 1.0, 1.4, 1.8])
def test_onset_regression_bound(speed):
    assert _worst_onset(speed) <= ONSET_NOW


@pytest.mark.parametrize("speed", [0.4, 1.0, 1.8])
def test_steady_prediction_and_frequency(speed):
    params = _robust()
    tr, out = run(params, walk(speed, 30.0, seed=2))
    steady = tr.t >= 10.0
    for leg in LEGS:
        o = out[leg]
        err = prediction_error(tr.t, tr.q[leg], o["qpred"], params.assistance.horizon)
        rms = math.degrees(float(np.sqrt(np.mean(err[steady[: len(err)]] ** 2))))
        f_err = np.mean(o["omega"][steady]) / np.mean(2 * np.pi * tr.freq[steady]) - 1.0
        print(f"{speed} m/s {leg}: RMS pred {rms:.2f} deg, f error {100 * f_err:+.2f} %")
        assert rms <= 1.5
        assert abs(f_err) <= 0.02
        # assistance stays on in steady walking (no flicker)
        assert np.mean(o["w"][steady] > 0.5) >= 0.99


def _moving_average(x: np.ndarray, n: int) -> np.ndarray:
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x)
    out[n - 1 :] = (c[n:] - c[:-n]) / n
    out[: n - 1] = c[1:n] / np.arange(1, n)
    return out


def _recovery(v1: float, v2: float) -> float:
    t_step = 15.0
    spec = GaitSpec((Segment(0.5, 0.0), Segment(t_step - 0.5, v1), Segment(15.0, v2)), seed=4)
    tr, out = run(_robust(), spec)
    n_win = round(RATE / stride_frequency(v2))  # one stride at the new speed
    om_true = _moving_average(2 * np.pi * tr.freq, n_win)
    k0 = int(np.searchsorted(tr.t, t_step))
    worst = 0.0
    for leg in LEGS:
        o = out[leg]
        om = _moving_average(o["omega"], n_win)
        ph = tr.phase[leg]
        window = (tr.t >= t_step) & (ph <= ph[k0] + 10.0)
        with np.errstate(divide="ignore", invalid="ignore"):  # om_true is 0 while standing
            bad = (np.abs(om / om_true - 1.0) > 0.02) | (o["w"] <= 0.5)
        idx = np.nonzero(window & bad)[0]
        strides = float(ph[idx[-1]] - ph[k0]) if len(idx) else 0.0
        print(f"{v1}->{v2} m/s {leg}: back on track after {strides:.2f} strides")
        worst = max(worst, strides)
    return worst


STEPS = [(0.6, 1.5), (1.6, 0.8), (1.0, 1.3)]


@pytest.mark.parametrize(("v1", "v2"), STEPS)
def test_back_on_track_within_three_strides_after_a_speed_step(v1, v2):
    assert _recovery(v1, v2) <= RECOVERY_TARGET


def test_no_assistance_while_standing_still():
    spec = GaitSpec(
        (Segment(0.5, 0.0), Segment(12.0, 1.0), Segment(6.0, 0.0), Segment(8.0, 1.2)), seed=6
    )
    tr, out = run(_robust(), spec)
    standing = (tr.freq == 0.0) & (tr.t > 1.0) & (tr.t < 19.0)
    steady = tr.walking & (tr.t > 6.0) & (tr.t < 12.0)
    for leg in LEGS:
        ta = out[leg]["tau_a"]
        ratio = float(np.sqrt(np.mean(ta[standing] ** 2)) / np.sqrt(np.mean(ta[steady] ** 2)))
        restart = onset_strides(tr, leg, out[leg]["w"], 18.5)
        print(f"{leg}: standing ratio {ratio:.4f}, onset after the restart {restart:.2f} strides")
        assert ratio < 0.02
        assert restart <= RESTART_NOW  # a restart is a clean start (restart_on_stop)


@pytest.mark.parametrize("speed", [0.4, 1.0, 1.8])
def test_no_harmonic_lock_from_any_initial_omega(speed):
    true = 2 * math.pi * stride_frequency(speed)
    for factor in (0.5, 0.7, 1.4, 2.0):
        params = apply_patch(_robust(), {"oscillator": {"omega_init": factor * true}})
        tr, out = run(params, walk(speed, 20.0, seed=8), legs=("right",))
        late = tr.t >= 12.0
        ratio = np.mean(out["right"]["omega"][late]) / np.mean(2 * np.pi * tr.freq[late])
        print(f"{speed} m/s, omega_init {factor} x true: mean omega {ratio:.3f} x true")
        assert abs(ratio - 1.0) <= 0.02


# ---- each robust addition does what it says and can be switched off ----

ALL_OFF = {
    "clamp_omega": False,
    "init_offset": False,
    "gate_standing": False,
    "filter_p": False,
    "positive_amplitude": False,
    "lock_guard": False,
    "restart_on_stop": False,
    "scale_gains": False,
    "error_boost": False,
    "stop_detect": False,
    "start_boost": False,
    "release_per_stride": False,
    "relative_w": False,
}


def _pool_run(osc: dict, spec: GaitSpec, leg: str = "right"):
    params = apply_patch(_robust(), {"oscillator": osc})
    tr = synthesize(spec, RATE)
    pool = OscillatorPool(params.oscillator, 1.0 / RATE)
    rows = []
    for x in tr.q[leg]:
        e = pool.step(float(x), 0.1)
        s = pool.state
        rows.append((*e, s.omega, *s.alpha))
    return tr, np.array(rows), pool


def test_robust_with_every_addition_off_is_the_paper_variant():
    spec = walk(1.2, 5.0, seed=9)
    _, robust_off, _ = _pool_run({"variant": "robust", **ALL_OFF}, spec)
    _, paper, _ = _pool_run({"variant": "paper"}, spec)
    np.testing.assert_array_equal(robust_off, paper)


def test_clamp_keeps_omega_in_bounds():
    spec = GaitSpec((Segment(6.0, 1.0), Segment(10.0, 0.0)), seed=1)  # stops: ω drifts
    lo, hi = _robust().oscillator.omega_min, _robust().oscillator.omega_max
    _, off, _ = _pool_run({**ALL_OFF}, spec)
    _, on, _ = _pool_run({**ALL_OFF, "clamp_omega": True}, spec)
    assert np.min(off[:, 5]) < lo  # without the clamp, ω leaves the bounds while standing
    assert np.all((on[:, 5] >= lo) & (on[:, 5] <= hi))
    assert np.max(np.abs(on[:, 7:])) <= _robust().oscillator.amplitude_max


def test_init_offset_starts_alpha0_at_the_first_sample():
    spec = GaitSpec((Segment(3.0, 1.0),), seed=2)
    tr, on, _ = _pool_run({**ALL_OFF, "init_offset": True}, spec)
    _, off, _ = _pool_run({**ALL_OFF}, spec)
    assert on[0, 0] == pytest.approx(tr.q["right"][0])  # qhat of the first sample
    assert off[0, 0] == 0.0


def test_standing_gate_freezes_learning_and_fades_assistance():
    spec = GaitSpec((Segment(8.0, 1.0), Segment(8.0, 0.0)), seed=3)
    tr, on, _ = _pool_run({**ALL_OFF, "gate_standing": True}, spec)
    standing = tr.t > tr.t[np.nonzero(tr.freq > 0)[0][-1]] + 1.5
    assert np.all(on[standing, 4] < 0.01)  # the gate that multiplies w_A
    omega = on[standing, 5]
    # ω frozen while standing: the gate fades exponentially (gate_tau), so what is left
    # of the learning 1.5 s after the stop moves ω by far less than a millirad/s
    assert np.ptp(omega) < 1e-3
    _, off, _ = _pool_run({**ALL_OFF}, spec)
    assert np.ptp(off[standing, 5]) > 50 * max(np.ptp(omega), 1e-4)  # drifts without it


def test_filtered_p_stops_w_flickering():
    params = _robust()
    a = params.assistance
    spec = walk(1.0, 20.0, seed=4)
    tr, raw, _ = _pool_run({"filter_p": False}, spec)
    _, filt, _ = _pool_run({}, spec)
    steady = tr.t > 8.0

    def crossings(rows):
        w = 0.5 * (1 - np.tanh((rows[steady, 3] - a.p_max) / a.epsilon)) * rows[steady, 4]
        return int(np.sum(np.diff((w > 0.5).astype(int)) != 0))

    assert crossings(filt) <= crossings(raw)
    assert crossings(filt) <= 2


def test_positive_amplitudes():
    spec = walk(1.3, 6.0, seed=5)
    _, on, _ = _pool_run({"positive_amplitude": True}, spec, leg="left")
    _, off, _ = _pool_run({"positive_amplitude": False}, spec, leg="left")
    assert np.all(on[:, 7:] >= 0.0)
    assert np.min(off[:, 7:]) < 0.0  # without it, amplitudes do go negative here


def test_lock_guard_undoes_a_subharmonic_lock():
    # far below the true frequency (0.3x: the known sub-harmonic lock) with a low ω bound
    true = 2 * math.pi * stride_frequency(0.7)
    osc = {"omega_init": 0.3 * true, "omega_min": 0.5}
    spec = walk(0.7, 25.0, seed=6)
    tr, on, pool = _pool_run({**osc, "lock_guard": True}, spec)
    _, off, _ = _pool_run({**osc, "lock_guard": False}, spec)
    late = tr.t > 15.0
    f_true = np.mean(2 * np.pi * tr.freq[late])
    ratio_on = np.mean(on[late, 5]) / f_true
    ratio_off = np.mean(off[late, 5]) / f_true
    print(
        f"lock guard on: {ratio_on:.3f} x true (relocks {pool.state.relocks}), off: {ratio_off:.3f}"
    )
    assert abs(ratio_on - 1.0) < 0.02
    assert pool.state.relocks >= 1
    assert abs(ratio_off - 1.0) > 0.2  # locked to a sub-harmonic without the guard


def test_restart_on_stop_returns_to_initial_conditions_with_the_locked_omega():
    spec = GaitSpec((Segment(0.5, 0.0), Segment(10.0, 1.0), Segment(4.0, 0.0)), seed=7)
    tr, rows, pool = _pool_run({}, spec)
    walking_omega = np.mean(rows[(tr.t > 6.0) & (tr.t < 10.0), 5])
    s = pool.state
    assert not s.walking
    # reset at the stop; while the gate fades (gate_tau) the amplitudes learn a little
    # from p = q - α_0 as α_0 settles to the standing posture: a few hundredths of a rad
    assert max(abs(a) for a in s.alpha[1:]) < 0.05
    assert s.omega == pytest.approx(walking_omega, rel=0.03)
    _, _, pool_off = _pool_run({"restart_on_stop": False}, spec)
    assert max(pool_off.state.alpha[1:]) > 0.05


def test_scaled_gains_are_the_rule_of_thumb_scaling():
    # with ω held constant (k_omega = 0), scaling by r = ω/ref equals gains multiplied by r
    spec = walk(1.0, 4.0, seed=8)
    w0 = 5.0
    ref = 4.0
    r = w0 / ref
    base = {**ALL_OFF, "omega_init": w0, "k_omega": 0.0}
    _, scaled, _ = _pool_run({**base, "scale_gains": True, "gain_omega_ref": ref}, spec)
    p = _robust().oscillator
    manual = {**base, "k_phi": p.k_phi * r, "k_alpha": p.k_alpha * r}
    _, by_hand, _ = _pool_run(manual, spec)
    np.testing.assert_allclose(scaled, by_hand, rtol=0, atol=1e-9)


def test_start_boost_is_annealed_from_each_start():
    # start_gain = 1 is the plain law, bit for bit
    spec = walk(1.4, 4.0, seed=1)
    _, off, _ = _pool_run({"start_boost": False}, spec)
    _, unit, _ = _pool_run({"start_boost": True, "start_gain": 1.0}, spec)
    np.testing.assert_array_equal(unit, off)
    # the decay runs in strides at the learnt ω: since_start counts them from the start
    tr, _, pool = _pool_run({}, spec)
    k_start = int(np.nonzero(tr.t >= 0.5)[0][0])
    elapsed = tr.phase["right"][-1] - tr.phase["right"][k_start]
    assert pool.state.since_start == pytest.approx(elapsed, rel=0.15)
    # and it is what makes the fast starts quick (1.8 m/s, the slowest leg and seed)
    params_off = apply_patch(_robust(), {"oscillator": {"start_boost": False}})
    tr, out_on = run(_robust(), walk(1.8, 8.0, 1), legs=("left",))
    _, out_off = run(params_off, walk(1.8, 8.0, 1), legs=("left",))
    on = onset_strides(tr, "left", out_on["left"]["w"], 0.5)
    off_ = onset_strides(tr, "left", out_off["left"]["w"], 0.5)
    print(f"1.8 m/s left seed 1: onset {on:.2f} strides with start_boost, {off_:.2f} without")
    assert on < off_ - 0.2


def test_release_per_stride_is_a_fixed_part_of_the_stride():
    # with ω held constant, a release of p_release_strides x 2π/ω equals p_filter_tau
    spec = walk(1.0, 4.0, seed=8)
    w0 = 5.0
    base = {"omega_init": w0, "k_omega": 0.0, "p_release_strides": 0.2}
    _, per_stride, _ = _pool_run({**base, "release_per_stride": True}, spec)
    fixed = {**base, "release_per_stride": False, "p_filter_tau": 0.2 * 2 * math.pi / w0}
    _, by_hand, _ = _pool_run(fixed, spec)
    np.testing.assert_allclose(per_stride, by_hand, rtol=0, atol=1e-9)


def test_relative_w_scales_the_filtered_error_by_the_learnt_amplitude():
    p = _robust().oscillator
    params = apply_patch(_robust(), {"oscillator": {"relative_w": True}})
    pool = OscillatorPool(params.oscillator, 1.0 / RATE)
    tr = synthesize(walk(1.6, 4.0, seed=3), RATE)
    for x in tr.q["right"]:
        e = pool.step(float(x), 0.1)
        s = pool.state
        want = s.p_filt * p.w_amplitude_ref / max(s.alpha[1], 0.05)
        assert e.p_weight == pytest.approx(want, rel=1e-12)
    assert pool.state.alpha[1] > 0.3  # learnt: at 1.6 m/s p_max applies more loosely
    off = apply_patch(_robust(), {"oscillator": {"relative_w": False}})
    pool = OscillatorPool(off.oscillator, 1.0 / RATE)
    for x in tr.q["right"][:2000]:
        assert pool.step(float(x), 0.1).p_weight == pool.state.p_filt  # |p|_f itself
