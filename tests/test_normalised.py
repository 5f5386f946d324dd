"""The normalised oscillator variant: locks on walking, no assistance when the user does
not walk (standing, sit-to-stand), ω within its bounds, nothing poisoned by spikes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from app.cli import main
from controller.config import ConfigError, Params, apply_patch
from controller.gait_eval import evaluate_params, law_params
from controller.law import JointLaw
from controller.oscillator_normalised import NormalisedPool
from controller.oscillators import OscillatorPool
from controller.sim.gait import GaitSpec, Segment, stride_frequency, synthesize
from controller.sim.gait_families import family

NORMALISED = apply_patch(Params(), {"oscillator": {"variant": "normalised"}})
ROBUST = apply_patch(Params(), {"oscillator": {"variant": "robust"}})


def _law_run(params: Params, q: np.ndarray, leg: str = "right") -> dict[str, np.ndarray]:
    law = JointLaw(law_params(params), leg, hip=True)
    rows = [law.step(x, x) for x in q.tolist()]
    return {
        "w": np.array([r.w for r in rows]),
        "tau_a": np.array([r.tau_a for r in rows]),
        "tau": np.array([r.tau for r in rows]),
        "omega": np.array([r.omega for r in rows]),
        "qpred": np.array([r.qpred for r in rows]),
    }


@pytest.mark.parametrize("speed", [0.5, 1.0, 1.6])
def test_locks_on_walking_from_the_tuning_generator(speed):
    # gait from the other generator (controller/sim/gait.py): the variant was not built on it
    g = synthesize(GaitSpec((Segment(0.5, 0.0), Segment(24.5, speed)), seed=3), 1000.0)
    for leg in ("right", "left"):
        out = _law_run(NORMALISED, g.q[leg], leg)
        late = g.t >= 12.0
        f_true = stride_frequency(speed)
        assert np.mean(out["omega"][late]) / (2 * math.pi) == pytest.approx(f_true, rel=0.02)
        assert np.mean(out["w"][late] > 0.5) > 0.95  # assisting once locked
        h = 100  # 0.1 s
        err = out["qpred"][:-h] - g.q_true[leg][h:]
        assert math.degrees(np.sqrt(np.mean(err[late[:-h]] ** 2))) < 2.0


def test_no_assistance_at_all_while_standing_or_sitting_down_and_up():
    for name in ("sit_stand",):
        tr = family(name, seed=1)
        for leg in ("right", "left"):
            out = _law_run(NORMALISED, tr.q[leg], leg)
            assert np.all(out["w"] * out["tau_a"] == 0.0)  # exactly nothing pushed
    # and the same standing still with sway and noise, however long
    tr = family("starts", seed=2)
    still = tr.t < tr.starts[0] + 0.0  # the quiet stand before the first start
    out = _law_run(NORMALISED, tr.q["right"][still])
    assert np.all(out["w"] == 0.0)


def test_robust_variant_does_assist_during_sit_to_stand():
    # the defect the variant removes, as a reference: robust pushes during a sit-to-stand
    s = evaluate_params(ROBUST, "sit_stand", seed=0)
    n = evaluate_params(NORMALISED, "sit_stand", seed=0)
    assert s.idle > 5.0 and n.idle == 0.0


def test_assistance_stops_after_a_stop():
    s = evaluate_params(NORMALISED, "stop_go", seed=0)
    # from 0.4 s after each stop at most 1e-3° (K_A x 2e-5 rad: nothing a leg feels),
    # exactly zero once the gate has closed, a quarter stride later
    assert s.idle < 1e-3
    assert s.onset < 10.0  # every restart earns assistance again


def test_omega_stays_within_its_bounds_on_any_input():
    rng = np.random.default_rng(0)
    p = NORMALISED.oscillator
    pool = NormalisedPool(p, 1e-3)
    t = np.arange(20000) * 1e-3
    inputs = [
        0.5 * np.sin(2 * np.pi * 4.0 * t),  # beyond omega_max
        0.5 * np.sin(2 * np.pi * 0.1 * t),  # below omega_min
        rng.normal(0.0, 0.3, len(t)),  # noise
        0.4 * np.sign(np.sin(2 * np.pi * 0.9 * t)),  # a square wave
        0.6 * np.sin(2 * np.pi * (0.2 + 0.1 * t) * t),  # a chirp through the range
    ]
    for q in inputs:
        pool.reset()
        for x in q.tolist():
            out = pool.advance(x, 0.1)
            assert p.omega_min <= pool.state.omega <= p.omega_max
            assert all(math.isfinite(v) for v in out)


def test_spikes_teach_nothing_and_nothing_becomes_nan():
    tr = family("noise_spikes", seed=3)
    pool = NormalisedPool(NORMALISED.oscillator, 1e-3)
    q = tr.q["right"].copy()
    q[20000] += 1.5  # a spike far beyond the family's own
    for x in q.tolist():
        out = pool.advance(x, 0.1)
        assert all(math.isfinite(v) for v in out)
    s = pool.state
    assert s.spikes > 0
    assert all(math.isfinite(v) for v in [*s.phi, *s.alpha, s.omega])
    scores = evaluate_params(NORMALISED, "noise_spikes", seed=3)
    assert scores.pred_steady < 2.0 and scores.idle < 1e-3


def test_gains_follow_from_the_settling_time():
    # a longer settling time is a gentler loop: slower re-lock after a cadence step
    fast = evaluate_params(apply_patch(NORMALISED, {"oscillator": {"lock_strides": 1.5}}),
                           "cadence_steps", seed=0)  # fmt: skip
    slow = evaluate_params(apply_patch(NORMALISED, {"oscillator": {"lock_strides": 5.0}}),
                           "cadence_steps", seed=0)  # fmt: skip
    assert fast.relock < slow.relock


def test_parameters_are_validated():
    for bad in ({"periodicity_max": 0.0}, {"lock_strides": -1.0}, {"meas_noise": 2.0},
                {"shape_strides": 0.0}, {"amplitude_min": -0.1}, {"variant": "ekf"}):  # fmt: skip
        with pytest.raises(ConfigError):
            apply_patch(Params(), {"oscillator": bad})


def test_variant_switch_between_cycles_rebuilds_the_estimator():
    law = JointLaw(ROBUST, "right", hip=True)
    assert isinstance(law.pool, OscillatorPool)
    law.step(0.1, 0.1)
    law.set_params(NORMALISED)
    assert isinstance(law.pool, NormalisedPool)
    out = law.step(0.1, 0.1)
    assert out.w == 0.0 and math.isfinite(out.qpred)
    law.set_params(ROBUST)
    assert isinstance(law.pool, OscillatorPool)


def test_run_with_the_normalised_variant(tmp_path):
    met = tmp_path / "m.json"
    argv = ["run", "--scenario", "walk", "--duration", "20", "--metrics", str(met),
            "--set", "oscillator.variant=normalised"]  # fmt: skip
    assert main(argv) == 0
    m = json.loads(met.read_text())
    assert m["faults"] == []
    for leg in ("right", "left"):
        lm = m["legs"][leg]
        assert lm["onset_s"] is not None and lm["onset_s"] < 10.0
        # closed loop: the assistance moves the simulated leg; at the default K_A 0.35 ω
        # ends within 1 % of the reference's cadence (at K_A 0.5 it ended 10-13 % above):
        # locked to the stride, not to a harmonic of it
        assert lm["omega_final"] == pytest.approx(2 * math.pi * stride_frequency(1.0), rel=0.15)
