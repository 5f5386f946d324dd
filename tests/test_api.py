"""The HTTP API (docs/dashboard.md: HTTP API) around a real ControlLoop on the simulator."""

from __future__ import annotations

import asyncio
import csv
import importlib.util
import io
import itertools
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from app.storage import Store
from controller.config import LEGS, Params
from tests.conftest import wait_for

BASE = "http://127.0.0.1"  # a Host the app answers to (TestClient's default is "testserver")
WS = "ws://127.0.0.1"  # websocket_connect ignores base_url


@pytest.fixture
def store(tmp_path: Path):
    s = Store(tmp_path / "data")
    yield s
    s.close()


@pytest.fixture
def client(sim_loop, store):
    app = create_app(sim_loop, store)
    with TestClient(app, base_url=BASE) as c:
        c.app.state.clinic.start()
        yield c
        c.app.state.clinic.close()


def spec_columns(n: int) -> list[str]:
    """The recording's columns, written out independently of the recorder."""
    per_leg = ["q", "q_motor", "qhat", "qpred", "p", "w", "omega"]
    per_leg += [f"alpha{i}" for i in range(n + 1)]
    per_leg += ["tau_t", "tau_a", "tau", "tau_actual", "assist"]
    return ["t"] + [f"{s}_{leg}" for leg in ("right", "left") for s in per_leg]


def test_health_state_and_docs(client: TestClient) -> None:
    h = client.get("/api/health").json()
    assert h["status"] == "ok" and h["hardware"] == "sim" and h["rate_hz"] == 500.0
    state = client.get("/api/state").json()
    assert state["mode"] == "running"
    assert set(state["legs"]) == set(LEGS)
    leg = state["legs"]["right"]
    for key in ("q", "q_motor", "qhat", "qpred", "p", "w", "omega", "alpha0", "tau_t",
                "tau_a", "tau"):  # fmt: skip
        assert isinstance(leg[key], float), key
    assert isinstance(leg["assist"], bool)
    assert {"rate_hz", "cycles", "late_cycles", "period_error_us"} <= set(state["loop"])
    docs = client.get("/docs")
    assert docs.status_code == 200
    # the API docs work offline: every script and style comes from this server
    assets = re.findall(r'(?:src|href)="([^"]+\.(?:js|css))"', docs.text)
    assert len(assets) == 2 and all(a.startswith("/") for a in assets), assets
    for url in assets:
        r = client.get(url)
        assert r.status_code == 200 and len(r.content) > 10_000, url
    assert "cdn" not in client.get("/redoc").text.lower()
    paths = client.get("/openapi.json").json()["paths"]
    for route in ("/api/params", "/api/legs/{leg}/assist", "/api/presets/{preset_id}/apply",
                  "/api/recordings/{rec_id}/data.csv"):  # fmt: skip
        assert route in paths


def test_params_round_trip(client: TestClient, sim_loop) -> None:
    before = client.get("/api/params").json()
    assert before == sim_loop.params().model_dump(mode="json")
    r = client.patch("/api/params", json={"assistance": {"k_a": 1.3, "horizon": 0.12}})
    assert r.status_code == 200, r.text
    assert r.json()["assistance"]["k_a"] == 1.3 and r.json()["assistance"]["horizon"] == 0.12
    after = client.get("/api/params").json()
    expected = json.loads(json.dumps(before))
    expected["assistance"].update(k_a=1.3, horizon=0.12)
    assert after == expected  # nothing else moved
    assert sim_loop.params().assistance.k_a == 1.3
    changes = client.get("/api/changes").json()
    mine = {c["key"]: c for c in changes if c["source"] == "api"}
    assert (
        mine["assistance.k_a"]["old"] == Params().assistance.k_a
        and mine["assistance.k_a"]["new"] == 1.3
    )


def test_a_change_is_in_effect_within_one_cycle(client: TestClient, sim_loop) -> None:
    wait_for(lambda: sim_loop.snapshot()["t"] > 1.0)
    for k_a in (2.0, 4.5):
        client.patch("/api/params", json={"assistance": {"k_a": k_a}})
        _, seq = sim_loop.telemetry(1 << 62)  # the newest row when the PATCH returned
        frames = wait_for(lambda s=seq: sim_loop.telemetry(s - 1)[0][1:] or None)
        nxt = frames[0]  # the very next control cycle
        assert nxt["seq"] == seq + 1
        for leg in LEGS:
            # tau_A = K_A * (qpred - qhat) with the new gain, already in this cycle
            expected = k_a * (nxt[f"qpred_{leg}"] - nxt[f"qhat_{leg}"])
            assert nxt[f"tau_a_{leg}"] == pytest.approx(expected, rel=1e-9, abs=1e-12)


BAD_PATCHES = [
    '{"assistance": {"k_a": NaN}}',
    '{"assistance": {"k_a": Infinity}}',
    '{"assistance": {"k_a": -Infinity}}',
    '{"assistance": {"k_a": -0.1}}',
    '{"assistance": {"k_a": 1e9}}',
    '{"assistance": {"k_a": "0.9"}}',
    '{"assistance": {"k_a": null}}',
    '{"assistance": {"right": 1}}',
    '{"assistance": {"turbo": 1.0}}',
    '{"warp": {"k_a": 1.0}}',
    '{"hardware": {"kind": "can"}}',
    '{"oscillator": {"n": 6}}',
    '{"control": {"rate_hz": 1000.0}}',
    '{"oscillator": {"omega_min": 9.0, "omega_max": 3.0}}',
    '{"assistance": {"k_a": 1.5}, "transparency": {"k_t": -3}}',
    '{"assistance": 0.7}',
    "[1, 2]",
    "{not json",
]


def test_bad_params_get_422_and_change_nothing(client: TestClient, sim_loop) -> None:
    before = client.get("/api/params").json()
    n_changes = len(sim_loop.changes())
    for body in BAD_PATCHES:
        r = client.patch("/api/params", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422, (body, r.status_code, r.text)
        assert r.json()["detail"], body
    assert client.get("/api/params").json() == before
    assert len(sim_loop.changes()) == n_changes  # the one-key-good, one-key-bad patch too


def test_what_get_params_returns_can_be_sent_back_but_fixed_sections_are_named(
    client: TestClient, sim_loop
) -> None:
    # GET returns hardware and sim too; a client sending (part of) it back was told
    # "Extra inputs are not permitted", as if the section did not exist
    got = client.get("/api/params").json()
    assert {"hardware", "sim"} <= set(got)
    n_changes = len(sim_loop.changes())
    for section in ("hardware", "sim"):
        r = client.patch("/api/params", json={section: got[section]})
        assert r.status_code == 422
        assert f"{section}: cannot change while the controller runs" in r.json()["detail"]
    tunable = {k: v for k, v in got.items() if k not in ("hardware", "sim")}
    assert client.patch("/api/params", json=tunable).status_code == 200
    assert client.get("/api/params").json() == got
    assert len(sim_loop.changes()) == n_changes  # the same values: nothing changed


def test_assistance_is_not_switched_on_during_an_estop(client: TestClient, sim_loop) -> None:
    # accepted, then switched off again by the loop in the same cycle, without a word
    assert client.post("/api/estop").status_code == 200
    n_changes = len(sim_loop.changes())
    r = client.put("/api/legs/right/assist", json={"enabled": True})
    assert r.status_code == 409
    assert r.json()["detail"] == (
        "assistance cannot be switched on during an e-stop: press Enable first"
    )
    assert not sim_loop.params().assistance.right
    assert len(sim_loop.changes()) == n_changes
    # every path: PATCH /api/params answered 200 with the leg on, and the loop switched
    # it off a cycle later (source "safety"); refused whole, with the gain beside it
    r = client.patch("/api/params", json={"assistance": {"right": True, "k_a": 0.5}})
    assert r.status_code == 409, r.text
    assert "cannot be switched on during an e-stop" in r.json()["detail"]
    assert not sim_loop.params().assistance.right and sim_loop.params().assistance.k_a != 0.5
    assert len(sim_loop.changes()) == n_changes
    assert client.patch("/api/params", json={"assistance": {"k_a": 0.5}}).status_code == 200
    assert client.put("/api/legs/right/assist", json={"enabled": False}).status_code == 200
    assert client.post("/api/enable").status_code == 200
    assert client.put("/api/legs/right/assist", json={"enabled": True}).status_code == 200
    assert sim_loop.params().assistance.right


def test_bad_commands_and_unknown_ids(client: TestClient, sim_loop) -> None:
    before = sim_loop.params()
    assert client.put("/api/legs/middle/assist", json={"enabled": False}).status_code == 422
    assert client.put("/api/legs/left/assist", json={"enabled": "no"}).status_code == 422
    assert client.put("/api/legs/left/assist", json={"enabled": 0}).status_code == 422
    assert client.put("/api/legs/left/assist", json={}).status_code == 422
    assert client.put("/api/legs/left/assist", json={"enabled": False, "x": 1}).status_code == 422
    for method, path in [
        ("get", "/api/presets/999"),
        ("delete", "/api/presets/999"),
        ("post", "/api/presets/999/apply"),
        ("get", "/api/subjects/999/presets"),
        ("get", "/api/recordings/999"),
        ("get", "/api/recordings/999/data.csv"),
        ("post", "/api/recordings/999/stop"),
    ]:
        r = getattr(client, method)(path)
        assert r.status_code == 404, (path, r.text)
        assert "999" in r.json()["detail"]
    r = client.post("/api/subjects/999/presets", json={"name": "x"})
    assert r.status_code == 404
    assert client.post("/api/subjects", json={"name": ""}).status_code == 422
    assert client.post("/api/subjects", json={"name": "   "}).status_code == 422
    assert client.post("/api/subjects", json={"name": "A", "age": 3}).status_code == 422
    assert client.post("/api/recordings", json={"subject_id": 999}).status_code == 404
    assert sim_loop.params() == before
    assert client.get("/api/subjects").json() == []
    assert client.get("/api/recordings").json() == []


def test_assist_toggle_estop_enable(client: TestClient, sim_loop) -> None:
    r = client.put("/api/legs/left/assist", json={"enabled": False})
    assert r.status_code == 200, r.text
    assert client.get("/api/params").json()["assistance"]["left"] is False
    state = wait_for(lambda: (s := client.get("/api/state").json())["legs"]["left"]["assist"]
                     is False and s)  # fmt: skip
    assert state["legs"]["right"]["assist"] is True

    assert client.post("/api/estop").json()["mode"] == "estop"
    _, seq = sim_loop.telemetry(1 << 62)
    frames = wait_for(lambda: sim_loop.telemetry(seq)[0][:20] if sim_loop.telemetry(seq)[0][19:]
                      else None)  # fmt: skip
    for f in frames:
        for leg in LEGS:
            assert f[f"tau_{leg}"] == 0.0 and f[f"assist_{leg}"] == 0.0
    state = client.get("/api/state").json()
    assert state["mode"] == "estop"
    params = client.get("/api/params").json()["assistance"]
    assert params["right"] is False and params["left"] is False  # e-stop turns assistance off

    assert client.post("/api/enable").json()["mode"] == "running"
    assert client.get("/api/state").json()["mode"] == "running"
    keys = [(c["key"], c["source"]) for c in client.get("/api/changes").json()]
    assert ("estop", "api") in keys and ("enable", "api") in keys
    assert ("assistance.left", "api") in keys


def test_oscillator_reset(client: TestClient, sim_loop) -> None:
    wait_for(lambda: abs(sim_loop.snapshot()["legs"]["right"]["alpha1"]) > 0.02, timeout=20)
    assert client.post("/api/oscillators/reset").status_code == 200
    _, seq = sim_loop.telemetry(1 << 62)
    nxt = wait_for(lambda: sim_loop.telemetry(seq)[0][:1])[0]
    for leg in LEGS:
        assert abs(nxt[f"alpha1_{leg}"]) < 0.005  # learned amplitude back to its start
    assert ("oscillators.reset", "api") in [
        (c["key"], c["source"]) for c in client.get("/api/changes").json()
    ]


def test_subjects_and_presets(client: TestClient, sim_loop) -> None:
    s = client.post("/api/subjects", json={"name": "Ada", "notes": "stroke, left"})
    assert s.status_code == 201
    sid = s.json()["id"]
    assert [x["name"] for x in client.get("/api/subjects").json()] == ["Ada"]

    client.patch("/api/params", json={"assistance": {"k_a": 1.1}})
    p1 = client.post(f"/api/subjects/{sid}/presets", json={"name": "current"}).json()
    assert p1["params"]["assistance"]["k_a"] == 1.1  # the parameters in effect
    body = {"name": "stronger", "notes": "week 2", "params": {"assistance": {"k_a": 2.4}}}
    p2 = client.post(f"/api/subjects/{sid}/presets", json=body).json()
    assert p2["params"]["assistance"]["k_a"] == 2.4
    assert p2["params"]["transparency"] == p1["params"]["transparency"]
    assert sim_loop.params().assistance.k_a == 1.1  # saving does not apply
    dup = client.post(f"/api/subjects/{sid}/presets", json={"name": "current"})
    assert dup.status_code == 409
    bad = {"name": "bad", "params": {"assistance": {"k_a": 99.0}}}
    assert client.post(f"/api/subjects/{sid}/presets", json=bad).status_code == 422
    names = [p["name"] for p in client.get(f"/api/subjects/{sid}/presets").json()]
    assert names == ["current", "stronger"]

    applied = client.post(f"/api/presets/{p2['id']}/apply")
    assert applied.status_code == 200 and applied.json()["assistance"]["k_a"] == 2.4
    assert sim_loop.params().assistance.k_a == 2.4
    assert any(c.source == f"preset:{p2['id']}" for c in sim_loop.changes())

    toml_text = client.get(f"/api/presets/{p2['id']}/preset.toml").text
    assert 'name = "stronger"' in toml_text
    imported = client.post(
        f"/api/subjects/{sid}/presets/import", json={"toml": toml_text, "name": "copy"}
    )
    assert imported.status_code == 201, imported.text
    assert imported.json()["params"] == p2["params"]

    assert client.delete(f"/api/presets/{p1['id']}").status_code == 204
    assert client.get(f"/api/presets/{p1['id']}").status_code == 404


def test_presets_persist_across_a_restart(sim_loop, tmp_path: Path) -> None:
    data = tmp_path / "persist"
    store = Store(data)
    with TestClient(create_app(sim_loop, store), base_url=BASE) as c:
        sid = c.post("/api/subjects", json={"name": "Bo"}).json()["id"]
        body = {"name": "p", "params": {"assistance": {"k_a": 3.3}}}
        pid = c.post(f"/api/subjects/{sid}/presets", json=body).json()["id"]
        saved = c.get(f"/api/presets/{pid}").json()
    store.close()
    store2 = Store(data)  # a new store and a new app on the same data dir
    with TestClient(create_app(sim_loop, store2), base_url=BASE) as c:
        assert c.get(f"/api/presets/{pid}").json() == saved
        assert [p["id"] for p in c.get(f"/api/subjects/{sid}/presets").json()] == [pid]
    store2.close()


def test_recording_has_the_rows_and_columns_of_spec_5(client: TestClient, sim_loop) -> None:
    sid = client.post("/api/subjects", json={"name": "Cy"}).json()["id"]
    started = client.post("/api/recordings", json={"subject_id": sid, "notes": "baseline"})
    assert started.status_code == 201, started.text
    rec = started.json()
    assert rec["status"] == "recording"
    assert client.post("/api/recordings", json={}).status_code == 409  # one at a time
    t0 = sim_loop.snapshot()["t"]
    wait_for(lambda: sim_loop.snapshot()["t"] > t0 + 0.5)
    client.patch("/api/params", json={"assistance": {"k_a": 0.9}})
    wait_for(lambda: sim_loop.snapshot()["t"] > t0 + 2.0)
    stopped = client.post(f"/api/recordings/{rec['id']}/stop")
    assert stopped.status_code == 200, stopped.text
    done = stopped.json()
    assert done["status"] == "done" and done["summary"] is not None
    assert done["summary"]["duration_s"] == pytest.approx(2.0, abs=0.6)

    r = client.get(f"/api/recordings/{rec['id']}/data.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(r.text)))
    n = sim_loop.params().oscillator.n
    assert rows[0] == spec_columns(n)
    data = np.array(rows[1:], dtype=float)
    dt = 1.0 / 500.0
    assert len(data) == pytest.approx(done["summary"]["duration_s"] / dt, abs=2)
    assert np.allclose(np.diff(data[:, 0]), dt, atol=1e-9)  # one row per control cycle
    for leg in LEGS:
        a = data[:, rows[0].index(f"assist_{leg}")]
        assert set(np.unique(a)) <= {0.0, 1.0}
        tau = data[:, rows[0].index(f"tau_{leg}")]
        assert np.all(np.abs(tau) <= sim_loop.params().control.torque_limit + 1e-12)

    meta = client.get(f"/api/recordings/{rec['id']}/meta.json").json()
    assert meta["subject"]["name"] == "Cy" and meta["notes"] == "baseline"
    assert any(c["key"] == "assistance.k_a" and c["source"] == "api" for c in meta["changes"])
    assert "start_time" in meta and "software_version" in meta
    got = client.get(f"/api/recordings/{rec['id']}").json()
    assert got["urls"]["csv"].endswith("/data.csv")
    assert [x["id"] for x in client.get("/api/recordings").json()] == [rec["id"]]
    if importlib.util.find_spec("controller.mcap_export") is not None:  # in the background
        m = wait_for(
            lambda: (r := client.get(f"/api/recordings/{rec['id']}/data.mcap")).status_code
            == 200 and r, timeout=60,
        )  # fmt: skip
        assert m.content[:5] == b"\x89MCAP"
    if importlib.util.find_spec("app.report") is not None:
        png = wait_for(
            lambda: (r := client.get(f"/api/recordings/{rec['id']}/report.png")).status_code
            == 200 and r, timeout=60,
        )  # fmt: skip
        assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    audit = client.get(f"/api/changes?recording_id={rec['id']}").json()
    assert [c["key"] for c in audit] == ["assistance.k_a"]


def test_stream_sends_telemetry_frames(client: TestClient, sim_loop) -> None:
    with client.websocket_connect(f"{WS}/api/stream?every=5") as ws:
        msgs = [ws.receive_json() for _ in range(8)]
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs) and seqs[-1] > seqs[0]
    frames = [f for m in msgs for f in m["frames"]]
    assert frames and all(m["mode"] == "running" for m in msgs)
    ts = [f["t"] for f in frames]
    assert ts == sorted(ts)
    assert all(math.isfinite(f["q_right"]) for f in frames)
    # every 5th cycle: consecutive frames in one message are 5 cycles apart
    for m in msgs:
        s = [f["seq"] for f in m["frames"]]
        assert all(b - a == 5 for a, b in itertools.pairwise(s))


class _Peer:
    """The far end of a stream socket as the hub sees it: one that takes every message,
    or one that takes none (a stalled tab, a script that stopped reading: its socket
    buffers full, every send waits; reached on a real socket only after megabytes)."""

    def __init__(self, reads: bool) -> None:
        self.reads = reads
        self.got = 0

    async def send_text(self, text: str) -> None:
        if not self.reads:
            await asyncio.Event().wait()
        self.got += 1


def test_clients_that_stop_reading_the_stream_do_not_hold_up_the_others(sim_loop) -> None:
    # sent in turn, each stalled client held every browser's telemetry up for a second
    # (SEND_TIMEOUT_S): five of them, five seconds without a message
    from app.stream import SEND_TIMEOUT_S, StreamHub

    async def go() -> tuple[_Peer, list[_Peer], StreamHub]:
        hub = StreamHub(sim_loop)
        reader, stalled = _Peer(True), [_Peer(False) for _ in range(5)]
        for peer in [reader, *stalled]:
            hub.subscribe(peer, 10)  # type: ignore[arg-type]
        await asyncio.sleep(SEND_TIMEOUT_S + 1.0)
        return reader, stalled, hub

    reader, stalled, hub = asyncio.run(go())
    assert reader.got >= 40  # 100 at 50 Hz in 2 s; at most two before
    assert all(p.got == 0 for p in stalled)
    assert list(hub.subscribers) == [reader]  # dropped after SEND_TIMEOUT_S


def test_token_guards_state_changes(sim_loop, store) -> None:
    token = "s3cret-token-for-tests"
    with TestClient(create_app(sim_loop, store, token=token), base_url=BASE) as c:
        # beyond loopback reading needs the token too: subject data is health data
        assert c.get("/api/state").status_code == 401
        assert c.get("/api/state", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        assert c.get("/api/health").json()["auth_required"] is True
        r = c.post("/api/enable")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert sim_loop.snapshot()["mode"] == "running"
        wrong = {"Authorization": "Bearer nope"}
        assert c.patch("/api/params", json={"assistance": {"k_a": 2.0}}, headers=wrong
                       ).status_code == 401  # fmt: skip
        assert sim_loop.params().assistance.k_a == Params().assistance.k_a
        ok = {"Authorization": f"Bearer {token}"}
        assert c.patch("/api/params", json={"assistance": {"k_a": 2.0}}, headers=ok
                       ).status_code == 200  # fmt: skip
        assert sim_loop.params().assistance.k_a == 2.0
        with pytest.raises(Exception), c.websocket_connect(f"{WS}/api/stream") as ws:  # noqa: B017
            ws.receive_json()
        with c.websocket_connect(f"{WS}/api/stream?token={token}") as ws:
            assert "frames" in ws.receive_json()


def test_serve_refuses_an_open_bind_without_a_token(tmp_path: Path, monkeypatch, capsys) -> None:
    from app.cli import main
    from app.security import is_loopback, resolve_token

    monkeypatch.delenv("EXOASSIST_TOKEN", raising=False)
    rc = main(["serve", "--host", "0.0.0.0", "--no-gui", "--data-dir", str(tmp_path / "d")])
    assert rc == 2
    assert "needs a token" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()  # refused before anything started
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.20")
    assert resolve_token("127.0.0.1", None) is None
    with pytest.raises(ValueError, match="16"):
        resolve_token("0.0.0.0", "short")
    monkeypatch.setenv("EXOASSIST_TOKEN", "x" * 20)
    assert resolve_token("0.0.0.0", None) == "x" * 20


def test_the_api_on_the_control_process(sim_process, store) -> None:
    """serve's default: the loop in its own process behind the same interface."""
    with TestClient(create_app(sim_process, store), base_url=BASE) as c:
        wait_for(lambda: c.get("/api/state").json()["t"] > 0.5)
        r = c.patch("/api/params", json={"assistance": {"k_a": 3.0}})
        assert r.status_code == 200 and c.get("/api/params").json()["assistance"]["k_a"] == 3.0
        _, seq = sim_process.telemetry(1 << 62)
        nxt = wait_for(lambda: sim_process.telemetry(seq)[0][:1])[0]
        for leg in LEGS:
            assert nxt[f"tau_a_{leg}"] == pytest.approx(
                3.0 * (nxt[f"qpred_{leg}"] - nxt[f"qhat_{leg}"]), rel=1e-9, abs=1e-12
            )
        body = '{"assistance": {"k_a": NaN}}'
        bad = c.patch("/api/params", content=body, headers={"content-type": "application/json"})
        assert bad.status_code == 422
        assert c.get("/api/params").json()["assistance"]["k_a"] == 3.0
        assert c.post("/api/estop").json()["mode"] == "estop"
        assert c.post("/api/enable").json()["mode"] == "running"
        with c.websocket_connect(f"{WS}/api/stream") as ws:
            assert ws.receive_json()["mode"] == "running"


def test_the_audit_log_gives_each_trial_the_changes_its_sidecar_has(
    client: TestClient, sim_loop
) -> None:
    """The audit pump tagged changes with the trial running when it flushed them (every
    0.2 s): a change just before a start went to the trial, one just before the stop
    to none, and the database and the sidecar told two stories of one trial."""
    for k in range(4):
        client.patch("/api/params", json={"assistance": {"k_a": 0.40 + 0.01 * k}})
        rec = client.post("/api/recordings", json={}).json()
        t0 = client.get("/api/state").json()["t"]
        wait_for(lambda t0=t0: client.get("/api/state").json()["t"] > t0 + 0.3)
        client.patch("/api/params", json={"assistance": {"k_a": 0.60 + 0.01 * k}})
        client.post(f"/api/recordings/{rec['id']}/stop")
        meta = client.get(f"/api/recordings/{rec['id']}/meta.json").json()
        in_sidecar = [(c["key"], c["new"]) for c in meta["changes"]]
        audit = client.get(f"/api/changes?recording_id={rec['id']}").json()
        assert sorted((c["key"], c["new"]) for c in audit) == sorted(in_sidecar)
        assert ("assistance.k_a", 0.60 + 0.01 * k) in in_sidecar
        assert ("assistance.k_a", 0.40 + 0.01 * k) not in in_sidecar
