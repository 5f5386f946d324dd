"""Every attack on the web side we know of, replayed: each must be refused with nothing
applied (parameters, mode, subjects, presets and recordings as they were).

The app object runs around a real ControlLoop on the simulator (starlette's TestClient,
which also lets a test pretend to be bound beyond loopback with a token); the dashboard
is a real viser Dashboard spoken to with a real `websockets` client; the last tests run
the real `exoassist serve` in a subprocess.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import logging
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import viser
import websockets
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.api import create_app
from app.clinic import Clinic
from app.security import MAX_BODY, MAX_SESSIONS, SESSION_S, Sessions, TrustPolicy, split_host
from app.storage import Store
from controller.config import LEGS, Params
from tests.conftest import wait_for

BASE = "http://127.0.0.1:8000"
OWN_ORIGIN = "http://127.0.0.1:8000"
EVIL = "http://evil.example"
TOKEN = "a-long-enough-test-token-0123"
JSON_CT = {"content-type": "application/json"}
# what a page on another site can send without a preflight
HOSTILE_TOML = """
[preset]
name = "pwned"
[control]
torque_limit = 1.0
[assistance]
k_a = 10.0
right = true
left = true
"""


@pytest.fixture
def store(tmp_path: Path) -> Iterator[Store]:
    s = Store(tmp_path / "data")
    yield s
    s.close()


@pytest.fixture
def client(sim_loop, store) -> Iterator[TestClient]:
    with TestClient(create_app(sim_loop, store), base_url=BASE) as c:
        c.app.state.clinic.start()
        yield c
        c.app.state.clinic.close()  # waits for the exports of a recording


@pytest.fixture
def subject(store: Store) -> int:
    """A subject with one preset, as an attacker would find them."""
    sid = store.create_subject("Ada", "left hemiparesis").id
    store.create_preset(sid, "baseline", {"assistance": {"k_a": 0.5}})
    return sid


def observed(loop: Any, store: Store) -> dict[str, Any]:
    """Everything an attack could change, read past the HTTP layer."""
    return {
        "params": loop.params().model_dump(),
        "mode": loop.snapshot()["mode"],
        "subjects": [s.model_dump() for s in store.list_subjects()],
        "presets": [
            p.model_dump() for s in store.list_subjects() for p in store.list_presets(s.id)
        ],
        "recordings": [t.model_dump() for t in store.list_trials()],
    }


# ---- cross-site requests ------------------------------------------------------------


def test_the_cross_site_attack_chain_is_refused_and_nothing_applied(
    client: TestClient, sim_loop, store: Store, subject: int
) -> None:
    """The reported attack: import a hostile preset as text/plain, apply it, enable the
    drives during an e-stop, all from a page on another origin (no preflight needed)."""
    assert client.post("/api/estop").json()["mode"] == "estop"
    before = observed(sim_loop, store)
    preset_id = store.list_presets(subject)[0].id
    for foreign in (
        {"origin": EVIL},
        {"origin": "null"},  # a sandboxed iframe or a file:// page
        {"origin": "http://127.0.0.1:9999"},  # another port is another origin
        {"referer": EVIL + "/page.html"},
        {"sec-fetch-site": "cross-site"},
        {"sec-fetch-site": "same-site"},
    ):
        r = client.post(
            f"/api/subjects/{subject}/presets/import",
            content=HOSTILE_TOML,
            headers={"content-type": "text/plain", **foreign},
        )
        assert r.status_code == 403, (foreign, r.text)
        for path in (f"/api/presets/{preset_id}/apply", "/api/enable", "/api/oscillators/reset"):
            r = client.post(path, headers=foreign)  # no body at all
            assert r.status_code == 403, (foreign, path, r.text)
        for method, path, body in [
            ("PATCH", "/api/params", {"assistance": {"k_a": 10.0}}),
            ("PUT", "/api/legs/right/assist", {"enabled": True}),
            ("POST", "/api/subjects", {"name": "Mallory"}),
            ("POST", "/api/recordings", {}),
            ("DELETE", f"/api/presets/{preset_id}", None),
        ]:
            r = client.request(method, path, json=body, headers=foreign)
            assert r.status_code == 403, (foreign, method, path, r.text)
    assert observed(sim_loop, store) == before
    assert sim_loop.snapshot()["mode"] == "estop"


def test_same_origin_browser_requests_and_scripts_pass(
    client: TestClient, sim_loop, store: Store
) -> None:
    ok = client.patch(
        "/api/params", json={"assistance": {"k_a": 1.5}}, headers={"origin": OWN_ORIGIN}
    )
    assert ok.status_code == 200, ok.text
    r = client.post(
        "/api/subjects",
        json={"name": "Bo"},
        headers={"referer": OWN_ORIGIN + "/static/subjects.html", "sec-fetch-site": "same-origin"},
    )
    assert r.status_code == 201, r.text
    # curl and scripts send none of Origin, Referer, Sec-Fetch-Site: not a browser
    assert client.post("/api/estop").status_code == 200
    assert client.post("/api/enable", headers={"sec-fetch-site": "none"}).status_code == 200
    assert sim_loop.params().assistance.k_a == 1.5
    assert [s.name for s in store.list_subjects()] == ["Bo"]


@pytest.mark.parametrize(
    "content_type, body",
    [
        ("text/plain", HOSTILE_TOML),
        ("text/plain", '{"assistance": {"k_a": 10.0}}'),  # JSON text, declared as text
        ("application/x-www-form-urlencoded", "assistance=10"),
        ("multipart/form-data; boundary=x", '--x\r\nContent-Disposition: form-data; name="a"'),
        ("application/toml", HOSTILE_TOML),
        (None, '{"assistance": {"k_a": 10.0}}'),  # a body without a type
        ("text/plain", ""),  # declared text/plain, even if empty
    ],
)
def test_state_changing_bodies_are_json_only(
    client: TestClient, sim_loop, store: Store, subject: int, content_type, body
) -> None:
    before = observed(sim_loop, store)
    headers = {} if content_type is None else {"content-type": content_type}
    for method, path in [
        ("PATCH", "/api/params"),
        ("POST", f"/api/subjects/{subject}/presets/import"),
        ("POST", "/api/subjects"),
        ("POST", "/api/enable"),
    ]:
        r = client.request(method, path, content=body.encode(), headers=headers)
        assert r.status_code == 415, (method, path, r.status_code, r.text)
    assert observed(sim_loop, store) == before


# ---- DNS rebinding ------------------------------------------------------------------


@pytest.mark.parametrize(
    "host",
    [
        "evil.example",
        "evil.example:8000",
        "localhost.evil.example",
        "127.0.0.1.nip.io",
        "::1",  # an IPv6 literal without brackets is not a Host
        "[::2]:8000",
        "",
        "127.0.0.1:8000, evil.example",
        "127.0.0.1:notaport",
    ],
)
def test_a_foreign_host_is_refused_everywhere(
    client: TestClient, sim_loop, store: Store, subject: int, host: str
) -> None:
    before = observed(sim_loop, store)
    headers = {"host": host}
    for path in ("/api/subjects", "/api/params", "/api/state", "/", "/static/index.html",
                 "/docs", "/openapi.json"):  # fmt: skip
        r = client.get(path, headers=headers)
        assert r.status_code == 421, (host, path, r.status_code)
        assert "Ada" not in r.text
    r = client.patch("/api/params", json={"assistance": {"k_a": 9.0}}, headers=headers)
    assert r.status_code == 421
    stream = "ws://127.0.0.1/api/stream"
    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(stream, headers=headers) as ws,
    ):
        ws.receive_json()
    assert observed(sim_loop, store) == before


def test_host_names_compare_by_name_not_by_spelling(sim_loop, store: Store) -> None:
    assert split_host("[::1]:8000") == ("::1", 8000)
    assert split_host("[0:0:0:0:0:0:0:1]") == ("::1", None)
    assert split_host("LocalHost:80") == ("localhost", 80)
    assert split_host("::1") is None and split_host("[127.0.0.1]") is None
    assert split_host("a:1:2") is None and split_host("host:0") is None
    policy = TrustPolicy.for_bind("0.0.0.0", ["Exo-Lab.local", "[fe80::1]", "192.168.1.20"])
    assert policy.hosts == {"localhost", "127.0.0.1", "::1", "exo-lab.local", "fe80::1",
                            "192.168.1.20"}  # fmt: skip
    with pytest.raises(ValueError, match="not a host name"):
        TrustPolicy.for_bind("127.0.0.1", ["evil.example/path"])
    app = create_app(sim_loop, store, allowed_hosts=("exo-lab.local",))
    with TestClient(app, base_url="http://exo-lab.local:8000") as c:
        assert c.get("/api/subjects").status_code == 200
        assert c.get("/api/subjects", headers={"host": "[::1]:8000"}).status_code == 200
        assert c.get("/api/subjects", headers={"host": "EXO-LAB.LOCAL"}).status_code == 200
        assert c.get("/api/subjects", headers={"host": "exo-lab.local.evil"}).status_code == 421
        r = c.post("/api/estop", headers={"origin": "http://exo-lab.local:8000"})
        assert r.status_code == 200  # same origin under an allowed name
        r = c.post("/api/enable", headers={"origin": "http://localhost:8000"})
        assert r.status_code == 403  # allowed name, but not the origin of this request
    assert sim_loop.snapshot()["mode"] == "estop"


def test_the_stream_refuses_a_foreign_origin(client: TestClient) -> None:
    for origin in (EVIL, "null", "http://127.0.0.1:9999"):
        with (
            pytest.raises(WebSocketDisconnect),
            client.websocket_connect(
                "ws://127.0.0.1:8000/api/stream", headers={"origin": origin}
            ) as ws,
        ):
            ws.receive_json()
    with client.websocket_connect(
        "ws://127.0.0.1:8000/api/stream", headers={"origin": OWN_ORIGIN}
    ) as ws:
        assert ws.receive_json()["mode"] == "running"


# ---- oversized and hostile bodies ---------------------------------------------------


def test_bodies_over_the_limit_get_413_unread(
    client: TestClient, sim_loop, store: Store, subject: int
) -> None:
    before = observed(sim_loop, store)
    big = json.dumps({"name": "x", "notes": "n" * MAX_BODY}).encode()
    r = client.post("/api/subjects", content=big, headers=JSON_CT)
    assert r.status_code == 413 and len(r.content) < 500
    ten_mb = b'{"toml": "' + b"#" * (10 * MAX_BODY) + b'"}'
    r = client.post(f"/api/subjects/{subject}/presets/import", content=ten_mb, headers=JSON_CT)
    assert r.status_code == 413 and len(r.content) < 500

    def chunked():  # no Content-Length: the middleware has to count
        yield b'{"notes": "'
        for _ in range(20):
            yield b"n" * (MAX_BODY // 10)
        yield b'"}'

    r = client.post("/api/subjects", content=chunked(), headers=JSON_CT)
    assert r.status_code == 413
    assert observed(sim_loop, store) == before
    # just under the limit is read (and refused on its merits: a name is 100 characters)
    r = client.post("/api/subjects", json={"name": "x" * (MAX_BODY - 100)})
    assert r.status_code == 422


def test_hostile_input_gets_a_4xx_that_echoes_an_excerpt_only(
    client: TestClient, sim_loop, store: Store, subject: int
) -> None:
    before = observed(sim_loop, store)
    cases = [
        ("POST", "/api/subjects", b'{"name": "\\ud800"}'),  # a lone surrogate
        ("POST", "/api/subjects", b'{"name": "A", "notes": "\\udfff\\ud800"}'),
        ("POST", "/api/subjects", b'{"name": "' + b"\\ud800" * 5000 + b'"}'),
        ("POST", "/api/subjects", json.dumps({"name": "x" * (MAX_BODY - 100)}).encode()),
        ("POST", "/api/subjects", json.dumps({"x" * (MAX_BODY // 2): 1, "name": "A"}).encode()),
        (
            "PATCH",
            "/api/params",
            json.dumps({"assistance": {"k_a": "9" * (MAX_BODY - 100)}}).encode(),
        ),
        ("PATCH", "/api/params", b'{"assistance": {"\\ud800": 1.0}}'),
        (
            "PATCH",
            "/api/params",
            b"[" * (MAX_BODY // 2) + b"]" * (MAX_BODY // 2),
        ),  # RecursionError before
        ("PATCH", "/api/params", b'{"assistance": ' + b'{"a": ' * 5000 + b"1" + b"}" * 5001),
        ("POST", "/api/recordings", b'{"subject_id": 99999999999999999999999}'),
        ("POST", "/api/recordings", b'{"preset_id": -1}'),
    ]
    for method, path, body in cases:
        r = client.request(method, path, content=body, headers=JSON_CT)
        assert r.status_code == 422, (path, body[:60], r.status_code)
        assert len(r.content) < 6000, (body[:60], len(r.content))
        assert r.json()["detail"]  # readable JSON with a message
    for path in (f"/api/presets/{2**63}", f"/api/presets/{10**30}", "/api/presets/0",
                 f"/api/subjects/{2**64}/presets", f"/api/recordings/{2**70}",
                 f"/api/recordings/{2**70}/data.csv", f"/api/changes?recording_id={2**80}"
                 ):  # fmt: skip
        r = client.get(path)
        assert r.status_code in (404, 422), (path, r.status_code)
    biggest = (1 << 63) - 1
    assert client.get(f"/api/presets/{biggest}").status_code == 404
    assert client.post(f"/api/presets/{2**63}/apply").status_code == 422
    assert client.delete(f"/api/presets/{2**63}").status_code == 422
    assert observed(sim_loop, store) == before


def test_toml_import_is_as_strict_as_json(
    client: TestClient, sim_loop, store: Store, subject: int
) -> None:
    before = observed(sim_loop, store)
    url = f"/api/subjects/{subject}/presets/import"
    bad = [
        '[preset]\nname = "a"\n[assistance]\nk_a = "2.5"\n',  # a string is not a number
        "[preset]\nname = 1\n",  # nor a name
        '[preset]\nname = ""\n',
        '[preset]\nname = "   "\n',
        '[preset]\nname = "a"\nnotes = "' + "n" * 5000 + '"\n',
        '[preset]\nname = "a"\n[assistance]\nturbo = 1.0\n',
        '[preset]\nname = "a"\n[assistance]\nright = 1\n',
        '[preset]\nname = "a"\n[assistance]\nk_a = nan\n',
        '[preset]\nname = "a"\n[hardware]\nkind = "can"\n',
        '[preset]\nname = "a"\nextra = true\n',
        '[preset]\nname = "a"\n[assistance]\nk_a = 1979-05-27\n',
        "a = " + "[" * 5000 + "]" * 5000,  # RecursionError in tomllib before
        "x = " + "{a = " * 3000 + "1" + "}" * 3000,
        "not = [toml",
        "[assistance]\nk_a = 1.0\n",  # no name anywhere
    ]
    for text in bad:
        r = client.post(url, json={"toml": text})
        assert r.status_code == 422, (text[:60], r.status_code, r.text[:200])
        assert len(r.content) < 6000
    r = client.post(url, json={"toml": "[assistance]\nk_a = 1.0\n", "name": 5})
    assert r.status_code == 422
    assert client.post(url, json={"toml": "x" * (MAX_BODY - 100), "name": "n"}).status_code == 422
    assert observed(sim_loop, store) == before
    good = client.post(url, json={"toml": '[preset]\nname = "ok"\n[assistance]\nk_a = 2\n'})
    assert good.status_code == 201, good.text
    assert good.json()["params"]["assistance"]["k_a"] == 2.0


def test_a_preset_that_could_never_be_applied_is_refused_when_saved(
    client: TestClient, sim_loop, store: Store, subject: int
) -> None:
    running = sim_loop.params()
    assert running.control.rate_hz == 500.0  # tests/conftest.py
    before = observed(sim_loop, store)
    for patch in ({"control": {"rate_hz": 1000.0}}, {"oscillator": {"n": 6}},
                  {"control": {"pacing": "sleep"}}):  # fmt: skip
        r = client.post(f"/api/subjects/{subject}/presets", json={"name": "x", "params": patch})
        assert r.status_code == 422, (patch, r.text)
    url = f"/api/subjects/{subject}/presets/import"
    r = client.post(url, json={"toml": '[preset]\nname = "x"\n[control]\nrate_hz = 1000.0\n'})
    assert r.status_code == 422 and "rate_hz" in r.json()["detail"]
    assert observed(sim_loop, store) == before
    # the value the controller runs with is no change: accepted, and not stored
    r = client.post(url, json={"toml": '[preset]\nname = "same"\n[control]\nrate_hz = 500.0\n'})
    assert r.status_code == 201, r.text
    preset = r.json()
    assert "rate_hz" not in preset["params"]["control"]
    assert "n" not in preset["params"]["oscillator"]
    assert client.post(f"/api/presets/{preset['id']}/apply").status_code == 200
    exported = client.get(f"/api/presets/{preset['id']}/preset.toml").text
    assert "rate_hz" not in exported


# ---- privacy ------------------------------------------------------------------------


def test_recordings_name_files_never_server_paths(client: TestClient, sim_loop, store) -> None:
    rec = client.post("/api/recordings", json={"notes": "t"}).json()
    state = client.get("/api/state")
    assert state.json()["recording"] == f"trial-{rec['id']:04d}.csv"
    assert str(store.data_dir) not in state.text
    t0 = sim_loop.snapshot()["t"]
    wait_for(lambda: sim_loop.snapshot()["t"] > t0 + 0.3)
    stopped = client.post(f"/api/recordings/{rec['id']}/stop")
    data_dir = str(store.data_dir.resolve())
    for text in (json.dumps(rec), stopped.text, client.get("/api/recordings").text,
                 client.get(f"/api/recordings/{rec['id']}").text):  # fmt: skip
        assert data_dir not in text and str(store.data_dir) not in text
    files = client.get(f"/api/recordings/{rec['id']}").json()["files"]
    assert files["csv"] == f"trial-{rec['id']:04d}.csv"
    assert all("/" not in name for name in files.values() if name)
    assert client.get(stopped.json()["urls"]["csv"]).text.startswith("t,")
    # the store itself still knows where the file is
    assert Path(store.get_trial(rec["id"]).files.csv).is_absolute()
    # the exports drawn in the background are named the same way
    done = wait_for(lambda: (t := store.get_trial(rec["id"])).files.report_png and t, timeout=90)
    wait_for(lambda: store.get_trial(rec["id"]).files.mcap, timeout=90)
    files = client.get(f"/api/recordings/{rec['id']}").json()["files"]
    assert files["report_png"] == Path(done.files.report_png).name


# ---- beyond loopback: the token -----------------------------------------------------


@pytest.fixture
def guarded(sim_loop, store, subject) -> Iterator[TestClient]:
    """The app as bound beyond loopback: a token is configured."""
    app = create_app(sim_loop, store, token=TOKEN, host="0.0.0.0", allowed_hosts=("exo.lan",))
    with TestClient(app, base_url="http://exo.lan:8000") as c:
        yield c


def test_beyond_loopback_every_route_and_page_needs_the_token(
    guarded: TestClient, sim_loop, store: Store, subject: int
) -> None:
    preset_id = store.list_presets(subject)[0].id
    gets = ["/api/state", "/api/params", "/api/subjects", f"/api/subjects/{subject}/presets",
            f"/api/presets/{preset_id}", f"/api/presets/{preset_id}/preset.toml",
            "/api/recordings", "/api/changes", "/docs", "/openapi.json", "/",
            "/static/index.html", "/static/app.js"]  # fmt: skip
    for path in gets:
        r = guarded.get(path, follow_redirects=False)
        assert r.status_code == 401, (path, r.status_code)
        assert "Ada" not in r.text and "hemiparesis" not in r.text
    # a browser opening a page goes to the login page, and back afterwards
    page = guarded.get("/static/trials.html", headers={"accept": "text/html"},
                       follow_redirects=False)  # fmt: skip
    assert page.status_code == 303
    assert page.headers["location"] == "/static/login.html?next=%2Fstatic%2Ftrials.html"
    assert guarded.get("/static/login.html").status_code == 200
    health = guarded.get("/api/health")
    assert health.status_code == 200 and health.json()["auth_required"] is True
    # ?token= is for sockets only: URLs end up in logs and browser history
    assert guarded.get(f"/api/subjects?token={TOKEN}").status_code == 401
    before = observed(sim_loop, store)
    for headers in ({}, {"authorization": "Bearer wrong-token-wrong-token"},
                    {"authorization": f"Basic {TOKEN}"},
                    {"cookie": "exoassist_session=forged"}):  # fmt: skip
        assert guarded.post("/api/enable", headers=headers).status_code == 401
        r = guarded.patch("/api/params", json={"assistance": {"k_a": 9.0}}, headers=headers)
        assert r.status_code == 401
        stream = "ws://exo.lan:8000/api/stream"
        with pytest.raises(WebSocketDisconnect), guarded.websocket_connect(stream, headers=headers):
            pass
    assert observed(sim_loop, store) == before
    bearer = {"authorization": f"Bearer {TOKEN}"}
    for path in gets:
        assert guarded.get(path, headers=bearer).status_code == 200, path
    with guarded.websocket_connect(f"ws://exo.lan:8000/api/stream?token={TOKEN}") as ws:
        assert "frames" in ws.receive_json()


def test_the_login_sets_a_strict_http_only_cookie(
    guarded: TestClient, sim_loop, store: Store
) -> None:
    origin = {"origin": "http://exo.lan:8000"}
    wrong = guarded.post("/api/login", json={"token": "not-the-token-at-all"}, headers=origin)
    assert wrong.status_code == 401 and "set-cookie" not in wrong.headers
    assert guarded.post("/api/login", json={"token": TOKEN}, headers={"origin": EVIL}
                        ).status_code == 403  # fmt: skip
    r = guarded.post("/api/login", json={"token": TOKEN}, headers=origin)
    assert r.status_code == 204, r.text
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "samesite=strict" in cookie.lower() and "Path=/" in cookie
    assert f"Max-Age={SESSION_S}" in cookie  # a clinic day, then log in again
    assert TOKEN not in cookie  # a random session id, not the token
    # the client keeps the cookie: pages, routes and the stream now answer
    assert guarded.get("/api/subjects").json()[0]["name"] == "Ada"
    assert guarded.get("/static/index.html").status_code == 200
    with guarded.websocket_connect("ws://exo.lan:8000/api/stream", headers=origin) as ws:
        assert "frames" in ws.receive_json()
    # the cookie does not lift the Origin rule: a foreign page still cannot change anything
    assert guarded.post("/api/enable", headers={"origin": EVIL}).status_code == 403
    kept = guarded.cookies.get("exoassist_session")
    assert guarded.post("/api/logout", headers=origin).status_code == 204
    guarded.cookies.clear()
    assert guarded.get("/api/subjects").status_code == 401
    # the logout ended the session on the server: a copy of the cookie (a browser sends a
    # host's cookies to its every port, so another server on this host saw it) is void
    copied = {"cookie": f"exoassist_session={kept}"}
    assert guarded.get("/api/subjects", headers=copied).status_code == 401
    # each login its own session
    one = guarded.post("/api/login", json={"token": TOKEN}, headers=origin).headers["set-cookie"]
    two = guarded.post("/api/login", json={"token": TOKEN}, headers=origin).headers["set-cookie"]
    assert one.split(";")[0] != two.split(";")[0]


def test_a_session_ends_after_a_clinic_day_and_the_table_stays_small() -> None:
    now = [1000.0]
    sessions = Sessions(clock=lambda: now[0])
    sid = sessions.new()
    assert sessions.valid(sid) and not sessions.valid(sid + "x") and not sessions.valid("")
    now[0] += SESSION_S - 1
    assert sessions.valid(sid)
    now[0] += 2
    assert not sessions.valid(sid)
    ids = [sessions.new() for _ in range(MAX_SESSIONS + 5)]  # a login loop
    assert len(sessions._expiry) == MAX_SESSIONS
    assert not sessions.valid(ids[0]) and sessions.valid(ids[-1])


def test_openapi_declares_the_bearer_scheme(guarded: TestClient) -> None:
    schema = guarded.get("/openapi.json", headers={"authorization": f"Bearer {TOKEN}"}).json()
    assert schema["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert schema["paths"]["/api/params"]["patch"]["security"] == [{"bearer": []}]
    assert schema["paths"]["/api/health"]["get"]["security"] == []
    assert "presets/import" in json.dumps(schema["paths"])
    body = schema["paths"]["/api/subjects/{subject_id}/presets/import"]["post"]["requestBody"]
    assert list(body["content"]) == ["application/json"]


# ---- the viser dashboard ------------------------------------------------------------


@pytest.fixture
def dashboard_on(sim_loop, store):
    """Factory: a real Dashboard (viser) on a free port with the given policy."""
    from app.dashboard import Dashboard

    clinic = Clinic(sim_loop, store)
    started: list[Dashboard] = []

    def start(policy: TrustPolicy | None = None) -> Dashboard:
        d = Dashboard(clinic, "127.0.0.1", 0, policy=policy)
        d.start()
        started.append(d)
        return d

    yield start
    for d in started:
        d.stop()


def _ws_handshake(port: int, **headers: str) -> int:
    """The HTTP status of a socket upgrade to the dashboard (101: accepted)."""
    query = headers.pop("query", "")
    name = headers.pop("host", "127.0.0.1")  # the Host header; the socket goes to 127.0.0.1
    origin = headers.pop("Origin", None)

    async def go() -> int:
        try:
            async with websockets.connect(
                f"ws://{name}:{port}/{query}",
                host="127.0.0.1",
                port=port,
                subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
                additional_headers=headers,
                origin=origin,  # type: ignore[arg-type]
                open_timeout=10,
            ) as ws:
                await asyncio.wait_for(ws.recv(), 30)  # viser talks first: really open
                return 101
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(go())


def test_the_dashboard_refuses_foreign_hosts_and_origins(dashboard_on, sim_loop) -> None:
    sim_loop.estop("test")
    wait_for(lambda: sim_loop.snapshot()["mode"] == "estop")
    d = dashboard_on()
    port = d.port
    own = f"http://127.0.0.1:{port}"
    assert _ws_handshake(port, Origin=EVIL) == 403
    assert _ws_handshake(port, Origin="null") == 403
    assert _ws_handshake(port, Origin=BASE) == 403  # the API's port is another origin
    assert _ws_handshake(port, Origin=f"http://evil.example:{port}", host="evil.example") == 421
    assert _ws_handshake(port, Origin=own) == 101
    assert _ws_handshake(port, Origin=f"http://localhost:{port}", host="localhost") == 101
    with httpx.Client(base_url=own, timeout=10) as http:
        assert http.get("/").status_code == 200
        r = http.get("/", headers={"host": "evil.example"})
        assert r.status_code == 421 and "<html" not in r.text.lower()
    # nobody got to press "Enable drives"
    assert sim_loop.snapshot()["mode"] == "estop"
    assert all(not getattr(sim_loop.params().assistance, leg) for leg in LEGS)


def test_every_answer_of_the_dashboard_says_it_closes_the_connection(dashboard_on) -> None:
    # viser's server (websockets) closes the connection after every answer that is not
    # a socket upgrade. Unsaid, a client keeps the connection for its next request and,
    # when that request leaves before the close arrives, gets no answer at all (seen on
    # a loaded machine: "Server disconnected without sending a response")
    policy = TrustPolicy.for_bind("127.0.0.1", token=TOKEN)
    for d in (dashboard_on(), dashboard_on(policy)):
        own = f"http://127.0.0.1:{d.port}"
        for headers, path in (({}, "/"), ({"host": "evil.example"}, "/"), ({}, "/nowhere")):
            r = httpx.get(own + path, headers=headers, timeout=10)
            assert r.headers.get("connection", "").lower() == "close", (d.port, headers, path)
        r = httpx.get(own + f"/?token={TOKEN}", timeout=10)
        assert r.headers.get("connection", "").lower() == "close"


def test_the_dashboard_beyond_loopback_needs_the_token(dashboard_on, sim_loop) -> None:
    policy = TrustPolicy.for_bind("127.0.0.1", token=TOKEN)
    d = dashboard_on(policy)
    port = d.port
    own = f"http://127.0.0.1:{port}"
    assert _ws_handshake(port, Origin=own) == 401
    assert _ws_handshake(port, Origin=own, Cookie="exoassist_session=forged") == 401
    sid = policy.sessions.new()
    assert _ws_handshake(port, Origin=own, Cookie=f"exoassist_session={sid}") == 101
    assert _ws_handshake(port, Origin=own, query=f"?token={TOKEN}") == 101
    assert _ws_handshake(port, Origin=EVIL, query=f"?token={TOKEN}") == 403
    with httpx.Client(base_url=own, timeout=10) as http:
        assert http.get("/").status_code == 401
        login = http.get(f"/?token={TOKEN}")
        # the cookie, and the page again without the token in its URL (address bar,
        # history, bookmarks)
        assert login.status_code == 303 and login.headers["location"] == "/"
        assert "HttpOnly" in login.headers["set-cookie"]
        # the page's socket (opened without the query) carries the cookie set here
        assert policy.sessions.valid(http.cookies["exoassist_session"])
        page = http.get("/")
        assert page.status_code == 200 and "<html" in page.text.lower()
    assert sim_loop.params() == sim_loop.params()  # unchanged by the refusals
    assert sim_loop.params().assistance.k_a == Params().assistance.k_a


def _unframeable(headers: httpx.Headers, csp: str = "frame-ancestors 'none'") -> bool:
    return (
        headers.get("x-frame-options") == "DENY"
        and headers.get("content-security-policy") == csp
        and headers.get("x-content-type-options") == "nosniff"
    )


def test_no_answer_of_the_api_may_be_framed(client: TestClient) -> None:
    # A hostile page frames a page with control buttons, invisible, under a button of its
    # own: the click lands on Enable, and the frame's requests are same-origin
    answers = [
        client.get("/static/subjects.html"),
        client.get("/static/index.html"),
        client.get("/docs"),
        client.get("/api/health"),
        client.get("/api/health", headers={"host": "evil.example"}),  # refused: 421
        client.post("/api/estop", headers={"origin": EVIL}),  # refused: 403
    ]
    assert [r.status_code for r in answers] == [200, 200, 200, 200, 421, 403]
    for r in answers:
        assert _unframeable(r.headers), (r.url, r.headers)


def test_the_dashboard_takes_no_server_or_recording_from_its_url(dashboard_on) -> None:
    # viser's client connects to the server ?websocket= names and fetches the recording
    # ?playbackPath= names; a hostile server's panels are HTML that viser renders, scripts
    # and all, in the dashboard's origin. The page is never served with either
    csp = "frame-ancestors 'none'; connect-src 'self' data:"
    policy = TrustPolicy.for_bind("127.0.0.1", token=TOKEN)
    for d, token in ((dashboard_on(), None), (dashboard_on(policy), TOKEN)):
        own = f"http://127.0.0.1:{d.port}"
        keep = f"?token={TOKEN}" if token else ""
        with httpx.Client(base_url=own, timeout=10) as http:
            for query in (
                "?websocket=ws://127.0.0.1:1/",
                "?playbackPath=http://evil.example/x.viser",
                "?websocket",  # a blank value is a value to viser
                "?darkMode=1",  # any other parameter: not ours
            ):
                r = http.get("/" + query + (f"&token={TOKEN}" if token else ""))
                assert r.status_code == 303, (query, r.status_code)
                assert r.headers["location"] == "/" + keep
                assert _unframeable(r.headers, csp)
            page = http.get("/" + keep, follow_redirects=True)
            assert page.status_code == 200 and "<html" in page.text.lower()
            assert page.url.query == b"" and _unframeable(page.headers, csp)
            refused = http.get("/", headers={"host": "evil.example"})
            assert refused.status_code == 421 and _unframeable(refused.headers, csp)


def test_the_dashboard_logs_no_token(dashboard_on, caplog) -> None:
    # a journal, a shared terminal or a log shipper would hand over the key that moves
    # the device: what the dashboard logs names paths and parameter names, no values
    policy = TrustPolicy.for_bind("127.0.0.1", token=TOKEN)
    d = dashboard_on(policy)
    own = f"http://127.0.0.1:{d.port}"
    with caplog.at_level(logging.INFO, logger="exoassist"):
        httpx.get(own + f"/?token={TOKEN}&darkMode", timeout=10)
        httpx.get(own + f"/?token={TOKEN}", headers={"host": "exo-pc.lab"}, timeout=10)
        httpx.get(own + "/?token=wrong-token", timeout=10)
    lines = [r.getMessage() for r in caplog.records]
    assert any("dropped the parameters darkMode of /" in line for line in lines), lines
    assert any("dashboard refused /: 421" in line for line in lines), lines
    assert any("dashboard refused /: 401" in line for line in lines), lines
    assert not [line for line in lines if TOKEN in line or "wrong-token" in line]


# ---- the real server ----------------------------------------------------------------


def test_the_real_server_refuses_the_attacks(serve) -> None:
    s = serve()
    api_port = int(s.api.rsplit(":", 1)[1])
    gui_port = int(s.gui.rsplit(":", 1)[1])
    with httpx.Client(base_url=s.api, timeout=30) as c:
        sid = c.post("/api/subjects", json={"name": "Ada"}).json()["id"]
        before = (c.get("/api/params").json(), c.get("/api/subjects").json())
        assert c.get("/api/subjects", headers={"host": "evil.example"}).status_code == 421
        r = c.post(f"/api/subjects/{sid}/presets/import", content=HOSTILE_TOML,
                   headers={"content-type": "text/plain", "origin": EVIL})  # fmt: skip
        assert r.status_code == 403
        r = c.post(f"/api/subjects/{sid}/presets/import", content=HOSTILE_TOML,
                   headers={"content-type": "text/plain"})  # fmt: skip
        assert r.status_code == 415
        assert c.post("/api/enable", headers={"origin": EVIL}).status_code == 403

        def chunked():
            for _ in range(12):
                yield b" " * (MAX_BODY // 10)

        r = c.post("/api/subjects", content=chunked(), headers=JSON_CT)
        assert r.status_code == 413
        assert (c.get("/api/params").json(), c.get("/api/subjects").json()) == before
        assert c.get(f"http://127.0.0.1:{gui_port}/", headers={"host": "evil.example"}
                     ).status_code == 421  # fmt: skip
    assert _ws_handshake(gui_port, Origin=EVIL) == 403

    async def api_socket(origin: str) -> int:
        try:
            url = f"ws://127.0.0.1:{api_port}/api/stream"
            async with websockets.connect(url, origin=origin, open_timeout=10) as ws:  # type: ignore[arg-type]
                await ws.recv()
                return 101
        except websockets.InvalidStatus as exc:
            return exc.response.status_code

    assert asyncio.run(api_socket(EVIL)) == 403
    assert asyncio.run(api_socket(f"http://127.0.0.1:{api_port}")) == 101


def test_the_real_server_with_a_token_file(serve, tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    token_file.chmod(0o600)
    s = serve("--token-file", str(token_file), "--no-gui")
    cmdline = Path(f"/proc/{s.proc.pid}/cmdline").read_bytes() if os.path.exists("/proc") else b""
    assert TOKEN.encode() not in cmdline
    with httpx.Client(base_url=s.api, timeout=30) as c:
        assert c.get("/api/health").status_code == 200
        assert c.get("/api/subjects").status_code == 401
        assert c.post("/api/enable").status_code == 401
        assert c.get("/api/state", headers={"authorization": f"Bearer {TOKEN}"}).json()[
            "mode"] == "running"  # fmt: skip
        r = c.post("/api/login", json={"token": TOKEN})
        assert r.status_code == 204
        assert c.get("/api/subjects").status_code == 200  # with the session cookie


def test_serve_refuses_bad_access_options(tmp_path: Path, monkeypatch, capsys) -> None:
    from app.cli import main

    monkeypatch.delenv("EXOASSIST_TOKEN", raising=False)
    data = tmp_path / "d"
    base = ["serve", "--no-gui", "--data-dir", str(data)]
    assert main([*base, "--allowed-host", "evil.example/x"]) == 2
    assert "not a host name" in capsys.readouterr().err
    assert main([*base, "--token-file", str(tmp_path / "missing")]) == 2
    assert "--token-file" in capsys.readouterr().err
    (tmp_path / "short").write_text("abc\n")
    assert main([*base, "--token-file", str(tmp_path / "short")]) == 2
    assert "at least 16" in capsys.readouterr().err
    # the dashboard beyond loopback needs the token as much as the API
    assert main(["serve", "--gui-host", "0.0.0.0", "--data-dir", str(data)]) == 2
    assert "needs a token" in capsys.readouterr().err
    assert not data.exists()  # refused before anything started


def test_the_dashboard_never_redirects_to_another_server(dashboard_on) -> None:
    # `/\evil.example` and `//evil.example` as a Location are another host to a browser
    import socket

    policy = TrustPolicy.for_bind("127.0.0.1", token=TOKEN)
    for d in (dashboard_on(), dashboard_on(policy)):
        for path in ("/\\evil.example?x=1", "//evil.example?x=1", f"//evil.example?token={TOKEN}"):
            with socket.create_connection(("127.0.0.1", d.port), timeout=10) as s:
                s.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{d.port}\r\n\r\n".encode())
                head = s.recv(4096).decode("latin-1")
            location = [ln for ln in head.split("\r\n") if ln.lower().startswith("location:")]
            for line in location:  # a redirect (the unknown parameter), or none (404)
                target = line.split(":", 1)[1].strip()
                assert target.startswith("/") and target[1:2] not in ("/", "\\"), (path, target)
            assert location or " 404 " in head.split("\r\n")[0], head


def test_a_session_cookie_does_not_mint_another_without_the_token(dashboard_on) -> None:
    # with a session cookie any ?token= passed the check, and a page asked with one got
    # a new session: a copied cookie then outlived the logout of the one it was copied from
    policy = TrustPolicy.for_bind("127.0.0.1", token=TOKEN)
    d = dashboard_on(policy)
    sid = policy.sessions.new()
    r = httpx.get(f"http://127.0.0.1:{d.port}/?token=anything", timeout=10,
                  headers={"cookie": f"exoassist_session={sid}"})  # fmt: skip
    assert "set-cookie" not in r.headers, r.headers
    assert len(policy.sessions._expiry) == 1


@pytest.mark.parametrize(
    "other", ['prefs={"theme":"dark"}', "x=a b", "x=ü", 'x="unterminated', "flag"]
)
def test_another_applications_cookie_does_not_hide_the_session(other: str) -> None:
    # http.cookies gave up on the whole header for one cookie that is not RFC-clean (any
    # program on this host, any port, may set one): the login went round in circles
    from app.security import session_cookie

    assert session_cookie(f"{other}; exoassist_session=abc") == "abc"
    assert session_cookie(f"exoassist_session=abc; {other}") == "abc"
    assert session_cookie(other) is None


def test_the_dashboard_closes_a_socket_that_sends_a_huge_message(dashboard_on) -> None:
    # viser took messages up to 50 MiB: one of 5 MB stalled the web side past the
    # control side's watchdog. A GUI update is a few hundred bytes
    from app.dashboard_guard import MAX_MESSAGE

    d = dashboard_on()

    async def go() -> int | None:
        async with websockets.connect(
            f"ws://127.0.0.1:{d.port}/",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            origin=f"http://127.0.0.1:{d.port}",  # type: ignore[arg-type]
            open_timeout=10,
        ) as ws:
            await asyncio.wait_for(ws.recv(), 30)
            await ws.send(b"\x90" * (MAX_MESSAGE + 1))
            try:
                while True:
                    await asyncio.wait_for(ws.recv(), 30)
            except websockets.ConnectionClosed as exc:
                return exc.rcvd.code if exc.rcvd else None

    assert asyncio.run(go()) == 1009  # message too big


def test_the_emergency_stop_needs_no_session_but_stays_ours(guarded: TestClient, sim_loop) -> None:
    # a page whose session ended (a logout in another tab, 12 hours, a restart of serve)
    # went to the login page when its EMERGENCY STOP was pressed, and the device ran on.
    # The stop only takes torque away; no other site's page may press it
    own = {"origin": "http://exo.lan:8000"}
    assert guarded.post("/api/estop", headers={"origin": EVIL}).status_code == 403
    assert sim_loop.snapshot()["mode"] != "estop"
    r = guarded.post("/api/estop", headers=own)
    assert r.status_code == 200, r.text
    assert sim_loop.snapshot()["mode"] == "estop"
    assert guarded.post("/api/enable", headers=own).status_code == 401  # the way back: not open


def test_a_logout_closes_the_sockets_its_session_opened(guarded: TestClient, dashboard_on) -> None:
    # an open dashboard kept every control of the device after its browser logged out,
    # and the stream the subjects' telemetry
    origin = {"origin": "http://exo.lan:8000"}
    assert guarded.post("/api/login", json={"token": TOKEN}, headers=origin).status_code == 204
    sid = guarded.cookies["exoassist_session"]
    policy: TrustPolicy = guarded.app.state.trust  # type: ignore[attr-defined]
    # the dashboard on its own port, sharing the API's sessions (as serve builds them)
    d = dashboard_on(dataclasses.replace(policy, hosts=frozenset({"127.0.0.1"})))
    own = f"http://127.0.0.1:{d.port}"
    closed: dict[str, int | None] = {}

    async def dashboard_socket(opened: threading.Event) -> None:
        async with websockets.connect(
            f"ws://127.0.0.1:{d.port}/",
            subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            origin=own,  # type: ignore[arg-type]
            additional_headers={"Cookie": f"exoassist_session={sid}"},
            open_timeout=10,
        ) as ws:
            await asyncio.wait_for(ws.recv(), 30)
            opened.set()
            try:
                while True:
                    await asyncio.wait_for(ws.recv(), 30)
            except websockets.ConnectionClosed as exc:
                closed["dashboard"] = exc.rcvd.code if exc.rcvd else None

    opened = threading.Event()
    t = threading.Thread(target=lambda: asyncio.run(dashboard_socket(opened)))
    t.start()
    assert opened.wait(60)
    with guarded.websocket_connect("ws://exo.lan:8000/api/stream", headers=origin) as ws:
        assert "frames" in ws.receive_json()
        assert guarded.post("/api/logout", headers=origin).status_code == 204
        with pytest.raises(WebSocketDisconnect) as stream_end:
            for _ in range(400):  # 20 s of telemetry at most
                ws.receive_json()
    assert stream_end.value.code == 1008
    t.join(30)
    assert closed.get("dashboard") == 1008
