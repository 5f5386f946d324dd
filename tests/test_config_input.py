"""Bad configuration input is refused with one line naming the key, exit 2, nothing run:
booleans and strings where numbers belong, unreadable config files, simulator values
no person or actuator has (SPEC section 8, "Bad input")."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.cli import main
from app.storage import Store
from controller.config import ConfigError, Params, SimParams, apply_patch, load_params
from controller.sim.plant import JointPlant


def refused(capsys: pytest.CaptureFixture[str], *argv: str) -> str:
    """`exoassist run` with argv: exit 2 and the one line of stderr it printed."""
    assert main(["run", "--duration", "0.2", *argv]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    return err.strip()


# ---- a boolean or a string is not a number


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("control.torque_limit=true", "control.torque_limit: a number, not true"),
        ("oscillator.n=true", "oscillator.n: a number, not true"),
        ("safety.stale_cycles=false", "safety.stale_cycles: a number, not false"),
        ('control.rate_hz="1000"', 'control.rate_hz: a number, not "1000"'),
        ("control.cpu=true", 'control.cpu: a number, "auto" or "off", not true'),
        ("hardware.joints.hip_right.motor_sign=true", "motor_sign: a number, not true"),
        ("sim.seed=true", "sim.seed: a number, not true"),
    ],
)
def test_set_refuses_a_boolean_or_string_for_a_number(capsys, setting, message) -> None:
    assert message in refused(capsys, "--set", setting)


def test_config_file_refuses_a_boolean_for_a_number(tmp_path, capsys) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\ntorque_limit = true\n")
    assert refused(capsys, "--config", str(cfg)).endswith(
        "c.toml: control.torque_limit: a number, not true"
    )


def test_a_long_string_is_not_repeated_back() -> None:
    with pytest.raises(ConfigError) as err:
        apply_patch(Params(), {"assistance": {"k_a": "9" * 10_000}})
    assert len(str(err.value)) < 80


def test_numbers_booleans_and_words_still_pass() -> None:
    p = load_params(None, ["control.rate_hz=500", "oscillator.n=3", "assistance.right=false"])
    assert (p.control.rate_hz, p.oscillator.n, p.assistance.right) == (500.0, 3, False)
    q = apply_patch(p, {"control": {"cpu": "auto", "torque_limit": 1}, "sim": {"seed": 7}})
    assert (q.control.cpu, q.control.torque_limit, q.sim.seed) == ("auto", 1.0, 7)
    assert apply_patch(p, {"control": {"cpu": 1}}).control.cpu == 1
    # a dump (the sidecar's, a preset's) validates back to itself
    assert Params.model_validate(q.model_dump()) == q


@pytest.fixture
def client(sim_loop, tmp_path: Path):
    store = Store(tmp_path / "data")
    with TestClient(create_app(sim_loop, store), base_url="http://127.0.0.1") as c:
        c.app.state.clinic.start()
        yield c
        c.app.state.clinic.close()
    store.close()


def test_api_refuses_a_boolean_for_a_number(client: TestClient, sim_loop) -> None:
    before = client.get("/api/params").json()
    # the API's strict body models (app/models.py) answer before apply_patch does
    r = client.patch("/api/params", json={"assistance": {"k_a": True}})
    assert r.status_code == 422
    assert r.json()["detail"].startswith("assistance.k_a: ") and "number" in r.text
    subject = client.post("/api/subjects", json={"name": "S"}).json()
    r = client.post(
        f"/api/subjects/{subject['id']}/presets",
        json={"name": "p", "params": {"control": {"torque_limit": True}}},
    )
    assert r.status_code == 422 and "control.torque_limit" in r.text and "number" in r.text
    assert client.get("/api/params").json() == before
    # JSON numbers, integers included, and booleans for switches pass
    r = client.patch("/api/params", json={"assistance": {"k_a": 1, "right": False}})
    assert r.status_code == 200, r.text
    assert sim_loop.params().assistance.k_a == 1.0
    assert sim_loop.params().assistance.right is False


# ---- a config file that cannot be read


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("[control]\n# caf\xe9\ntorque_limit = 0.2\n".encode("latin-1"), "not UTF-8 text"),
        ("[control]\ntorque_limit = 0.2\n".encode("utf-16"), "not UTF-8 text"),
    ],
)
def test_config_file_not_utf8(tmp_path, capsys, content, message) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(content)
    assert message in refused(capsys, "--config", str(cfg))


def test_config_file_with_a_bom_is_read(tmp_path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(b"\xef\xbb\xbf[control]\ntorque_limit = 0.2\n")
    assert load_params(cfg).control.torque_limit == 0.2


def test_config_directory_empty_or_unreadable(tmp_path, capsys, monkeypatch) -> None:
    assert "a directory, not a config file" in refused(capsys, "--config", str(tmp_path))
    assert "empty path" in refused(capsys, "--config", "")
    cfg = tmp_path / "c.toml"
    cfg.write_text("[control]\n")

    def denied(self: Path) -> bytes:
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_bytes", denied)  # root reads any file: no chmod
    assert "c.toml: cannot read: Permission denied" in refused(capsys, "--config", str(cfg))


# ---- the simulator's values are a person's and this actuator's


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("sim.link_mass=1e308", "sim.link_mass: Input should be less than or equal to 15"),
        ("sim.link_inertia=1e-300", "sim.link_inertia: Input should be greater than or equal"),
        ("sim.motor_inertia=1e-300", "sim.motor_inertia: Input should be greater than or equal"),
        ("sim.leg_inertia=1e-300", "sim.leg_inertia: Input should be greater than or equal"),
        ("sim.gear_efficiency=1e-300", "sim.gear_efficiency: Input should be greater than 0.2"),
        ("sim.seed=-1", "sim.seed: Input should be greater than or equal to 0"),
        # each within its bounds, together too stiff for the link's explicit step
        ("sim.link_inertia=0.005", "sim: link_inertia 0.005 is 2.7 times too small"),
    ],
)
def test_set_refuses_sim_values_beyond_a_body_or_the_actuator(capsys, setting, message) -> None:
    assert message in refused(capsys, "--set", setting)


def test_sim_values_within_their_bounds_never_diverge() -> None:
    # every corner of the box the bounds allow (and _stable_step accepts): the plant,
    # driven hard back and forth, stays finite
    corners = {
        "link_inertia": (1e-3, 1e3),
        "motor_inertia": (1e-6, 1e-3),
        "gear_stiffness": (500.0, 5e4),
        "gear_damping": (0.0, 80.0),
        "human_stiffness": (0.0, 2000.0),
        "link_mass": (1e-3, 15.0),
    }
    accepted = 0
    for values in itertools.product(*corners.values()):
        try:
            sim = SimParams(**dict(zip(corners, values, strict=True)))
        except ValueError:
            continue
        accepted += 1
        plant = JointPlant(sim, q0=0.3)
        for i in range(2000):
            plant.step(0.5 if (i // 200) % 2 else -0.5, 0.001)
        assert math.isfinite(plant.output_velocity + plant.motor_velocity), sim
    assert accepted > 10
