"""Presets and recordings survive a kill of `exoassist serve` at any moment."""

from __future__ import annotations

import signal
import sqlite3
import threading
from pathlib import Path

import httpx
import pytest

from app.storage import DB_NAME, Store
from app.summary import load_recording
from tests.conftest import wait_for


def test_sigkill_while_saving_presets_and_recording(serve, tmp_path: Path) -> None:
    data = tmp_path / "data"
    server = serve("--no-gui", data_dir=data)
    api = httpx.Client(base_url=server.api, timeout=10)
    sid = api.post("/api/subjects", json={"name": "Kim"}).json()["id"]
    earlier = []
    for k in range(5):
        body = {"name": f"early-{k}", "params": {"assistance": {"k_a": 0.5 + 0.1 * k}}}
        r = api.post(f"/api/subjects/{sid}/presets", json=body)
        assert r.status_code == 201
        earlier.append(r.json())
    rec = api.post("/api/recordings", json={"subject_id": sid}).json()
    t_start = api.get("/api/state").json()["t"]
    wait_for(lambda: api.get("/api/state").json()["t"] > t_start + 3.0, timeout=30)

    # keep saving presets as fast as the server takes them, and keep reading t
    acknowledged: list[str] = []
    last_t = [0.0]
    stop = threading.Event()

    def save_presets() -> None:
        with httpx.Client(base_url=server.api, timeout=5) as c:
            k = 0
            while not stop.is_set():
                name = f"late-{k}"
                try:
                    r = c.post(f"/api/subjects/{sid}/presets", json={"name": name})
                except httpx.HTTPError:
                    return
                if r.status_code == 201:
                    acknowledged.append(name)
                k += 1

    def read_t() -> None:
        with httpx.Client(base_url=server.api, timeout=5) as c:
            while not stop.is_set():
                try:
                    last_t[0] = c.get("/api/state").json()["t"]
                except httpx.HTTPError:
                    return

    workers = [threading.Thread(target=save_presets), threading.Thread(target=read_t)]
    for w in workers:
        w.start()
    wait_for(lambda: len(acknowledged) >= 10, timeout=30)
    server.proc.send_signal(signal.SIGKILL)  # mid-request: presets and rows in flight
    server.proc.wait()
    stop.set()
    for w in workers:
        w.join()
    api.close()

    # the database opens, is consistent, and holds everything that was acknowledged
    db = sqlite3.connect(data / DB_NAME)
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    db.close()
    store = Store(data)
    presets = {p.name: p for p in store.list_presets(sid)}
    for p in earlier:
        assert presets[p["name"]].model_dump(mode="json") == p
    assert set(acknowledged) <= set(presets)
    trial = store.get_trial(rec["id"])
    assert trial.status == "interrupted"  # marked as such when the store reopened
    store.close()

    # the recording is readable up to the kill, at most about a second lost
    cols = load_recording(trial.files.csv)
    t = cols["t"]
    assert len(t) > 1000
    assert t[-1] >= last_t[0] - 1.0, (t[-1], last_t[0])
    assert (abs(cols["tau_right"]) <= 0.275 + 1e-12).all()

    # a restarted server serves all of it
    again = serve("--no-gui", data_dir=data)
    with httpx.Client(base_url=again.api, timeout=10) as c:
        names = {p["name"] for p in c.get(f"/api/subjects/{sid}/presets").json()}
        assert {p["name"] for p in earlier} <= names
        got = c.get(f"/api/recordings/{rec['id']}").json()
        assert got["status"] == "interrupted"
        # the restarted server summarises what the kill cut short
        got = wait_for(lambda: c.get(f"/api/recordings/{rec['id']}").json()["summary"], 30)
        assert got["duration_s"] == pytest.approx(t[-1] - t[0], abs=0.01)
        csv = c.get(f"/api/recordings/{rec['id']}/data.csv")
        assert csv.status_code == 200 and csv.text.startswith("t,")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_ctrl_c_shut_down_cleanly(serve, tmp_path: Path, sig: int) -> None:
    data = tmp_path / "data"
    server = serve("--no-gui", data_dir=data)
    with httpx.Client(base_url=server.api, timeout=10) as api:
        rec = api.post("/api/recordings", json={}).json()
        t0 = api.get("/api/state").json()["t"]
        wait_for(lambda: api.get("/api/state").json()["t"] > t0 + 1.0, timeout=30)
    assert server.stop(sig) == 128 + sig, server.output  # 130 or 143
    assert "drives disabled" in server.output
    store = Store(data)
    trial = store.get_trial(rec["id"])
    assert trial.status == "done" and trial.summary is not None  # closed, not cut off
    store.close()
    t = load_recording(trial.files.csv)["t"]
    assert t[-1] - t[0] >= 1.0
    # the exports the shutdown did not wait for are there after the next start
    again = serve("--no-gui", data_dir=data)
    with httpx.Client(base_url=again.api, timeout=10) as api:
        got = wait_for(
            lambda: (r := api.get(f"/api/recordings/{rec['id']}").json())["files"].get("mcap")
            and r["files"].get("report_png") and r, timeout=90,
        )  # fmt: skip
        assert api.get(got["urls"]["report_png"]).content[:4] == b"\x89PNG"


def test_the_first_of_two_signals_names_the_exit(serve, tmp_path: Path) -> None:
    """SIGTERM, then Ctrl-C while the shutdown runs: uvicorn raised the signals it caught
    again, the last first, and serve exited 130 for a SIGTERM."""
    import time

    server = serve("--no-gui", data_dir=tmp_path / "data")
    server.proc.send_signal(signal.SIGTERM)
    time.sleep(0.1)
    server.proc.send_signal(signal.SIGINT)
    assert server.proc.wait(30) == 128 + signal.SIGTERM, server.output
    assert "drives disabled" in server.output


def test_a_closed_terminal_shuts_down_cleanly(serve, tmp_path: Path) -> None:
    """SIGHUP to the whole process group (the terminal closed, an ssh session dropped)
    killed both processes by the signal: the control process disabled nothing (real
    drives hold their last setpoint until their heartbeat watch trips) and the next
    start saw a crash. Now it stops as Ctrl-C does, and exits 129."""
    import os

    data = tmp_path / "data"
    server = serve("--no-gui", "--scenario", "walk", data_dir=data, new_session=True)
    with httpx.Client(base_url=server.api, timeout=10) as api:
        rec = api.post("/api/recordings", json={}).json()
        t0 = api.get("/api/state").json()["t"]
        wait_for(lambda: api.get("/api/state").json()["t"] > t0 + 1.0, timeout=30)
    os.killpg(server.proc.pid, signal.SIGHUP)
    assert server.proc.wait(30) == 128 + signal.SIGHUP, server.output
    assert "stopped, drives disabled" in server.output, server.output
    # multiprocessing's resource tracker, in the same group, was killed by the SIGHUP
    # and the stop printed its traceback
    assert "Traceback" not in server.output, server.output
    store = Store(data)
    try:
        assert store.get_trial(rec["id"]).status == "done"  # closed, not cut off
    finally:
        store.close()
    again = serve("--no-gui", data_dir=data)  # a clean stop before it: no crash to report
    assert "did not stop cleanly" not in again.output, again.output


class _Killed(BaseException):
    """The server process ends here (a kill lands between two statements)."""


def _killed_as_a_recording_starts(sim_loop, data: Path) -> None:
    """A kill after the recorder started (0.5 s of rows), before the trial named its
    files; the store is left as the kill leaves it."""
    from app.clinic import Clinic
    from app.models import RecordingStart

    store = Store(data)
    clinic = Clinic(sim_loop, store)
    start = sim_loop.start_recording

    def start_then_die(path: Path, meta: dict) -> None:
        start(path, meta)
        raise _Killed

    sim_loop.start_recording = start_then_die
    try:
        with pytest.raises(_Killed):
            clinic.start_recording(RecordingStart(), "test")
        t0 = sim_loop.snapshot()["t"]
        wait_for(lambda: sim_loop.snapshot()["t"] > t0 + 0.5)
    finally:
        sim_loop.stop_recording()
        store.close()


def test_a_kill_as_a_recording_starts_leaves_a_trial_that_names_its_files(
    sim_loop, tmp_path: Path
) -> None:
    """Killed after the recorder started but before the trial named its files, the
    trial came back "interrupted" with no files, its CSV on disk unreachable."""
    from app.clinic import Clinic

    _killed_as_a_recording_starts(sim_loop, tmp_path / "data")
    again = Store(tmp_path / "data")  # the next start on the same folder
    restarted = Clinic(sim_loop, again)
    try:
        (trial,) = again.list_trials()
        assert trial.status == "interrupted"
        assert trial.files.csv is not None and Path(trial.files.csv).exists()
        assert len(load_recording(Path(trial.files.csv))["t"]) > 100
        # its sidecar (config, subject, changes) was written by the recorder's start but
        # named only after it: the next start's recovery names it, and it can be fetched
        restarted.start()
        wait_for(lambda: again.list_trials()[0].files.json_sidecar is not None)
        (trial,) = again.list_trials()
        assert trial.files.json_sidecar is not None and Path(trial.files.json_sidecar).exists()
        assert "json_sidecar" in restarted.get_recording(trial.id).urls
    finally:
        restarted.close()
        again.close()


def test_a_kill_before_the_first_line_leaves_a_trial_without_files(
    sim_loop, tmp_path: Path
) -> None:
    """Killed before the recorder wrote anything: the trial is interrupted and, once
    the next start has looked, names no file (its CSV was a 404 and unreadable)."""
    from app.clinic import Clinic
    from app.models import RecordingStart

    store = Store(tmp_path / "data")
    clinic = Clinic(sim_loop, store)

    def die_first(path: Path, meta: dict) -> None:
        raise _Killed

    sim_loop.start_recording = die_first
    try:
        with pytest.raises(_Killed):
            clinic.start_recording(RecordingStart(), "test")
    finally:
        store.close()
    again = Store(tmp_path / "data")
    restarted = Clinic(sim_loop, again)
    try:
        restarted.start()  # its recovery looks at the trials left behind
        wait_for(lambda: again.list_trials()[0].files.csv is None)
        (trial,) = again.list_trials()
        assert trial.status == "interrupted" and trial.files == type(trial.files)()
    finally:
        restarted.close()
        again.close()


def test_a_shutdown_during_the_recovery_leaves_its_exports_to_the_next_start(
    sim_loop, tmp_path: Path, monkeypatch
) -> None:
    """An export outlasts close()'s wait for it (2 s): its worker then wrote to the
    store its caller had closed meanwhile (a traceback in a thread, "Cannot operate on a
    closed database"). Now it records nothing once the clinic is closed, and the next
    start's recovery records the files the export made."""
    import app.clinic
    from app.clinic import Clinic

    _killed_as_a_recording_starts(sim_loop, tmp_path / "data")

    real_export = app.clinic.export
    released = threading.Event()

    def slow_export(kind: str, csv: Path, out: Path) -> Path | None:
        released.wait(10)  # past close()'s wait for its workers
        return real_export(kind, csv, out)

    monkeypatch.setattr(app.clinic, "export", slow_export)
    crashed: list[BaseException | None] = []
    monkeypatch.setattr(threading, "excepthook", lambda a: crashed.append(a.exc_value))
    again = Store(tmp_path / "data")
    restarted = Clinic(sim_loop, again)
    restarted.start()
    wait_for(lambda: again.list_trials()[0].summary is not None)
    restarted.close()
    again.close()
    released.set()
    for worker in restarted._workers:
        worker.join(30)
        assert not worker.is_alive()
    assert crashed == []

    monkeypatch.setattr(app.clinic, "export", real_export)
    third = Store(tmp_path / "data")
    last = Clinic(sim_loop, third)
    try:
        last.start()
        wait_for(lambda: third.list_trials()[0].files.mcap is not None, timeout=60)
        wait_for(lambda: third.list_trials()[0].files.report_png is not None, timeout=60)
    finally:
        last.close()
        third.close()
