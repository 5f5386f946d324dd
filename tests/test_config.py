import math
from pathlib import Path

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


def test_set_addresses_joints_by_name_or_position():
    p = load_params(None, ["hardware.joints.hip_right.rated_torque=0.5",
                           "hardware.joints.1.output_offset=0.25"])  # fmt: skip
    right, left = p.hardware.joints
    assert (right.name, right.rated_torque, left.rated_torque) == ("hip_right", 0.5, None)
    assert left.output_offset == 0.25 and left.node_id == 2  # the rest of the joint stays
    # the API's nested patches take the same form
    q = apply_patch(p, {"hardware": {"joints": {"hip_left": {"gear_ratio": 149.3}}}})
    assert q.hardware.joints[1].gear_ratio == 149.3 and q.hardware.joints[0].rated_torque == 0.5


def test_set_on_an_unknown_joint_names_the_joints():
    with pytest.raises(ConfigError, match=r"joints: no entry named 'knee' \(there are: hip_right"):
        load_params(None, ["hardware.joints.knee.rated_torque=0.5"])
    with pytest.raises(ConfigError, match=r"hardware.joints.0.nope: Extra inputs"):
        load_params(None, ["hardware.joints.hip_right.nope=1"])


# ---- the profiles and sample presets configs/ ships -----------------------------------

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


@pytest.mark.parametrize("profile", sorted((CONFIGS / "hardware").glob("*.toml")), ids=str)
def test_every_hardware_profile_loads(profile) -> None:
    params = load_params(profile)
    hips = {j.side for j in params.hardware.joints if j.role == "hip" and j.present}
    assert hips == {"right", "left"}
    assert len({j.node_id for j in params.hardware.joints}) == len(params.hardware.joints)


def test_the_four_joint_profile_runs_on_the_simulator(tmp_path) -> None:
    import json

    from app.cli import main

    met = tmp_path / "m.json"
    profile = CONFIGS / "hardware" / "hips_and_knees.toml"
    rc = main(["run", "--config", str(profile), "--duration", "0.3", "--metrics", str(met)])
    assert rc == 0
    assert json.loads(met.read_text())["loop"]["cycles"] == 300


@pytest.mark.parametrize("preset", sorted((CONFIGS / "presets").glob("*.toml")), ids=str)
def test_every_sample_preset_imports(preset, tmp_path) -> None:
    from app.storage import Store

    store = Store(tmp_path / "data")
    try:
        subject = store.create_subject("Sample")
        stored = store.import_preset_toml(subject.id, preset.read_text(encoding="utf-8"))
        assert stored.name and stored.notes
        apply_patch(Params(), stored.params, running=True)  # it applies while running
    finally:
        store.close()
