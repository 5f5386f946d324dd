"""The dashboard's Optimise panel in a real browser (Debian's Chromium via Playwright) on
`exoassist serve`: start a search from the panel, see it in the API, abort it from the
panel, and the starting gains are back."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.conftest import ServeProcess, start_serve, wait_for

pytestmark = pytest.mark.browser
sync_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking"]

if not Path(CHROMIUM).exists():
    pytest.skip("Debian's chromium is not installed (bash .ci/setup)", allow_module_level=True)


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ServeProcess]:
    s = start_serve(tmp_path / "data")
    yield s
    assert s.stop() == 128 + signal.SIGINT, s.output


def test_the_optimise_panel_starts_and_aborts_a_search(server: ServeProcess) -> None:
    with httpx.Client(base_url=server.api, timeout=30) as api, sync_api.sync_playwright() as p:
        start = api.get("/api/params").json()["assistance"]
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        page = browser.new_page(viewport={"width": 1920, "height": 1080})
        page.set_default_timeout(60_000)
        page.goto(server.gui)
        page.get_by_text("Optimise", exact=True).first.click()  # the folder opens
        page.get_by_text("Finds the gains that make walking easiest").wait_for()
        page.get_by_text("Cost of each round").wait_for()
        refused = page.locator(".mantine-Notification-root", has_text="Not done")
        status: object = None
        for _ in range(3):
            # the search needs the drives running and the assistance on; a loaded machine
            # can trip a fault (or the web side's watchdog switch the assistance off)
            # between these calls and the click: then the panel says so, and we try again
            state = api.get("/api/state").json()
            if state["mode"] != "running":
                assert api.post("/api/enable").status_code == 200, state["faults"]
            for leg in ("right", "left"):
                r = api.put(f"/api/legs/{leg}/assist", json={"enabled": True})
                assert r.status_code == 200, r.text
            seen = refused.count()
            page.get_by_role("button", name="Start search").click()
            # the first start imports the GP sampler's torch: seconds on a loaded machine
            status = wait_for(
                lambda seen=seen: (
                    ((s := api.get("/api/optimise").json())["active"] and s)
                    or refused.count() > seen
                ),
                timeout=60.0,
            )
            if isinstance(status, dict):
                break
        assert isinstance(status, dict), refused.last.inner_text()
        # the panel's box: the default ranges of K_A and Δt, in SI
        assert set(status["box"]) == {"assistance.k_a", "assistance.horizon"}
        assert status["cost"] == "interaction"
        page.get_by_text("Waiting for the gait to be recognised").wait_for()
        page.get_by_role("button", name="Abort search").click()
        s = wait_for(lambda: (s := api.get("/api/optimise").json())["phase"] == "stopped" and s)
        assert s["stopped"] == "aborted by the clinician" and not s["active"]
        page.get_by_text("Stopped.").wait_for()
        page.get_by_role("button", name="Start search").wait_for()
        now = api.get("/api/params").json()["assistance"]
        assert (now["k_a"], now["horizon"]) == (start["k_a"], start["horizon"])
        browser.close()
