"""|tau| <= torque_limit for any input sequence and any valid parameters, both variants."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.config import ConfigError, Params, apply_patch
from controller.law import ControlLaw, JointLaw

angles = st.one_of(
    st.floats(min_value=-1.5, max_value=1.5),  # plausible hip angles
    st.floats(allow_nan=True, allow_infinity=True),  # anything at all, NaN/inf included
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-300, 0.0]),
)

params_patch = st.fixed_dictionaries(
    {
        "control": st.fixed_dictionaries(
            {"torque_limit": st.floats(min_value=1e-3, max_value=1.0),
             "rate_hz": st.sampled_from([100.0, 500.0, 1000.0, 2000.0])}
        ),
        "transparency": st.fixed_dictionaries(
            {"enabled": st.booleans(), "k_t": st.floats(min_value=0.0, max_value=200.0)}
        ),
        "assistance": st.fixed_dictionaries(
            {"k_a": st.floats(min_value=0.0, max_value=10.0),
             "horizon": st.floats(min_value=0.0, max_value=0.5),
             "p_max": st.floats(min_value=1e-3, max_value=0.5),
             "epsilon": st.floats(min_value=1e-3, max_value=0.2),
             "right": st.booleans()}
        ),
        "oscillator": st.fixed_dictionaries(
            {"variant": st.sampled_from(["paper", "robust"]),
             "n": st.integers(min_value=1, max_value=8),
             "k_phi": st.floats(min_value=0.0, max_value=1000.0),
             "k_omega": st.floats(min_value=0.0, max_value=1000.0),
             "k_alpha": st.floats(min_value=0.0, max_value=200.0),
             "omega_init": st.floats(min_value=0.1, max_value=30.0),
             "boost_gain": st.floats(min_value=1.0, max_value=20.0),
             "lock_guard": st.booleans(),
             "scale_gains": st.booleans()}
        ),
    }
)  # fmt: skip


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(patch=params_patch, samples=st.lists(st.tuples(angles, angles), min_size=1, max_size=60))
def test_torque_is_bounded_for_any_input(patch, samples):
    try:
        params = apply_patch(Params(), patch)
    except ConfigError:
        return  # e.g. omega bounds out of order: the config refuses it, nothing runs
    limit = params.control.torque_limit
    law = JointLaw(params, "right")
    for q, q_m in samples:
        out = law.step(q, q_m)
        assert math.isfinite(out.tau)
        assert abs(out.tau) <= limit
    # after any abuse, plausible feedback still gives a bounded command
    for k in range(50):
        q = 0.3 * math.sin(0.01 * k)
        out = law.step(q, q + 0.005)
        assert math.isfinite(out.tau) and abs(out.tau) <= limit


@settings(max_examples=40, deadline=None)
@given(samples=st.lists(st.tuples(angles, angles, angles, angles), min_size=1, max_size=40))
def test_every_joint_of_the_control_law_is_bounded(samples):
    law = ControlLaw(Params())
    limit = Params().control.torque_limit
    for qr, qmr, ql, qml in samples:
        out = law.step({"hip_right": qr, "hip_left": ql}, {"hip_right": qmr, "hip_left": qml})
        for o in out.values():
            assert abs(o.tau) <= limit
