"""`exoassist serve` as a clinic starts and restarts it: real subprocesses, real ports."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from tests.conftest import ROOT, control_child_pid, wait_for


def test_serve_with_the_dashboard_restarts_after_a_finished_trial(serve, tmp_path: Path) -> None:
    # the second day of a study: a subject with a finished (summarised) trial on disk
    data = tmp_path / "data"
    first = serve(data_dir=data)
    with httpx.Client(base_url=first.api, timeout=10) as api:
        sid = api.post("/api/subjects", json={"name": "Day one"}).json()["id"]
        rec = api.post("/api/recordings", json={"subject_id": sid}).json()
        t0 = api.get("/api/state").json()["t"]
        wait_for(lambda: api.get("/api/state").json()["t"] > t0 + 1.0, timeout=30)
        done = api.post(f"/api/recordings/{rec['id']}/stop").json()
        assert done["status"] == "done" and done["summary"] is not None
    assert first.stop() == 130, first.output  # Ctrl-C: 128 + SIGINT

    again = serve(data_dir=data)
    assert again.gui is not None, again.output
    assert "Traceback" not in again.output, again.output
    with httpx.Client(base_url=again.api, timeout=10) as api:
        assert api.get("/api/health").status_code == 200
        assert api.get(f"/api/recordings/{rec['id']}").json()["summary"] is not None
    assert httpx.get(again.gui, timeout=10).status_code == 200


@pytest.mark.parametrize(
    ("interface", "channel", "says"),
    [
        ("socketcan", "can_absent0", None),  # no such device (or no CAN in this kernel)
        ("pcan", "PCAN_USBBUS1", None),  # the vendor library is not installed
        ("socketcn", "can0", "Unknown interface"),  # a typo
    ],
)
@pytest.mark.parametrize("loop", ["process", "thread"])
def test_a_can_interface_that_cannot_be_opened_is_one_line_and_exit_2(
    tmp_path: Path, interface: str, channel: str, says: str | None, loop: str
) -> None:
    done = _serve_once(
        tmp_path, "--hardware", "can", "--loop", loop,
        "--set", f"hardware.can.interface={interface}", "--set", f"hardware.can.channel={channel}",
    )  # fmt: skip
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert f"interface {interface!r}, channel {channel!r}: " in lines[0]
    assert lines[0].split(": ")[-1].strip()  # the system's reason
    if says:
        assert says in lines[0]
    assert "Traceback" not in done.stdout + done.stderr


def test_hardware_can_on_the_virtual_interface_says_nothing_real_is_configured(
    tmp_path: Path,
) -> None:
    named = ["--set", "hardware.can.interface=virtual", "--set", "hardware.can.channel=x"]
    done = _serve_once(tmp_path, "--hardware", "can", *named)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        "exoassist serve: error: --hardware can, but no real CAN interface is configured "
        "(hardware.can.interface is 'virtual', channel 'x'); set one, e.g. "
        "--set hardware.can.interface=socketcan --set hardware.can.channel=can0"
    ]
    # and with none given where python-can has no configuration of its own either
    env = {"HOME": str(tmp_path), "CAN_INTERFACE": "", "CAN_CONFIG": ""}
    done = _serve_once(tmp_path, "--hardware", "can", env=env)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no CAN interface is configured" in lines[0], lines


def _serve_once(
    tmp_path: Path, *args: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "app.cli", "serve", "--no-gui", "--port", "0"]
    cmd += ["--data-dir", str(tmp_path / "data"), *args]
    env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_CONFIG"):
        if env.get(var) == "":
            del env[var]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)


def test_every_url_serve_prints_answers(serve) -> None:
    server = serve()
    ours = "\n".join(x for x in server.lines if x.startswith("exoassist serve:"))
    urls = re.findall(r"(http://\S+)", ours)
    assert len(urls) == 4, server.output  # pages, API health, API reference, dashboard
    for url in urls:
        r = httpx.get(url, timeout=10, follow_redirects=True)
        assert r.status_code == 200, (url, r.status_code)


def test_serve_takes_real_time_priority_by_default_and_says_when_it_has_none(serve) -> None:
    from controller.realtime import fifo_permitted

    why_not = fifo_permitted()
    default = serve("--no-gui", realtime=True)
    with httpx.Client(base_url=default.api, timeout=10) as api:
        state = wait_for(lambda: (s := api.get("/api/state").json())["loop"]["paced"] and s)
    if why_not is None:
        assert state["loop"]["scheduling"] == "fifo 50" and state["warnings"] == []
    else:
        assert state["loop"]["scheduling"].startswith("not applied")
        assert "no real-time priority" in state["warnings"][0]
        assert "warning: no real-time priority" in default.output
    default.stop()

    opted_out = serve("--no-gui")  # --no-rt
    with httpx.Client(base_url=opted_out.api, timeout=10) as api:
        state = wait_for(lambda: (s := api.get("/api/state").json())["loop"]["paced"] and s)
    assert state["loop"]["scheduling"] == "off"
    assert state["warnings"] == ["no real-time priority for the control loop (off): it may "
                                 "starve under load"]  # fmt: skip


def test_the_api_keeps_an_idle_connection_longer_than_a_client_pools_it(serve) -> None:
    # httpx (and so the tests, and a lab's scripts) pools an idle connection for 5 s,
    # uvicorn's own default keep-alive: a request sent as the server closes it got a
    # connection reset (found in a clinic day: the restart button's wait, then
    # /api/health). The server keeps it longer than the clients do, so that the client
    # drops it first: a second request on the same socket 6 s later is answered
    s = serve("--no-gui")
    host, port = s.api.removeprefix("http://").rsplit(":", 1)
    request = f"GET /api/health HTTP/1.1\r\nHost: {host}:{port}\r\n\r\n".encode()

    def ask(sock: socket.socket) -> bytes:
        sock.sendall(request)
        answer = b""
        while b"\r\n\r\n" not in answer:
            chunk = sock.recv(65536)
            assert chunk, "the server closed the connection"
            answer += chunk
        head, _, body = answer.partition(b"\r\n\r\n")
        length = re.search(rb"content-length: (\d+)", head, re.I)
        assert length, head
        while len(body) < int(length.group(1)):
            body += sock.recv(65536)
        return head

    with socket.create_connection((host, int(port)), timeout=10) as sock:
        assert ask(sock).startswith(b"HTTP/1.1 200")
        time.sleep(6.0)
        assert ask(sock).startswith(b"HTTP/1.1 200")


def _exits(cmd_args: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--no-rt", "--no-gui", *cmd_args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout,
    )  # fmt: skip


def test_one_server_per_data_folder(serve, tmp_path: Path) -> None:
    """A second server on a folder in use is refused before it opens anything: it used
    to mark the first one's running trial "interrupted" and start a second control loop
    (on real drives, a second master on the bus) before failing on the port."""
    data = tmp_path / "data"
    first = serve(data_dir=data)
    with httpx.Client(base_url=first.api, timeout=10) as api:
        rec = api.post("/api/recordings", json={}).json()
        second = _exits(["--port", "0", "--data-dir", str(data)])
        assert second.returncode == 2, second.stderr
        assert "in use by another exoassist serve (running pid" in second.stderr
        assert "control" not in second.stdout  # it started nothing
        # the first server's trial is still its own
        assert api.get(f"/api/recordings/{rec['id']}").json()["status"] == "recording"
        assert api.post(f"/api/recordings/{rec['id']}/stop").json()["status"] == "done"
    assert first.stop() == 130, first.output


def test_a_port_in_use_is_found_before_the_loop_starts(tmp_path: Path) -> None:
    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        r = _exits(["--port", str(port), "--data-dir", str(tmp_path / "data")])
    assert r.returncode == 2, r.stderr
    assert f"cannot listen on 127.0.0.1:{port}" in r.stderr
    assert "drives disabled" not in r.stdout  # no loop was started to be stopped
    # and the folder is free again for the next start
    assert (tmp_path / "data" / "serve.lock").read_text().startswith("stopped")


def test_a_restart_after_a_kill_comes_up_with_assistance_off(serve, tmp_path: Path) -> None:
    """The config assists both legs. Started again after a kill (or a power cut), the
    server does not switch assistance on by itself; after a clean stop it starts as
    configured."""
    data = tmp_path / "data"
    first = serve(data_dir=data)
    with httpx.Client(base_url=first.api, timeout=10) as api:
        legs = lambda: api.get("/api/params").json()["assistance"]  # noqa: E731
        # as configured, from the web side's first heartbeat on
        wait_for(lambda: legs()["right"] and legs()["left"])
    first.stop(signal.SIGKILL)
    again = serve(data_dir=data)
    assert "did not stop cleanly: assistance starts off on every leg" in again.output
    with httpx.Client(base_url=again.api, timeout=10) as api:
        legs = api.get("/api/params").json()["assistance"]
        assert legs["right"] is False and legs["left"] is False
        # and the clinician is told, not only the terminal: every page says it once
        told = api.get("/api/state").json()["after_crash"]
        assert told.startswith("the last server on this data folder did not stop cleanly ")
        assert f"(it left 'running pid {first.proc.pid}')" in told
        t0 = api.get("/api/state").json()["t"]
        wait_for(lambda: api.get("/api/state").json()["t"] > t0 + 1.0, timeout=30)
        state = api.get("/api/state").json()
        assert not state["legs"]["right"]["assist"] and not state["legs"]["left"]["assist"]
    assert again.stop() == 130, again.output
    third = serve(data_dir=data)
    with httpx.Client(base_url=third.api, timeout=10) as api:
        wait_for(lambda: api.get("/api/params").json()["assistance"]["right"] is True)
        assert api.get("/api/state").json()["after_crash"] is None
    assert "did not stop cleanly" not in third.output


@pytest.mark.parametrize("in_the_way", ["recordings", "exoassist.sqlite3"])
def test_a_data_folder_it_cannot_use_is_one_line_and_keeps_a_crash_in_memory(
    tmp_path: Path, in_the_way: str
) -> None:
    data = tmp_path / "data"
    data.mkdir(mode=0o700)  # this account's only: no warning beside the one error line
    blocker = data / in_the_way
    if in_the_way == "recordings":
        blocker.write_text("")  # a file where the store wants a folder
    else:
        blocker.mkdir()  # a folder where it wants its database
    r = _exits(["--port", "0", "--data-dir", str(data)])
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"exoassist serve: error: cannot open the data folder {data}: "
    ), r.stderr
    assert "Traceback" not in r.stdout + r.stderr
    # nothing crashed: the next start is no restart after a crash
    assert (data / "serve.lock").read_text() == "stopped\n"
    # after a kill, a start that fails changes nothing: the crash is still the next one's
    (data / "serve.lock").write_text("running pid 4242\n")
    r = _exits(["--port", "0", "--data-dir", str(data)])
    assert r.returncode == 2, r.stderr
    assert (data / "serve.lock").read_text() == "running pid 4242\n"


def test_no_log_line_carries_the_token_a_socket_came_with(serve, tmp_path: Path) -> None:
    # uvicorn logs every socket it accepts or refuses with its path and query, at info
    import asyncio

    import websockets

    token = "a-long-enough-log-test-token-0123"
    token_file = tmp_path / "token"
    token_file.write_text(token + "\n")
    s = serve("--no-gui", "--token-file", str(token_file), "--log-level", "info")
    url = s.api.replace("http://", "ws://") + f"/api/stream?token={token}"

    async def go() -> None:
        async with websockets.connect(url, open_timeout=10) as ws:
            await asyncio.wait_for(ws.recv(), 10)
        with pytest.raises(websockets.InvalidStatus):  # a wrong token: refused, and logged
            async with websockets.connect(url.replace(token, "x" + token[1:]), open_timeout=10):
                pass

    asyncio.run(go())
    wait_for(lambda: sum('"WebSocket /api/stream?…"' in line for line in s.lines) >= 2)
    assert token not in s.output and token[1:] not in s.output


def test_the_stream_takes_so_many_clients_and_says_so(serve) -> None:
    import asyncio

    from websockets.asyncio.client import connect

    s = serve("--no-gui")
    url = s.api.replace("http://", "ws://") + "/api/stream"

    async def go() -> tuple[int, str]:
        clients = []
        try:
            for k in range(40):
                ws = await connect(url)
                clients.append(ws)
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(ws.recv(), 5)  # a subscriber gets telemetry
                if ws.close_code is not None:
                    return k, f"{ws.close_code} {ws.close_reason}"
            return 40, ""
        finally:
            for ws in clients:
                await ws.close()

    k, why = asyncio.run(go())
    assert (k, why) == (32, "1013 the stream has 32 clients already")


def test_a_stop_as_it_starts_is_a_clean_stop(serve, tmp_path: Path) -> None:
    # SIGTERM while the control process starts: the lock said "running" (the next start
    # called it a crash and came up with assistance off) and its telemetry leaked
    data = tmp_path / "data"
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", "0", "--no-gui", "--no-rt",
           "--data-dir", str(data)]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    control_child_pid(proc.pid)  # spawned: the parent waits for it to come up
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 143, out
    assert "ready" not in out  # stopped as it started, not after
    assert (data / "serve.lock").read_text().startswith("stopped"), out
    assert "leaked" not in out and "Traceback" not in out, out
    again = serve(data_dir=data)
    assert "did not stop cleanly" not in again.output


def test_the_dashboard_without_the_token_names_the_login_page_in_full(
    serve, tmp_path: Path
) -> None:
    # the login page is the API's: its path alone, on the dashboard's port, was a 404
    token_file = tmp_path / "token"
    token_file.write_text("a-long-enough-login-test-token-0123\n")
    s = serve("--token-file", str(token_file))
    assert s.gui is not None
    refused = httpx.get(s.gui + "/", timeout=10)
    assert refused.status_code == 401
    login = f"{s.api}/static/login.html"
    assert f"log in at {login} (then open this page again)" in refused.text
    assert httpx.get(login, timeout=10).status_code == 200
