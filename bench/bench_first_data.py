"""From page load to the first live data, in Debian's Chromium (Playwright, headless).

Starts `exoassist serve` (simulator, --no-rt, the tests' 500 Hz settings unless --rate
says otherwise) and opens, in a fresh browser context each time:

  dashboard    the dashboard's own URL (viser, its own port)
  live page    http://API/ (the pages' "Live"), which opens the dashboard in its tab
  iframe       the dashboard embedded in an iframe of a page of the API's origin, as the
               live page showed it before (for the comparison)

and prints, per try, the milestones from `page.goto` on: the page's `load` event, the
dashboard's page received, its socket opened and first message, its first control
rendered, and the first live value in the readout (a hip angle with a number:
telemetry has reached the browser), with the messages and bytes it received. Then the
median over the tries.

Usage: .venv/bin/python bench/bench_first_data.py [--tries 3] [--rate 500]
"""

from __future__ import annotations

import argparse
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
# the readout's first line once a frame has arrived: "Hip angle 12.3°"
MODES = ("dashboard", "live page", "iframe")
FIRST_DATA = re.compile(r"Hip angle\s+-?\d+\.\d°")


def start_serve(data_dir: Path, rate: float) -> tuple[subprocess.Popen[str], str, str]:
    cmd = [
        sys.executable, "-m", "app.cli", "serve", "--port", "0", "--gui-port", "0",
        "--data-dir", str(data_dir), "--no-rt", "--set", f"control.rate_hz={rate}",
        "--set", "safety.overrun_streak=2000", "--set", "safety.web_timeout_s=1.0",
    ]  # fmt: skip
    proc = subprocess.Popen(
        cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    urls: dict[str, str] = {}
    ready = threading.Event()

    def reader() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            if m := re.search(r"API\s+(http://\S+)/api", line):
                urls["api"] = m.group(1)
            if m := re.search(r"dashboard\s+(http://\S+)", line):
                urls["gui"] = m.group(1)
            if "ready" in line:
                ready.set()
        ready.set()

    threading.Thread(target=reader, daemon=True).start()
    if not ready.wait(60) or "api" not in urls or "gui" not in urls:
        proc.kill()
        raise SystemExit("exoassist serve did not start")
    return proc, urls["api"], urls["gui"]


def one_try(browser, api: str, mode: str, dashboard_url: str) -> dict[str, float]:
    context = browser.new_context(viewport={"width": 1920, "height": 1080})
    page = context.new_page()
    page.set_default_timeout(60_000)
    marks: dict[str, float] = {}
    traffic = [0, 0, 0]  # messages, bytes, bytes before the first control showed
    t0 = time.perf_counter()

    def on_socket(ws) -> None:
        marks.setdefault("socket opened", time.perf_counter() - t0)

        def got(payload) -> None:
            marks.setdefault("first message", time.perf_counter() - t0)
            traffic[0] += 1
            traffic[1] += len(payload)
            if "first control" not in marks:
                traffic[2] += len(payload)

        ws.on("framereceived", got)

    page.on("websocket", on_socket)

    def on_response(response) -> None:
        if response.url.rstrip("/") == dashboard_url.rstrip("/"):
            marks.setdefault("dashboard page received", time.perf_counter() - t0)

    page.on("requestfinished", lambda request: on_response(request))
    root: Any = page
    if mode == "dashboard":
        page.goto(dashboard_url, wait_until="load")
    elif mode == "live page":
        page.goto(api + "/", wait_until="load")
        page.wait_for_url(dashboard_url.rstrip("/") + "/**")
    else:
        page.goto(api + "/api/health", wait_until="load")  # anything of that origin
        page.set_content(
            f'<iframe id="dashboard" src="{dashboard_url}" '
            'style="width:100%;height:calc(100vh - 56px);border:0"></iframe>'
        )
        root = page.frame_locator("iframe#dashboard")
    marks["load"] = time.perf_counter() - t0
    root.get_by_role("button", name="EMERGENCY STOP").wait_for()
    marks["first control"] = time.perf_counter() - t0
    root.get_by_text(FIRST_DATA).first.wait_for()
    marks["first data"] = time.perf_counter() - t0
    context.close()
    kb = [x / 1e3 for x in traffic[1:]]
    print(f"  {traffic[0]} messages, {kb[0]:.0f} kB; {kb[1]:.0f} kB before the first control")
    return dict(sorted(marks.items(), key=lambda kv: kv[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tries", type=int, default=3)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument(
        "--modes", nargs="+", default=list(MODES), choices=MODES, help="what to open, in order"
    )
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        proc, api, gui = start_serve(Path(tmp) / "data", args.rate)
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
                )
                for name in args.modes:
                    runs = [one_try(browser, api, name, gui) for _ in range(args.tries)]
                    for k, marks in enumerate(runs):
                        text = ", ".join(f"{m} {v:.2f} s" for m, v in marks.items())
                        print(f"{name:10s} try {k + 1}: {text}")
                    med = statistics.median(r["first data"] for r in runs)
                    print(f"{name:10s} median first data {med:.2f} s over {args.tries} tries")
                browser.close()
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
