"""The control process dies: the web side notices, says why, and restarts it on request.

Through real processes: `exoassist serve` with its control process, which the test
kills with SIGKILL; HTTP and the telemetry WebSocket from outside.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import threading
import time
from pathlib import Path

import httpx
from websockets.sync.client import connect

from app.storage import Store
from controller.config import Params, apply_patch
from controller.loop_process import ControlProcess, ControlProcessGone
from controller.recording import read_recording
from tests.conftest import control_child_pid, wait_for

# every control route but health and state, with a valid body
CONTROL_ROUTES = [
    ("GET", "/api/params", None),
    ("PATCH", "/api/params", {"assistance": {"k_a": 1.0}}),
    ("PUT", "/api/legs/right/assist", {"enabled": True}),
    ("POST", "/api/oscillators/reset", None),
    ("POST", "/api/estop", None),
    ("POST", "/api/enable", None),
    ("POST", "/api/recordings", {}),
]


def _stream_until(ws, predicate, timeout: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        assert left > 0, "the stream did not send the expected message"
        msg = json.loads(ws.recv(timeout=left))
        if predicate(msg):
            return msg


def test_a_killed_control_process_is_reported_and_restarted_on_request(
    serve, tmp_path: Path
) -> None:
    data = tmp_path / "data"
    server = serve("--no-gui", "--scenario", "walk", data_dir=data)
    api = httpx.Client(base_url=server.api, timeout=10)
    ws_url = server.api.replace("http://", "ws://") + "/api/stream"
    with connect(ws_url) as ws:
        sid = api.post("/api/subjects", json={"name": "Ana"}).json()["id"]
        rec = api.post("/api/recordings", json={"subject_id": sid}).json()
        t0 = api.get("/api/state").json()["t"]
        wait_for(lambda: api.get("/api/state").json()["t"] > t0 + 1.5, timeout=30)
        _stream_until(ws, lambda m: m.get("frames"))

        child = control_child_pid(server.proc.pid)
        os.kill(child, signal.SIGKILL)
        killed = time.monotonic()
        health = wait_for(
            lambda: (r := api.get("/api/health")).status_code == 503 and r, timeout=5, step=0.005
        )
        print(f"503 on /api/health {1000 * (time.monotonic() - killed):.0f} ms after SIGKILL")
        assert "killed by SIGKILL" in health.json()["detail"]
        state = api.get("/api/state")
        assert state.status_code == 503 and "killed by SIGKILL" in state.json()["detail"]
        for method, path, body in CONTROL_ROUTES:
            r = api.request(method, path, json=body)
            assert r.status_code == 503, (method, path, r.status_code, r.text)
            assert "killed by SIGKILL" in r.json()["detail"], (path, r.text)
        # the pages and the database still answer
        assert api.get("/api/subjects").status_code == 200

        down = _stream_until(ws, lambda m: m.get("event") == "control_down")
        assert "killed by SIGKILL" in down["reason"]

        # the trial is closed as interrupted, with the reason; its rows are kept
        trial = wait_for(lambda: (t := api.get(f"/api/recordings/{rec['id']}").json())
                         ["status"] != "recording" and t)  # fmt: skip
        assert trial["status"] == "interrupted" and "SIGKILL" in trial["reason"]
        rows, _ = read_recording(Path(data / "recordings" / f"trial-{rec['id']:04d}.csv"))
        assert len(rows["t"]) > 200

        # only an explicit restart brings it back, with assistance off
        time.sleep(0.5)
        assert api.get("/api/health").status_code == 503
        r = api.post("/api/control/restart", timeout=60)  # a new interpreter: seconds
        assert r.status_code == 200, r.text
        assert api.get("/api/health").status_code == 200
        assert api.get("/api/state").json()["mode"] == "running"
        params = api.get("/api/params").json()
        assert not params["assistance"]["right"] and not params["assistance"]["left"]
        assert api.post("/api/control/restart").status_code == 409  # it runs: nothing to do
        _stream_until(ws, lambda m: m.get("event") == "control_up")
        _stream_until(ws, lambda m: m.get("frames"))

        # and the clinic goes on: another trial, recorded and closed
        rec2 = api.post("/api/recordings", json={"subject_id": sid}).json()
        time.sleep(1.0)
        done = api.post(f"/api/recordings/{rec2['id']}/stop").json()
        assert done["status"] == "done" and done["reason"] is None

    # dead again at shutdown: serve says what happened instead of "drives disabled"
    os.kill(control_child_pid(server.proc.pid), signal.SIGKILL)
    wait_for(lambda: api.get("/api/health").status_code == 503, timeout=5)
    api.close()
    assert server.stop() == 130, server.output  # Ctrl-C: 128 + SIGINT
    assert "drives disabled" not in server.output
    last = [x for x in server.lines if x.startswith("exoassist serve: stopped")]
    assert len(last) == 1 and "killed by SIGKILL" in last[0], server.output
    store = Store(data)
    assert store.get_trial(rec["id"]).status == "interrupted"
    store.close()


def test_the_exit_of_a_control_process_is_noticed_within_100_ms() -> None:
    channel = f"death-{os.getpid()}"
    params = apply_patch(
        Params(), {"hardware": {"can": {"channel": channel}}, "safety": {"overrun_streak": 10000}}
    )
    cp = ControlProcess(params, scenario="walk", duration=30.0)
    noticed: list[float] = []
    told = threading.Event()
    cp.on_exit(lambda reason: (noticed.append(time.monotonic()), told.set()))
    cp.start()
    try:
        wait_for(lambda: cp.telemetry_ring.seq > 200, timeout=20)
        pid = cp._proc.pid
        t_kill = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        assert told.wait(5)
        latency = noticed[0] - t_kill
        print(f"control process exit noticed after {1000 * latency:.1f} ms")
        assert latency <= 0.1
        assert "killed by SIGKILL" in (cp.down_reason or "")
        try:
            cp.params()
        except ControlProcessGone as exc:
            assert "SIGKILL" in str(exc)
        else:
            raise AssertionError("a call to a dead control process returned")
        cp.restart()
        assert cp.down_reason is None and cp.snapshot()["mode"] == "running"
        assert cp.generation == 2
    finally:
        cp.close()
    # a deliberate close is not a death
    assert cp.down_reason is None and len(noticed) == 1


def test_a_trial_the_control_process_cannot_stop_at_shutdown_ends_with_the_reason(
    serve, tmp_path: Path
) -> None:
    # a control process that does not answer as serve stops (hung, starved): the trial
    # was left 'recording', and the next start called that clean stop a kill or a crash
    data = tmp_path / "data"
    server = serve("--no-gui", data_dir=data)
    api = httpx.Client(base_url=server.api, timeout=10)
    rec = api.post("/api/recordings", json={}).json()
    child = control_child_pid(server.proc.pid)
    os.kill(child, signal.SIGSTOP)
    try:
        assert server.stop(signal.SIGTERM, timeout=60) == 143
    finally:
        with contextlib.suppress(ProcessLookupError):  # serve kills it once it waited
            os.kill(child, signal.SIGKILL)
    assert "the control process did not stop: killed" in server.output
    store = Store(data)
    try:
        trial = store.get_trial(rec["id"])
    finally:
        store.close()
    assert trial.status == "interrupted"
    assert trial.reason is not None and trial.reason.startswith("not stopped at shutdown: ")


def test_a_change_acknowledged_just_before_the_control_process_dies_is_in_the_audit_log(
    sim_params, tmp_path: Path
) -> None:
    # the audit pump stores the controller's changes every 0.2 s: a change acknowledged
    # in between, and the process killed, left no trace of what was in effect
    from app.clinic import Clinic

    proc = ControlProcess(sim_params, scenario="walk", duration=60.0, repeat=True)
    proc.start()
    store = Store(tmp_path / "data")
    clinic = Clinic(proc, store)
    clinic.start()
    try:
        for k_t in (21.0, 22.0, 23.0):
            clinic.update_params({"transparency": {"k_t": k_t}}, "api")
            time.sleep(0.05)
        assert proc._proc is not None
        os.kill(proc._proc.pid, signal.SIGKILL)  # as the last change is acknowledged
        wait_for(lambda: clinic.control_down is not None)
        logged = [c["new"] for c in store.list_changes(100) if c["key"] == "transparency.k_t"]
        assert sorted(logged) == [21.0, 22.0, 23.0]
    finally:
        clinic.close()
        proc.close()
        store.close()


def test_a_flush_returns_only_once_the_changes_it_read_or_another_flush_took_are_stored(
    tmp_path,
) -> None:
    # The pump flushes every 0.2 s; a request flushes before its answer. Had the pump
    # just taken the change and not yet committed it, the request's flush found nothing
    # new and the answer went out before the row was stored: a kill then lost an
    # acknowledged change
    from app.clinic import Clinic
    from controller.interface import ParamChange

    change = ParamChange(1.0, time.time(), "assistance.k_a", 0.35, 0.5, "api", seq=0)

    class Control:
        def changes(self, since: int = 0) -> list[ParamChange]:
            return [change] if since == 0 else []

    store = Store(tmp_path / "data")
    committing, release = threading.Event(), threading.Event()
    add = store.add_changes

    def slow_add(changes, trials=None):  # the pump's commit, held in its fsync
        changes = list(changes)
        if changes and threading.current_thread().name == "pump":
            committing.set()
            release.wait(10)
        return add(changes, trials)

    store.add_changes = slow_add  # type: ignore[method-assign]
    clinic = Clinic(Control(), store)  # type: ignore[arg-type]
    pump = threading.Thread(target=clinic.flush_changes, name="pump")
    pump.start()
    assert committing.wait(10)
    done = threading.Event()
    request = threading.Thread(target=lambda: (clinic.flush_changes(), done.set()))
    request.start()
    assert not done.wait(0.3)  # the request's flush waits for the pump's commit ...
    release.set()
    request.join(10)
    pump.join(10)
    assert done.is_set()
    assert [c["key"] for c in store.list_changes()] == ["assistance.k_a"]  # ... stored once
    store.close()
