"""The `paper` variant against the paper's equations, and the batch form against the scalar one.

`_spec_reference` is written from the paper's equations alone (plain loops, its own state
layout), not from controller/oscillators.py: if the module drifts from the equations,
these tests say so sample for sample.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from controller.config import Params, apply_patch
from controller.law import JointLaw
from controller.oscillator_batch import BatchParams, BatchPool
from controller.oscillators import OscillatorPool
from controller.sim.gait import GaitSpec, Segment, synthesize

RATE = 1000.0


def _spec_reference(q, n, k_phi, k_omega, k_alpha, omega0, dt, horizon, k_t, k_a, p_max, eps,
                    limit, q_m):  # fmt: skip
    """The paper's law, `paper` variant, one list per recorded signal."""
    ph = [0.0 for _ in range(n)]  # phi_1..phi_N
    om = omega0
    a0 = 0.0
    amp = [0.0 for _ in range(n)]  # alpha_1..alpha_N
    rows = []
    for qk, qmk in zip(q, q_m, strict=True):
        est = a0
        pred = a0
        for i in range(1, n + 1):
            est += amp[i - 1] * math.sin(ph[i - 1])
            pred += amp[i - 1] * math.sin(ph[i - 1] + i * om * horizon)
        p = qk - est
        w = 0.5 * (1.0 - math.tanh((abs(p) - p_max) / eps))
        tau_t = k_t * (qk - qmk)
        tau_a = k_a * (pred - est)
        tau = max(-limit, min(limit, tau_t + w * tau_a))
        rows.append((est, pred, p, w, om, a0, *amp, tau_t, tau_a, tau))
        # derivatives, all at the old state
        d_ph = [i * om + k_phi * p * math.cos(ph[i - 1]) for i in range(1, n + 1)]
        d_om = k_omega * p * math.cos(ph[0])
        d_a0 = k_alpha * p
        d_amp = [k_alpha * p * math.sin(ph[i - 1]) for i in range(1, n + 1)]
        ph = [ph[i] + dt * d_ph[i] for i in range(n)]
        om = om + dt * d_om
        a0 = a0 + dt * d_a0
        amp = [amp[i] + dt * d_amp[i] for i in range(n)]
    return np.array(rows)


def _gait(seconds: float, speed: float = 1.1, seed: int = 3):
    spec = GaitSpec((Segment(0.3, 0.0), Segment(seconds - 0.3, speed)), seed=seed)
    return synthesize(spec, RATE)


@pytest.mark.parametrize("n", [1, 4])
def test_paper_variant_matches_the_spec_equations(n):
    patch = {
        "oscillator": {"variant": "paper", "n": n, "k_phi": 25.0, "k_omega": 18.0,
                       "k_alpha": 2.5, "omega_init": 5.0},
        # the paper's command: w_A tau_A as it comes (no smoothing)
        "assistance": {"k_a": 0.8, "horizon": 0.1, "p_max": 0.06, "epsilon": 0.02,
                       "smoothing_tau": 0.0},
        # tau_T = K_T (q - q_M): the paper's transparency term
        "transparency": {"variant": "paper"},
    }  # fmt: skip
    params = apply_patch(Params(), patch)
    tr = _gait(4.0)
    q = tr.q["right"]
    rng = np.random.default_rng(7)
    q_m = q + rng.uniform(-0.008, 0.008, len(q))  # motor angle within the backlash
    law = JointLaw(params, "right")
    got = []
    for qk, qmk in zip(q, q_m, strict=True):
        o = law.step(float(qk), float(qmk))
        got.append((o.qhat, o.qpred, o.p, o.w, o.omega, *o.alpha, o.tau_t, o.tau_a, o.tau))
    got = np.array(got)
    o = params.oscillator
    a = params.assistance
    ref = _spec_reference(q, n, o.k_phi, o.k_omega, o.k_alpha, o.omega_init, 1.0 / RATE,
                          a.horizon, params.transparency.k_t, a.k_a, a.p_max, a.epsilon,
                          params.control.torque_limit, q_m)  # fmt: skip
    assert got.shape == ref.shape == (len(q), 5 + (n + 1) + 3)
    np.testing.assert_allclose(got, ref, rtol=0.0, atol=1e-9)
    # the run must have learnt something, or the comparison proves little
    assert np.max(np.abs(ref[:, 6])) > 0.05
    assert np.mean(ref[-1000:, 3]) > 0.0


def _rows(variant: str) -> list:
    """A mixed batch: different gains, N and bounds per row."""
    base = Params().oscillator.model_copy(update={"variant": "robust"})
    rows = []
    for k, (n, k_phi, k_omega, k_alpha, w0) in enumerate(
        [(4, 30.0, 30.0, 1.5, 5.3), (1, 12.0, 8.0, 3.0, 4.0), (3, 60.0, 50.0, 4.0, 9.0),
         (4, 20.0, 15.0, 1.0, 2.6), (6, 45.0, 35.0, 2.0, 6.5), (2, 25.0, 20.0, 2.0, 3.0)]
    ):  # fmt: skip
        rows.append(
            base.model_copy(
                update={"variant": variant, "n": n, "k_phi": k_phi, "k_omega": k_omega,
                        "k_alpha": k_alpha, "omega_init": w0, "p_filter_tau": 0.1 + 0.1 * k}
            )
        )  # fmt: skip
    return rows


@pytest.mark.parametrize("variant", ["paper", "robust"])
def test_batch_form_agrees_with_scalar_form(variant):
    rows = _rows(variant)
    tr = synthesize(
        GaitSpec((Segment(0.5, 0.0), Segment(3.0, 1.3), Segment(2.0, 0.0), Segment(2.0, 0.6)),
                 seed=5),
        RATE,
    )  # fmt: skip
    legs = ["right", "left"] * 3
    q = np.stack([tr.q[leg] for leg in legs])  # (rows, T)
    horizon = np.linspace(0.05, 0.15, len(rows))
    dt = 1.0 / RATE
    batch = BatchPool(BatchParams.from_params(rows), dt)
    pools = [OscillatorPool(r, dt) for r in rows]
    worst = 0.0
    for k in range(q.shape[1]):
        bq = batch.step(q[:, k], horizon)
        for b, pool in enumerate(pools):
            e = pool.step(float(q[b, k]), float(horizon[b]))
            s = pool.state
            n = len(s.phi)
            got = np.array([bq[0][b], bq[1][b], bq[2][b], bq[3][b], bq[4][b], batch.omega[b],
                            *batch.alpha[b, : n + 1], *np.cos(batch.phi[b, :n])])  # fmt: skip
            want = np.array([*e, s.omega, *s.alpha, *np.cos(s.phi)])
            worst = max(worst, float(np.max(np.abs(got - want))))
    assert worst <= 1e-9
    assert np.all(np.isfinite(batch.omega))


def test_batch_rejects_mixed_variants():
    with pytest.raises(ValueError, match="variant switch"):
        BatchParams.from_params(_rows("paper")[:1] + _rows("robust")[:1])


def test_new_params_rebuild_the_pools_precomputed_constants():
    """step() reads dt / tau products and slopes computed when `pp` or `dt` is set: after
    set_params (or an assignment to `pp` or `dt`) the pool steps exactly like a pool
    built with the new values from the same state."""
    base = Params().oscillator.model_copy(update={"variant": "robust"})
    new = base.model_copy(update={"gate_tau": 0.05, "p_attack_tau": 0.03, "p_filter_tau": 0.4,
                                  "p_release_strides": 0.3, "standing_speed": 0.25,
                                  "boost_gain": 2.0, "start_gain": 3.0, "k_alpha": 2.5,
                                  "release_per_stride": False})  # fmt: skip
    q = _gait(6.0, speed=1.0).q["right"]
    changed = OscillatorPool(base, 1.0 / RATE)
    for x in q[:3000]:
        changed.step(float(x), 0.1)
    fresh = OscillatorPool(new, 1.0 / RATE)
    fresh.state = copy.deepcopy(changed.state)
    changed.set_params(new)
    assert changed.pp == fresh.pp
    for x in q[3000:]:
        assert changed.step(float(x), 0.1) == fresh.step(float(x), 0.1)
    assert changed.state == fresh.state
    # dt and pp assigned directly
    slow = OscillatorPool(new, 1.0 / 500.0)
    slow.state = copy.deepcopy(fresh.state)
    fresh.dt = 1.0 / 500.0
    for x in q[::2]:
        assert fresh.step(float(x), 0.1) == slow.step(float(x), 0.1)
    fresh.pp = changed.pp = OscillatorPool(base, 1.0 / RATE).pp
    changed.dt = 1.0 / 500.0
    changed.state = copy.deepcopy(fresh.state)
    for x in q[::2]:
        assert fresh.step(float(x), 0.1) == changed.step(float(x), 0.1)


def test_step_is_advance_as_an_estimate():
    rows = _rows("robust")[:2]
    q = _gait(2.0).q["right"]
    a, b = (OscillatorPool(rows[0], 1.0 / RATE) for _ in range(2))
    for x in q:
        e = a.step(float(x), 0.1)
        assert type(e).__name__ == "Estimate" and e.p_weight == e[3]
        assert tuple(e) == b.advance(float(x), 0.1)
