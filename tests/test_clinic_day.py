"""A clinic day, end to end, through real processes (issue 8, "What to deliver").

`exoassist serve` on a temporary data dir, driven by HTTP (httpx), by the dashboard's
socket (Debian's Chromium moving a viser slider) and by the pages in Chromium:

1. add a subject;
2. tune through the dashboard (the K_A slider) and through the API (PATCH /api/params),
   each read back from the other side;
3. save a preset, change the gains, load (apply) the preset: the gains come back;
4. record a trial and stop it: a summary and a CSV;
5. stop the server with Ctrl-C (130) and start it again on the same data dir: the
   trial, its summary, its CSV and the preset are all still there, and the preset loads;
6. e-stop (zero torque in every leg) and enable (running again);
7. kill the control process (SIGKILL): /api/health says why (503), the pages show the
   red banner with the reason; the page's restart button brings it back;
8. record again, and see both trials listed with the first one intact.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.conftest import ServeProcess, control_child_pid, start_serve, wait_for

pytestmark = [pytest.mark.browser, pytest.mark.slow]
sync_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
TIMEOUT_MS = 60_000
SLOW = 60.0  # seconds for anything asynchronous: the shared 2-core machine is loaded
K_A_STEP = 0.05  # the K_A slider's step (app/dashboard.py)

if not Path(CHROMIUM).exists():
    pytest.skip("Debian's chromium is not installed (bash .ci/setup)", allow_module_level=True)


@pytest.fixture
def browser() -> Iterator[Any]:
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            yield b
        finally:
            b.close()


def _open(browser: Any, url: str) -> Any:
    page = browser.new_page(viewport={"width": 1920, "height": 1080})
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(url)
    return page


def _control(page: Any, label: str) -> Any:
    """The input a viser label belongs to (`<label for=id>`)."""
    lab = page.locator("label", has_text=label).first
    lab.wait_for()
    return page.locator(f"[id='{lab.get_attribute('for')}']")


def _client(server: ServeProcess) -> httpx.Client:
    # no Origin header: to the server, a script (app/security.py); bodies are JSON
    return httpx.Client(base_url=server.api, timeout=60)


def _ok(r: httpx.Response, code: int = 200) -> Any:
    assert r.status_code == code, (r.request.method, r.request.url, r.status_code, r.text)
    return r.json()


def _params(api: httpx.Client) -> dict[str, Any]:
    return _ok(api.get("/api/params"))


def _record(api: httpx.Client, sid: int, preset_id: int | None, seconds: float) -> dict:
    """Start a trial, let the loop run `seconds` of its own time, stop it."""
    body: dict[str, Any] = {"subject_id": sid, "notes": "clinic day"}
    if preset_id is not None:
        body["preset_id"] = preset_id
    rec = _ok(api.post("/api/recordings", json=body), 201)
    assert rec["status"] == "recording" and rec["subject_id"] == sid
    assert _ok(api.get("/api/state"))["recording"] == f"trial-{rec['id']:04d}.csv"
    t0 = _ok(api.get("/api/state"))["t"]
    wait_for(lambda: _ok(api.get("/api/state"))["t"] > t0 + seconds, timeout=SLOW)
    done = _ok(api.post(f"/api/recordings/{rec['id']}/stop", json={}))
    assert done["status"] == "done" and done["reason"] is None, done
    assert done["summary"] is not None and done["summary"]["duration_s"] > seconds - 0.5
    assert _ok(api.get("/api/state"))["recording"] is None
    return done


def test_a_clinic_day(browser: Any, tmp_path: Path) -> None:
    data = tmp_path / "data"
    servers: list[ServeProcess] = []

    def serve() -> ServeProcess:
        s = start_serve(data)
        servers.append(s)
        assert s.gui, s.output
        assert "Traceback" not in s.output, s.output
        return s

    try:
        _day(browser, serve, data)
    finally:
        for s in servers:
            s.stop()


def _day(browser: Any, serve: Any, data: Path) -> None:
    # ---- morning: the first server ---------------------------------------------------
    first = serve()
    with _client(first) as api:
        # 1. a subject
        subject = _ok(api.post("/api/subjects", json={"name": "Ada", "notes": "day 1"}), 201)
        sid = subject["id"]
        assert [(s["id"], s["name"]) for s in _ok(api.get("/api/subjects"))] == [(sid, "Ada")]

        # 2a. tune through the dashboard: six steps of the K_A slider in Chromium
        dash = _open(browser, first.gui)
        thumb = _control(dash, "K_A (Nm/rad)").get_by_role("slider")
        k_a0 = _params(api)["assistance"]["k_a"]
        wait_for(lambda: float(thumb.get_attribute("aria-valuenow")) == pytest.approx(k_a0))
        thumb.focus()
        for _ in range(6):
            thumb.press("ArrowRight")
        k_a_gui = round(k_a0 + 6 * K_A_STEP, 6)
        wait_for(lambda: abs(_params(api)["assistance"]["k_a"] - k_a_gui) < 1e-9, timeout=SLOW)
        changes = _ok(api.get("/api/changes"))
        assert any(
            c["key"] == "assistance.k_a" and c["source"] == "gui"
            and c["new"] == pytest.approx(k_a_gui)
            for c in changes
        ), changes  # fmt: skip

        # 2b. tune through the API: the value in effect, and the dashboard shows it
        tuned = {"k_a": 2.25, "horizon": 0.12}
        patched = _ok(api.patch("/api/params", json={"assistance": tuned}))
        assert patched["assistance"]["k_a"] == 2.25 and patched["assistance"]["horizon"] == 0.12
        assert _params(api)["assistance"]["k_a"] == 2.25
        wait_for(lambda: thumb.get_attribute("aria-valuenow") == "2.25", timeout=SLOW)
        horizon = _control(dash, "Look-ahead Δt (ms)").get_by_role("slider")
        wait_for(lambda: float(horizon.get_attribute("aria-valuenow")) == 120.0, timeout=SLOW)
        dash.close()

        # 3. save the gains as a preset, move away from them, load the preset
        preset = _ok(api.post(f"/api/subjects/{sid}/presets", json={"name": "day-1"}), 201)
        pid = preset["id"]
        assert preset["params"]["assistance"]["k_a"] == 2.25
        assert preset["params"]["assistance"]["horizon"] == 0.12
        _ok(api.patch("/api/params", json={"assistance": {"k_a": 0.5, "horizon": 0.05}}))
        assert _params(api)["assistance"]["k_a"] == 0.5
        applied = _ok(api.post(f"/api/presets/{pid}/apply", json={}))
        assert applied["assistance"]["k_a"] == 2.25 and applied["assistance"]["horizon"] == 0.12
        assert _params(api)["assistance"]["k_a"] == 2.25
        sources = {c["source"] for c in _ok(api.get("/api/changes"))}
        assert f"preset:{pid}" in sources, sources

        # 4. a trial with the preset, stopped after a few seconds of walking
        trial1 = _record(api, sid, pid, seconds=3.0)
        assert trial1["preset_id"] == pid
        csv1 = api.get(f"/api/recordings/{trial1['id']}/data.csv")
        assert csv1.status_code == 200 and csv1.text.startswith("t,q_right,")
        assert len(csv1.text.splitlines()) > 500  # 3 s at 500 Hz, minus nothing
        assert (data / "recordings" / trial1["files"]["csv"]).read_bytes() == csv1.content

    # 5. Ctrl-C, and the server of the afternoon on the same data dir
    assert first.stop() == 128 + signal.SIGINT, first.output
    assert "drives disabled" in first.output, first.output
    second = serve()
    with _client(second) as api:
        listed = _ok(api.get("/api/recordings"))
        assert [(t["id"], t["status"]) for t in listed] == [(trial1["id"], "done")]
        again = _ok(api.get(f"/api/recordings/{trial1['id']}"))
        assert again["summary"] == trial1["summary"] and again["summary"] is not None
        assert api.get(f"/api/recordings/{trial1['id']}/data.csv").content == csv1.content
        presets = _ok(api.get(f"/api/subjects/{sid}/presets"))
        assert [(p["id"], p["name"]) for p in presets] == [(pid, "day-1")]
        assert presets[0]["params"]["assistance"]["k_a"] == 2.25
        # a new process starts from the config: the preset brings the day's gains back
        _ok(api.post(f"/api/presets/{pid}/apply", json={}))
        assert _params(api)["assistance"]["k_a"] == 2.25
        assert _params(api)["assistance"]["horizon"] == 0.12

        # 6. e-stop: zero torque on both legs, assistance off; then enable
        ack = _ok(api.post("/api/estop", json={}))
        assert ack["mode"] == "estop", ack
        state = _ok(api.get("/api/state"))
        assert state["mode"] == "estop"
        assert {leg: v["tau"] for leg, v in state["legs"].items()} == {"right": 0.0, "left": 0.0}
        t_stop = state["t"]
        state = wait_for(lambda: (s := _ok(api.get("/api/state")))["t"] > t_stop + 0.5 and s)
        assert state["mode"] == "estop"  # latched
        assert all(v["tau"] == 0.0 and not v["assist"] for v in state["legs"].values()), state
        r = api.post("/api/enable", json={})
        assert r.status_code == 200, f"enable refused after a plain e-stop: {r.text}"
        assert r.json()["mode"] == "running"
        assert _ok(api.get("/api/state"))["mode"] == "running"

        # 7. the control process dies; the pages say so in red; their button restarts it
        page = _open(browser, second.api + "/static/trials.html")
        mode = page.locator("#mode")
        wait_for(lambda: mode.text_content() == "RUNNING", timeout=SLOW)
        banner = page.locator("#control-down")
        assert banner.is_hidden()
        os.kill(control_child_pid(second.proc.pid), signal.SIGKILL)
        health = wait_for(lambda: (h := api.get("/api/health")).status_code == 503 and h)
        reason = health.json()["detail"]
        assert "killed by SIGKILL" in reason, reason
        state = api.get("/api/state")
        assert state.status_code == 503 and "killed by SIGKILL" in state.json()["detail"]
        banner.wait_for(state="visible")
        assert "CONTROL PROCESS STOPPED" in banner.inner_text()
        assert "killed by SIGKILL" in banner.inner_text()
        assert mode.text_content() == "CONTROL DOWN"
        # the dashboard (Live opens it in a tab of its own) says it too
        dash = _open(browser, second.gui)
        dash.get_by_text("CONTROL PROCESS STOPPED").first.wait_for()
        dash.close()
        assert api.get("/api/health").status_code == 503  # no restart by itself
        banner.locator("#restart").click()
        wait_for(lambda: api.get("/api/health").status_code == 200, timeout=SLOW)
        banner.wait_for(state="hidden")
        wait_for(lambda: mode.text_content() == "RUNNING", timeout=SLOW)
        page.locator("#message", has_text="Control process restarted").wait_for()
        assert _ok(api.get("/api/state"))["mode"] == "running"
        params = _params(api)
        assert not params["assistance"]["right"] and not params["assistance"]["left"]
        page.close()

        # 8. record again; both trials listed, the first one as it was
        trial2 = _record(api, sid, None, seconds=2.0)
        assert trial2["id"] != trial1["id"]
        listed = {t["id"]: t for t in _ok(api.get("/api/recordings"))}
        assert set(listed) == {trial1["id"], trial2["id"]}
        assert listed[trial1["id"]]["status"] == "done"
        assert listed[trial2["id"]]["status"] == "done"
        assert listed[trial1["id"]]["summary"] == trial1["summary"]
        assert api.get(f"/api/recordings/{trial1['id']}/data.csv").content == csv1.content
        csv2 = api.get(f"/api/recordings/{trial2['id']}/data.csv")
        assert csv2.status_code == 200 and csv2.text.startswith("t,q_right,")
        assert csv2.content != csv1.content

    assert second.stop() == 128 + signal.SIGINT, second.output
    assert "drives disabled" in second.output, second.output
