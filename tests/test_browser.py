"""A real browser (Debian's Chromium through Playwright) on `exoassist serve`.

The dashboard: move the K_A slider, switch the left leg's assistance off, press the
emergency stop (button and Esc), and read each effect back from the API; a change made
through the API shows up in every open browser. The pages: add a subject, save a preset,
record a trial and see its session summary.

The layout at a laptop's 1280x800 and at 1920x1080: the key controls on screen without
scrolling, the plots clear of the 3D view.

Set EXOASSIST_UPDATE_SCREENSHOT=1 to refresh docs/dashboard*.png from this run.
"""

from __future__ import annotations

import contextlib
import http.server
import os
import re
import shutil
import signal
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.conftest import ServeProcess, start_serve, wait_for

pytestmark = pytest.mark.browser
sync_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_MS = 60_000

if not Path(CHROMIUM).exists():
    pytest.skip("Debian's chromium is not installed (bash .ci/setup)", allow_module_level=True)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServeProcess]:
    s = start_serve(tmp_path_factory.mktemp("browser") / "data")
    yield s
    assert s.stop() == 128 + signal.SIGINT, s.output  # Ctrl-C: 130, as a shell reports it
    assert "drives disabled" in s.output


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


@pytest.fixture
def api(server: ServeProcess) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.api, timeout=30) as c:
        yield c


def _open(browser, url: str, width: int = 1920, height: int = 1080):
    page = browser.new_page(viewport={"width": width, "height": height})
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(url)
    return page


def _control(page, label: str):
    """The input a viser label belongs to (`<label for=id>`)."""
    lab = page.locator("label", has_text=label).first
    lab.wait_for()
    return page.locator(f"[id='{lab.get_attribute('for')}']")


def _text_input(page, label: str):
    """A viser text field: the input in the same row as its label."""
    lab = page.locator("label", has_text=label).first
    lab.wait_for()
    return lab.locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input")


def test_dashboard_controls_reach_the_controller(browser, server: ServeProcess, api, tmp_path):
    assert server.gui, server.output
    page = _open(browser, server.gui)
    thumb = _control(page, "Assistance gain K_A (Nm/rad)").get_by_role("slider")
    k_a0 = api.get("/api/params").json()["assistance"]["k_a"]
    assert float(thumb.get_attribute("aria-valuenow")) == pytest.approx(k_a0)

    # move the K_A slider six steps of 0.05 Nm/rad
    thumb.focus()
    for _ in range(6):
        thumb.press("ArrowRight")
    target = k_a0 + 6 * 0.05
    wait_for(lambda: abs(api.get("/api/params").json()["assistance"]["k_a"] - target) < 1e-9)
    changes = api.get("/api/changes").json()
    assert any(c["key"] == "assistance.k_a" and c["source"] == "gui" for c in changes)

    # the left leg's assistance off
    left = _control(page, "Assistance left leg")
    wait_for(left.is_checked)  # its state arrives with the dashboard's first sync
    left.uncheck()
    wait_for(lambda: api.get("/api/params").json()["assistance"]["left"] is False)
    wait_for(lambda: api.get("/api/state").json()["legs"]["left"]["assist"] is False)
    assert api.get("/api/state").json()["legs"]["right"]["assist"] is True

    # a change through the API shows in this browser and in a second one
    assert api.patch("/api/params", json={"assistance": {"k_a": 2.0}}).status_code == 200
    wait_for(lambda: thumb.get_attribute("aria-valuenow") == "2", timeout=20)
    other = _open(browser, server.gui)
    other_thumb = _control(other, "Assistance gain K_A (Nm/rad)").get_by_role("slider")
    wait_for(lambda: other_thumb.get_attribute("aria-valuenow") == "2", timeout=20)
    assert not _control(other, "Assistance left leg").is_checked()
    other.close()

    page.wait_for_timeout(3000)  # let the plots fill their window
    _dismiss_webgl_notice(page)
    shot = tmp_path / "dashboard.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 50_000
    if os.environ.get("EXOASSIST_UPDATE_SCREENSHOT"):
        shutil.copy(shot, ROOT / "docs" / "dashboard.png")

    # the emergency stop button
    page.get_by_role("button", name="EMERGENCY STOP").click()
    wait_for(lambda: api.get("/api/state").json()["mode"] == "estop")
    state = api.get("/api/state").json()
    assert all(state["legs"][leg]["tau"] == 0.0 for leg in ("right", "left"))
    banner = page.get_by_text("EMERGENCY STOP: zero torque")
    banner.wait_for()
    wait_for(lambda: api.get("/api/params").json()["assistance"]["right"] is False)
    assert any(c["key"] == "estop" and c["source"] == "gui" for c in api.get("/api/changes").json())

    # enable from the dashboard, then the Esc hotkey stops again
    page.get_by_role("button", name="Enable drives").click()
    wait_for(lambda: api.get("/api/state").json()["mode"] == "running")
    banner.wait_for(state="hidden")
    # while running there is nothing to enable: the button goes
    page.get_by_role("button", name="Enable drives").wait_for(state="hidden")
    page.locator("body").click(position={"x": 1000, "y": 500})  # focus the page, not an input
    page.keyboard.press("Escape")
    wait_for(lambda: api.get("/api/state").json()["mode"] == "estop")
    assert api.post("/api/enable").status_code == 200
    page.close()


def _dismiss_webgl_notice(page) -> None:
    notice = page.locator(".mantine-Notification-root", has_text="WebGL")  # headless only
    if notice.count():
        notice.locator("button").first.click()


def _on_screen(page, locator, width: int, height: int) -> dict[str, float]:
    """The element's box, asserted to lie inside the viewport as loaded (no scrolling)."""
    locator.wait_for()
    box = locator.bounding_box()
    assert box is not None
    assert page.evaluate("() => [window.scrollX, window.scrollY]") == [0, 0]
    assert box["x"] >= 0 and box["x"] + box["width"] <= width, box
    assert box["y"] >= 0 and box["y"] + box["height"] <= height, box
    return box


@pytest.mark.parametrize("width, height", [(1280, 800), (1920, 1080)])
def test_dashboard_layout(browser, server: ServeProcess, api, width: int, height: int, tmp_path):
    assert server.gui, server.output
    if api.get("/api/state").json()["mode"] != "running":
        assert api.post("/api/enable").status_code == 200
    page = _open(browser, server.gui, width, height)
    page.get_by_text("Cadence").first.wait_for()
    # the key controls stay on screen with a fault banner and "Enable drives" too (on a
    # loaded machine the simulated drives may report a late-SYNC EMCY): measured as found
    page.wait_for_timeout(3000)  # let the plots fill their window
    _dismiss_webgl_notice(page)

    estop = _on_screen(page, page.get_by_role("button", name="EMERGENCY STOP"), width, height)
    _on_screen(page, page.locator("label", has_text="Assistance gain K_A"), width, height)
    _on_screen(page, page.locator("label", has_text="Assistance right leg"), width, height)
    _on_screen(page, page.locator("label", has_text="Assistance left leg"), width, height)
    _on_screen(page, page.get_by_role("button", name="Start recording"), width, height)
    right = _on_screen(page, page.get_by_role("tab", name="Right leg"), width, height)
    _on_screen(page, page.get_by_role("tab", name="Left leg"), width, height)
    _on_screen(page, page.get_by_role("tab", name="Session"), width, height)
    # the plot panel starts well right of the control panel: the 3D view between stays
    assert right["x"] - (estop["x"] + estop["width"]) >= 300, (estop, right)
    # "Enable drives" only where it leads somewhere: out of a fault or an e-stop (compared
    # again until they agree: on a loaded machine the mode may change in between)
    enable = page.get_by_role("button", name="Enable drives")
    wait_for(
        lambda: enable.is_visible() == (api.get("/api/state").json()["mode"] in ("fault", "estop"))
    )
    # the legends carry names only (no `--` where a live value would go)
    legends = page.locator(".u-legend").all_inner_texts()
    assert legends and not any("--" in text for text in legends), legends

    shot = tmp_path / f"dashboard-{width}x{height}.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 50_000
    if os.environ.get("EXOASSIST_UPDATE_SCREENSHOT"):
        shutil.copy(shot, ROOT / "docs" / shot.name)
    page.close()


def test_the_live_page_shows_live_data(browser, server: ServeProcess):
    """Live opens the dashboard in its tab, which shows a hip angle from the telemetry
    (how long it takes: bench/bench_first_data.py; here only that it comes)."""
    page = _open(browser, server.api + "/")
    page.wait_for_url(server.gui.rstrip("/") + "/**")
    page.get_by_text(re.compile(r"Hip angle\s+-?\d+\.\d°")).first.wait_for()
    # the device's smoothness per leg, in words, once a window of commands is in
    page.get_by_text(re.compile(r"Right (smooth|vibrating)")).wait_for()
    page.go_back()  # Back leads to the pages, which stay there
    page.get_by_role("link", name="Open the live dashboard").wait_for()
    page.wait_for_timeout(1000)
    assert page.url.startswith(server.api)
    page.close()


@contextlib.contextmanager
def _hostile_site(html: str) -> Iterator[tuple[str, list[int]]]:
    """Another site the clinic's browser opens (its own port: another origin), serving
    `html` at "/"; and a TCP listener beside it that counts every connection made to it
    (a server of the attacker's). Yields (the page's URL, the listener's [port, count])."""
    body = html.encode()

    class Page(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/html; charset=utf-8")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: object) -> None:
            pass

    site = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(0.2)
    seen = [listener.getsockname()[1], 0]
    stop = threading.Event()

    def count() -> None:
        while not stop.is_set():
            try:
                conn, _ = listener.accept()
            except TimeoutError:
                continue
            seen[1] += 1
            conn.close()

    threads = [threading.Thread(target=site.serve_forever, daemon=True),
               threading.Thread(target=count, daemon=True)]  # fmt: skip
    for t in threads:
        t.start()
    try:
        yield f"http://127.0.0.1:{site.server_address[1]}/", seen
    finally:
        stop.set()
        site.shutdown()
        site.server_close()
        for t in threads:
            t.join(5)
        listener.close()


def test_a_hostile_page_can_neither_frame_nor_redirect_the_controls(
    browser, server: ServeProcess, api
):
    """Another site frames the pages with control buttons (to put its own button over
    Enable) and opens the dashboard with ?websocket= naming its own server (whose panels
    viser would render as HTML, scripts included, in the dashboard's origin)."""
    api.post("/api/estop")
    wait_for(lambda: api.get("/api/state").json()["mode"] == "estop")
    frames = (
        f'<iframe src="{server.api}/static/subjects.html"></iframe>'
        f'<iframe src="{server.gui}/"></iframe>'
    )
    with _hostile_site(f"<!doctype html><title>hostile</title>{frames}") as (url, seen):
        page = _open(browser, url)
        page.wait_for_timeout(3000)
        # a frame the browser refused to load shows its error page, never the controls
        loaded = [f.url for f in page.frames[1:]]
        assert len(loaded) == 2 and not any(
            u.startswith((server.api, server.gui)) for u in loaded
        ), loaded
        page.close()
        port = seen[0]
        page = _open(browser, f"{server.gui}/?websocket=ws://127.0.0.1:{port}/")
        _control(page, "Assistance gain K_A (Nm/rad)").wait_for()  # the real dashboard
        assert page.url.rstrip("/") == server.gui.rstrip("/")
        page.wait_for_timeout(2000)
        assert seen[1] == 0  # it never connected to the attacker's server
        page.close()
    assert api.get("/api/state").json()["mode"] == "estop"
    assert api.post("/api/enable").status_code == 200  # as the other tests find it


def _torque_limit_box(page):
    """The dashboard's "Torque limit" value box: the text input in its label's row."""
    page.get_by_text("Advanced gains").click()
    lab = page.locator("label", has_text="Torque limit (Nm)").first
    lab.wait_for()
    row = "xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input[@type='text']"
    return lab.locator(row).first


def _clear(box) -> None:
    box.click()
    box.press("Control+a")
    box.press("Delete")


def test_a_value_typed_digit_by_digit_is_applied_whole(browser, server: ServeProcess, api):
    """The browser sends a box's value at every keystroke: typing 1999 into "Torque
    limit" passed through 1 (1 Nm, the highest allowed) on its way to a refusal, and the
    1 stayed in effect while the dashboard said "not applied"."""
    before = api.get("/api/params").json()["control"]["torque_limit"]
    page = _open(browser, server.gui)
    box = _torque_limit_box(page)
    seen = len(api.get("/api/changes").json())
    _clear(box)
    box.press_sequentially("1999", delay=150)
    box.press("Enter")
    page.locator(".mantine-Notification-root", has_text="not applied").first.wait_for()
    page.wait_for_timeout(1500)
    changes = api.get("/api/changes").json()[: len(api.get("/api/changes").json()) - seen]
    assert not [c for c in changes if c["key"] == "control.torque_limit"], changes
    assert api.get("/api/params").json()["control"]["torque_limit"] == before
    # the same left with Tab: the box clamps 1999 to its highest value, 1 Nm, and sends
    # that; it was applied without a word. It is the typed value, refused
    notes = page.locator(".mantine-Notification-root", has_text="not applied").count()
    seen = len(api.get("/api/changes").json())
    _clear(box)
    box.press_sequentially("1999", delay=150)
    box.press("Tab")
    wait_for(lambda: page.locator(".mantine-Notification-root",
                                  has_text="not applied").count() > notes, timeout=10)  # fmt: skip
    page.wait_for_timeout(1500)
    every = api.get("/api/changes").json()  # newest first
    changes = every[: len(every) - seen]
    assert not [c for c in changes if c["key"] == "control.torque_limit"], changes
    assert api.get("/api/params").json()["control"]["torque_limit"] == before
    # a good value typed the same way is applied, once, as typed
    _clear(box)
    box.press_sequentially("0.25", delay=150)
    box.press("Enter")
    wait_for(lambda: api.get("/api/params").json()["control"]["torque_limit"] == 0.25)
    changes = api.get("/api/changes").json()
    typed = [c for c in changes if c["key"] == "control.torque_limit" and c["source"] == "gui"]
    assert [c["new"] for c in typed][:1] == [0.25]
    page.close()
    assert api.patch("/api/params", json={"control": {"torque_limit": before}}).status_code == 200


def test_a_stall_between_two_keystrokes_applies_no_first_digit(browser, server: ServeProcess, api):
    """A value applies once it has stood 0.6 s, timed by the server: a server that did
    not run between two keystrokes (a loaded machine) counted its stall as standing, and
    the 1 of 1999 was applied as 1 Nm, the highest torque limit."""
    before = api.get("/api/params").json()["control"]["torque_limit"]
    page = _open(browser, server.gui)
    box = _torque_limit_box(page)
    seen = len(api.get("/api/changes").json())
    _clear(box)
    box.press_sequentially("1")
    page.wait_for_timeout(100)  # the 1 has reached the server
    os.kill(server.proc.pid, signal.SIGSTOP)  # below safety.web_timeout_s: nothing trips
    try:  # typed on while the server does not run: queued until it does
        stopped = time.monotonic()
        box.press_sequentially("999", delay=100)
        time.sleep(max(0.0, 0.8 - (time.monotonic() - stopped)))
    finally:
        os.kill(server.proc.pid, signal.SIGCONT)
    box.press("Enter")
    page.locator(".mantine-Notification-root", has_text="not applied").first.wait_for()
    page.wait_for_timeout(1000)
    every = api.get("/api/changes").json()  # newest first
    applied = [(c["new"], c["source"], c["t"]) for c in every[: len(every) - seen]
               if c["key"] == "control.torque_limit"]  # fmt: skip
    assert not applied, applied
    assert api.get("/api/params").json()["control"]["torque_limit"] == before
    page.close()


def test_every_page_has_the_navigation_and_the_emergency_stop(browser, server: ServeProcess, api):
    """The header comes from one place (statusStrip in app.js): on every page the
    navigation marks that page, and the mode, Enable and the emergency stop work. (The
    Live page moves on to the dashboard's tab: test_the_live_page_shows_live_data.)"""
    labels = ["Live", "Subjects & presets", "Session", "Trials", "API"]
    for name, label in (("subjects.html", "Subjects & presets"), ("session.html", "Session"),
                        ("trials.html", "Trials")):  # fmt: skip
        page = _open(browser, f"{server.api}/static/{name}")
        page.locator("header nav a.here", has_text=label).wait_for()
        assert page.locator("header nav a").all_inner_texts() == labels
        page.locator("#mode.running").wait_for()
        page.locator("#estop").click()
        wait_for(lambda: api.get("/api/state").json()["mode"] == "estop")
        page.locator("#mode.estop").wait_for()
        page.locator("#enable").click()
        wait_for(lambda: api.get("/api/state").json()["mode"] == "running")
        page.close()


def test_pages_subjects_presets_trials(browser, server: ServeProcess, api):
    page = _open(browser, server.api + "/static/subjects.html")

    page.fill("#subject-name", "Grace")
    page.fill("#subject-notes", "trial 1")
    page.click("#add-subject button[type=submit]")
    page.locator("#subjects td", has_text="Grace").wait_for()
    subjects = api.get("/api/subjects").json()
    grace = next(s for s in subjects if s["name"] == "Grace")
    page.fill("#preset-name", "walk-1")
    page.click("#save-preset button[type=submit]")
    page.locator("#presets td", has_text="walk-1").wait_for()
    presets = api.get(f"/api/subjects/{grace['id']}/presets").json()
    assert [p["name"] for p in presets] == ["walk-1"]
    k_a = api.get("/api/params").json()["assistance"]["k_a"]
    assert presets[0]["params"]["assistance"]["k_a"] == k_a
    # a refused value is reported on the page and nothing is stored
    page.fill("#preset-name", "walk-1")
    page.click("#save-preset button[type=submit]")
    page.locator("#message.error", has_text="409").wait_for()
    assert len(api.get(f"/api/subjects/{grace['id']}/presets").json()) == 1

    page.goto(server.api + "/static/trials.html")
    page.locator(f"#rec-subject option[value='{grace['id']}']").wait_for(state="attached")
    page.select_option("#rec-subject", str(grace["id"]))
    page.click("#rec-start")
    rec = wait_for(lambda: [t for t in api.get("/api/recordings").json() if t["status"] ==
                            "recording"])[0]  # fmt: skip
    assert rec["subject_id"] == grace["id"]
    # the session view, large type, follows the trial being recorded
    session = _open(browser, server.api + "/static/session.html")
    session.locator("#session-title.live", has_text=f"Trial {rec['id']}").wait_for()
    session.locator(".summary.big td", has_text="Walking time").wait_for()
    page.get_by_text("Session summary (so far)").wait_for()
    page.wait_for_timeout(1000)
    page.locator("#rec-stop").click()
    page.get_by_text("Session summary", exact=True).wait_for()
    page.get_by_text("Walking time").wait_for()
    done = api.get(f"/api/recordings/{rec['id']}").json()
    assert done["status"] == "done" and done["summary"]["duration_s"] > 1.5
    # not per leg: cadence and symmetry in rows of their own, above the leg columns
    rows = page.locator(".summary tr").all_inner_texts()
    legs_at = next(k for k, r in enumerate(rows) if r.split() == ["Right", "Left"])
    assert any(r.startswith("Cadence") for r in rows[:legs_at]), rows
    assert any(r.startswith("Symmetry") for r in rows[:legs_at]), rows
    assert any(r.startswith("Hip range of motion") for r in rows[legs_at:]), rows
    assert any(r.startswith("Vibration") for r in rows[legs_at:]), rows
    session.locator("#session-title:not(.live)", has_text=f"Trial {rec['id']}").wait_for()
    shot = Path(os.environ.get("TMPDIR", "/tmp")) / "session-1920x1080.png"
    session.screenshot(path=str(shot))
    if os.environ.get("EXOASSIST_UPDATE_SCREENSHOT"):
        shutil.copy(shot, ROOT / "docs" / shot.name)
    session.close()
    # the report figure (app/report.py) appears once drawn: the page polls for it
    img = page.locator(".figure img")
    img.wait_for(timeout=90_000)
    wait_for(lambda: img.evaluate("i => i.complete && i.naturalWidth") > 200, timeout=30)
    page.locator(".downloads a", has_text="MCAP").wait_for()
    link = page.locator(".downloads a", has_text="CSV")
    href = link.get_attribute("href")
    csv = api.get(href)
    assert csv.status_code == 200 and csv.text.startswith("t,q_right,")
    page.close()


def test_dashboard_subject_preset_recording(browser, server: ServeProcess, api):
    page = _open(browser, server.gui)
    _text_input(page, "New subject").fill("Hedy")
    page.get_by_role("button", name="Add subject").click()
    hedy = wait_for(lambda: [s for s in api.get("/api/subjects").json() if s["name"] == "Hedy"])[0]
    page.get_by_text("Subject Hedy added").wait_for()

    _text_input(page, "Preset name").fill("dash-1")
    page.get_by_role("button", name="Save preset").click()
    presets = wait_for(lambda: api.get(f"/api/subjects/{hedy['id']}/presets").json())
    assert [p["name"] for p in presets] == ["dash-1"]
    assert presets[0]["params"]["assistance"] == api.get("/api/params").json()["assistance"]
    # names the API refuses, the dashboard refuses too, and says why (a preset name of
    # 20000 characters was stored; a long subject name failed without a word)
    _text_input(page, "Preset name").fill("p" * 101)
    page.get_by_role("button", name="Save preset").click()
    page.locator(".mantine-Notification-root", has_text="at most 100 characters").wait_for()
    _text_input(page, "New subject").fill("s" * 101)
    page.get_by_role("button", name="Add subject").click()
    page.locator(".mantine-Notification-root", has_text="at most 100 characters").nth(1).wait_for()
    assert [p["name"] for p in api.get(f"/api/subjects/{hedy['id']}/presets").json()] == ["dash-1"]
    assert not [s for s in api.get("/api/subjects").json() if s["name"].startswith("sss")]

    # change K_A through the API, then load the preset back from the dashboard
    saved_k_a = presets[0]["params"]["assistance"]["k_a"]
    api.patch("/api/params", json={"assistance": {"k_a": saved_k_a + 1.0}})
    page.get_by_role("button", name="Load preset").click()
    wait_for(lambda: api.get("/api/params").json()["assistance"]["k_a"] == saved_k_a)
    sources = {c["source"] for c in api.get("/api/changes").json()}
    assert f"gui:preset:{presets[0]['id']}" in sources

    page.get_by_role("button", name="Start recording").click()
    rec = wait_for(lambda: [t for t in api.get("/api/recordings").json() if t["status"] ==
                            "recording"])[0]  # fmt: skip
    assert rec["subject_id"] == hedy["id"] and rec["preset_id"] == presets[0]["id"]
    page.get_by_role("tab", name="Session").click()  # the summary so far
    page.get_by_text(f"Trial {rec['id']} (recording)").wait_for()
    page.get_by_text("Walking time").wait_for()
    page.get_by_role("button", name="Stop recording").click()
    wait_for(lambda: api.get(f"/api/recordings/{rec['id']}").json()["status"] == "done")
    page.get_by_text(f"Session summary, trial {rec['id']}").wait_for()
    page.close()


def test_login_then_pages_dashboard_and_preset_import(browser, tmp_path: Path):
    """With a token (as beyond loopback): a page sends the browser to the login page; after
    it, the pages, the preset import (a TOML file sent as JSON) and the dashboard on its
    own port (the same host's cookie) all work."""
    token = "browser-test-token-0123456789"
    (tmp_path / "token").write_text(token + "\n")
    s = start_serve(tmp_path / "data", "--token-file", str(tmp_path / "token"))
    try:
        bearer = {"Authorization": f"Bearer {token}"}
        with httpx.Client(base_url=s.api, timeout=30, headers=bearer) as api:
            sid = api.post("/api/subjects", json={"name": "Ida"}).json()["id"]
            page = _open(browser, s.api + "/static/subjects.html")
            page.wait_for_url("**/static/login.html?next=*")
            page.fill("#token", "wrong-token-wrong-token")
            page.click("button[type=submit]")
            page.locator("#message", has_text="401").wait_for()
            page.fill("#token", token)
            page.click("button[type=submit]")
            page.wait_for_url("**/static/subjects.html")
            page.locator("#subjects td", has_text="Ida").click()
            preset = tmp_path / "walk.toml"
            preset.write_text('[preset]\nname = "imported"\n[assistance]\nk_a = 1.7\n')
            page.set_input_files("#preset-file", str(preset))
            page.locator("#presets td", has_text="imported").wait_for()
            stored = api.get(f"/api/subjects/{sid}/presets").json()
            assert [(p["name"], p["params"]["assistance"]["k_a"]) for p in stored] == [
                ("imported", 1.7)
            ]
            # the dashboard (another port) takes the login cookie of this host
            page.goto(s.gui)
            _control(page, "Assistance gain K_A (Nm/rad)").wait_for()
            # a new browser opened on the dashboard with ?token=: the cookie, and a
            # redirect that takes the token out of the address bar (the 303 is never a
            # page of the history)
            fresh = _open(browser, f"{s.gui}/?token={token}")
            _control(fresh, "Assistance gain K_A (Nm/rad)").wait_for()
            assert token not in fresh.url and "token" not in fresh.url, fresh.url
            fresh.close()
            # a link to the login page that sends the user on to another site after it
            # ("/\t/evil.example": the URL parser drops the tab) goes to this site's "/"
            page.goto(s.api + "/static/login.html?next=%2F%09%2Fevil.example%2Fphish")
            page.fill("#token", token)
            page.click("button[type=submit]")
            page.wait_for_url(lambda u: "login.html" not in u)
            assert page.url.startswith("http://127.0.0.1:"), page.url
            page.close()
            # Log out in one tab: the session ends for every tab of this browser, and
            # the other tab's EMERGENCY STOP still stops the device
            ctx = browser.new_context(viewport={"width": 1280, "height": 800})
            one, other = ctx.new_page(), ctx.new_page()
            for tab in (one, other):
                tab.set_default_timeout(TIMEOUT_MS)
            # (the Live page, index.html, goes on to the dashboard: a page that stays)
            one.goto(s.api + "/static/login.html?next=%2Fstatic%2Fsubjects.html")
            one.fill("#token", token)
            one.click("button[type=submit]")
            one.wait_for_url(lambda u: "login.html" not in u)
            other.goto(s.api + "/static/subjects.html")
            other.wait_for_function(  # the status strip has read the state once
                "(m => m && m.textContent !== '…')(document.getElementById('mode'))"
            )
            one.locator("#logout").click()
            one.wait_for_url("**/static/login.html*")
            assert ctx.request.get(s.api + "/api/subjects").status == 401
            other.locator("#estop").click()
            wait_for(lambda: api.get("/api/state").json()["mode"] == "estop")
            other.wait_for_url("**/static/login.html?ended=1*")  # its next refresh
            other.locator("#ended").wait_for()  # "This browser's session has ended ..."
            ctx.close()
    finally:
        assert s.stop() == 128 + signal.SIGINT, s.output  # Ctrl-C: 130, as a shell reports it


def test_a_start_after_a_crash_tells_the_clinician_on_the_pages_and_the_dashboard(
    browser, tmp_path: Path
) -> None:
    data = tmp_path / "data"
    start_serve(data, "--no-gui").stop(signal.SIGKILL)
    again = start_serve(data)
    try:
        page = _open(browser, again.api + "/static/subjects.html")
        message = page.locator("#message")
        message.filter(has_text="Restarted after a crash").wait_for()
        assert "assistance started off on every leg" in message.inner_text()
        page.close()
        assert again.gui is not None
        dash = _open(browser, again.gui)
        dash.get_by_text("Restarted after a crash").first.wait_for()
        dash.get_by_text("did not stop cleanly").first.wait_for()
        dash.close()
    finally:
        again.stop()
