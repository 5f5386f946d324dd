import math

import pytest

from controller.config import ConfigError, Params, apply_patch, load_params, parse_override


def test_default_toml_matches_model_defaults():
    assert load_params() == Params()


def test_patch_validates_and_leaves_original_untouched():
    p = Params()
    default = p.assistance.k_a
    q = apply_patch(p, {"assistance": {"k_a": 0.9}})
    assert q.assistance.k_a == 0.9
    assert p.assistance.k_a == default
    for bad in (
        {"assistance": {"k_a": math.nan}},
        {"assistance": {"k_a": math.inf}},
        {"assistance": {"k_a": -1.0}},
        {"assistance": {"nope": 1}},
        {"assistance": {"k_a": "fast"}},
        {"oscillator": {"omega_min": 5.0, "omega_max": 4.0}},
    ):
        with pytest.raises(ConfigError):
            apply_patch(p, bad)
    assert p == Params()


def test_running_patch_refuses_hardware_and_restart_keys():
    with pytest.raises(ConfigError, match="hardware"):
        apply_patch(Params(), {"hardware": {"kind": "can"}}, running=True)
    with pytest.raises(ConfigError, match=r"oscillator\.n"):
        apply_patch(Params(), {"oscillator": {"n": 6}}, running=True)


def test_override_parsing():
    assert parse_override("assistance.k_a=0.5") == {"assistance": {"k_a": 0.5}}
    assert parse_override("oscillator.variant=paper") == {"oscillator": {"variant": "paper"}}
    assert parse_override("hardware.can.channel=can0") == {"hardware": {"can": {"channel": "can0"}}}
    with pytest.raises(ConfigError):
        parse_override("k_a")
    p = load_params(None, ["transparency.enabled=false"])
    assert p.transparency.enabled is False
