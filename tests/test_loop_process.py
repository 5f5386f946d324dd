"""The control loop in its own process behind the same interface (controller/loop_process.py)."""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from controller.config import ConfigError, Params, apply_patch
from controller.loop import telemetry_columns
from controller.loop_process import ControlProcess
from controller.recording import read_recording
from controller.telemetry import SharedTelemetryRing
from tests.conftest import wait_for

_channels = itertools.count()


def _params() -> Params:
    channel = f"test-proc-{os.getpid()}-{next(_channels)}"
    # about the interface, not the timing of a loaded machine: no overrun fault
    patch = {"hardware": {"can": {"channel": channel}}, "safety": {"overrun_streak": 10000}}
    return apply_patch(Params(), patch)


def _wait_rows(cp: ControlProcess, n: int, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while cp.telemetry_ring.seq < n:
        assert time.monotonic() < deadline, "no telemetry from the control process"
        time.sleep(0.05)


def test_shared_ring_between_owner_and_reader() -> None:
    cols = ["a", "b"]
    owner = SharedTelemetryRing.create(cols, capacity=4)
    reader = SharedTelemetryRing.attach(owner.name, cols, 4)
    try:
        assert reader.latest() is None
        for k in range(1, 7):
            owner.write([k, -k])
        rows, end, lost = reader.since(0)
        assert end == 6
        # the newest capacity - 1 rows are safe from an overwrite in progress
        assert rows[:, 0].tolist() == [4, 5, 6] and lost == 3
        assert reader.latest() == {"a": 6.0, "b": -6.0}
        frames, seq = reader.frames(5)
        assert frames == [{"a": 6.0, "b": -6.0, "seq": 6}] and seq == 6
    finally:
        reader.close()
        owner.close()


def test_control_process_serves_the_interface(tmp_path) -> None:
    cp = ControlProcess(_params(), scenario="walk", duration=30.0)
    cp.start()
    try:
        _wait_rows(cp, 1500)
        snap = cp.snapshot()
        assert snap["mode"] == "running" and snap["faults"] == []
        assert set(snap["legs"]) == {"right", "left"}
        assert isinstance(snap["legs"]["right"]["assist"], bool)
        frames, seq = cp.telemetry(0)
        assert frames and seq >= len(frames)
        assert set(frames[0]) == {*telemetry_columns(cp._params), "seq"}

        new = cp.update_params({"assistance": {"k_a": 0.7}}, "test")  # not the default
        assert new.assistance.k_a == 0.7 and cp.params().assistance.k_a == 0.7
        with pytest.raises(ConfigError, match=r"assistance\.k_a"):
            cp.update_params({"assistance": {"k_a": -1.0}}, "test")
        assert cp.params().assistance.k_a == 0.7

        path = tmp_path / "rec.csv"
        cp.start_recording(path, {"subject": "S", "source": "test"})
        time.sleep(0.5)
        assert cp.stop_recording() == path
        data, meta = read_recording(path)
        assert len(data["t"]) > 100 and meta["subject"] == "S" and meta["complete"]

        cp.estop("test")
        seq0 = cp.telemetry_ring.seq
        _wait_rows(cp, seq0 + 50)
        assert cp.snapshot()["mode"] == "estop"
        rows, _, _ = cp.telemetry_ring.since(seq0 + 1)
        i_tau = [cp.telemetry_ring.index[f"tau_{leg}"] for leg in ("right", "left")]
        assert len(rows) >= 49 and np.all(rows[:, i_tau] == 0.0)
        cp.enable("test")
        assert cp.snapshot()["mode"] == "running"
        keys = [(c.key, c.source) for c in cp.changes()]
        assert ("assistance.k_a", "test") in keys and ("estop", "test") in keys
        assert cp.faults[0]["kind"] == "estop"
    finally:
        cp.close()
    with pytest.raises(Exception, match="not running"):
        cp.params()


def _gone_within(pid: int, seconds: float, why: str) -> None:
    """Wait for process `pid` to end; killed and failed (`why`) if it outlives `seconds`."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    os.kill(pid, signal.SIGKILL)
    pytest.fail(why)


def test_parent_death_stops_the_control_process(tmp_path) -> None:
    # a web process killed outright: the child notices the closed pipe and stops the loop
    script = tmp_path / "parent.py"
    script.write_text(
        "import sys, time\n"
        "from controller.config import Params, apply_patch\n"
        "from controller.loop_process import ControlProcess\n"
        "if __name__ == '__main__':\n"
        "    p = apply_patch(Params(), {'hardware': {'can': {'channel': 'orphan'}}})\n"
        "    cp = ControlProcess(p, scenario='stand', duration=30.0)\n"
        "    cp.start()\n"
        "    print(cp._proc.pid, flush=True)\n"
        "    time.sleep(60)\n"
    )
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(root)}
    parent = subprocess.Popen(
        [sys.executable, str(script)], cwd=root, env=env, stdout=subprocess.PIPE, text=True
    )
    try:
        child_pid = int(parent.stdout.readline())
        os.kill(child_pid, 0)  # alive
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        _gone_within(child_pid, 15, "the control process outlived its parent")
    finally:
        parent.kill()


def test_a_late_reply_does_not_answer_the_next_call(monkeypatch) -> None:
    import controller.loop_process as lp

    cp = ControlProcess(_params(), scenario="walk", duration=30.0)
    cp.start()
    try:
        monkeypatch.setattr(lp, "REPLY_TIMEOUT_S", 0.0)  # the caller gives up at once
        with pytest.raises(lp.ControlProcessError, match="did not answer"):
            cp.changes()
        monkeypatch.setattr(lp, "REPLY_TIMEOUT_S", 5.0)
        time.sleep(0.2)  # the reply to changes() is now waiting in the pipe
        assert isinstance(cp.params(), Params)
        assert cp.changes() == [] or all(hasattr(c, "key") for c in cp.changes())
    finally:
        cp.close()


def test_an_enable_reported_as_failed_is_never_run_later(monkeypatch) -> None:
    """A stopped child left the request in the pipe: its caller was told "did not
    answer" after 5 s, and when the child went on it ran the enable anyway (estop ->
    running, torque on). A request that comes too late for its caller is not run."""
    import controller.loop_process as lp

    cp = ControlProcess(_params(), scenario="walk", duration=30.0)
    cp.start()
    try:
        _wait_rows(cp, 200)
        cp.estop("test")
        wait_for(lambda: cp.snapshot()["mode"] == "estop")
        monkeypatch.setattr(lp, "REPLY_TIMEOUT_S", 3.0)  # the caller's wait, kept short
        os.kill(cp._proc.pid, signal.SIGSTOP)
        try:
            with pytest.raises(lp.ControlProcessError, match="did not answer enable"):
                cp.enable("late")
        finally:
            os.kill(cp._proc.pid, signal.SIGCONT)
        monkeypatch.setattr(lp, "REPLY_TIMEOUT_S", 5.0)
        time.sleep(0.5)
        assert cp.snapshot()["mode"] == "estop"
        assert not [c for c in cp.changes() if c.source == "late"]
    finally:
        cp.close()


def test_a_snapshot_after_a_recording_starts_or_stops_shows_it(tmp_path, monkeypatch) -> None:
    """The parent caches the child's status for STATUS_MAX_AGE_S (dashboards poll it):
    a snapshot read right after start/stop_recording must not be that older status.
    (Found by tests/test_clinic_day.py: POST /api/recordings, then /api/state said
    "recording": null.) A long cache age makes the stale read certain, not a race."""
    import controller.loop_process as loop_process

    monkeypatch.setattr(loop_process, "STATUS_MAX_AGE_S", 60.0)
    cp = ControlProcess(_params(), scenario="walk", duration=30.0)
    cp.start()
    try:
        _wait_rows(cp, 200)
        path = tmp_path / "rec.csv"
        assert cp.snapshot()["recording"] is None  # cached from here on
        cp.start_recording(path, {"source": "test"})
        assert cp.snapshot()["recording"] == str(path)
        assert cp.stop_recording() == path
        assert cp.snapshot()["recording"] is None
    finally:
        cp.close()


def test_calls_during_a_restart_wait_for_it_and_never_hang() -> None:
    """While restart() waits for the new child's first message, the dashboard (20 Hz)
    and the pages keep calling. Such a call must not share the pipe with the start-up
    handshake: it took the child's messages from under start() (or start() took its
    reply), and a reader left in recv() held the lock for good: the web side wedged.
    (Found by tests/test_clinic_day.py: /api/health timed out after the page's
    "Restart control process" button.)"""
    from controller.loop_process import ControlProcessError, ControlProcessGone

    cp = ControlProcess(_params(), scenario="walk", duration=30.0)
    cp.start()
    try:
        _wait_rows(cp, 200)
        os.kill(cp._proc.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10
        while cp.down_reason is None:
            assert time.monotonic() < deadline, "the kill was not noticed"
            time.sleep(0.01)
        outcomes: list[str] = []
        stop = threading.Event()

        def hammer() -> None:
            while not stop.is_set():
                try:
                    cp.params()
                    outcomes.append("ok")
                except ControlProcessGone:
                    outcomes.append("down")
                except ControlProcessError as exc:
                    outcomes.append(str(exc))
                    time.sleep(0.001)

        caller = threading.Thread(target=hammer, daemon=True)
        caller.start()
        cp.restart()
        deadline = time.monotonic() + 30
        while outcomes[-1:] != ["ok"]:
            assert time.monotonic() < deadline and caller.is_alive(), outcomes[-3:]
            time.sleep(0.01)
        stop.set()
        caller.join(30)
        assert not caller.is_alive(), "a call made during the restart never returned"
        # before the new child: "down" (the old one's reason); then they wait for it
        assert {o for o in outcomes if o not in ("ok", "down")} == set()
        assert cp.snapshot()["mode"] == "running" and cp.generation == 2
    finally:
        cp.close()


def _children_of(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_a_control_process_orphaned_while_it_starts_never_starts_the_loop(tmp_path) -> None:
    # serve killed while its control process starts (the interpreter, imports, the
    # hardware: seconds): the orphan must not bring the drives up and run a loop that
    # nobody commands, alongside the next serve on the same folder. The CAN trace shows
    # whether the master ever sent a frame (bring-up: NMT, SDO, SYNC)
    import can

    trace = tmp_path / "orphan.blf"
    script = tmp_path / "parent.py"
    script.write_text(
        "from controller.config import Params, apply_patch\n"
        "from controller.loop_process import ControlProcess\n"
        "if __name__ == '__main__':\n"
        f"    p = apply_patch(Params(), {{'hardware': {{'can': {{'channel': 'orphan-start', "
        f"'trace': {str(trace)!r}}}}}}})\n"
        "    ControlProcess(p, scenario='stand', duration=30.0).start()\n"
    )
    root = Path(__file__).resolve().parent.parent
    env = {**os.environ, "PYTHONPATH": str(root)}
    parent = subprocess.Popen([sys.executable, str(script)], cwd=root, env=env,
                              stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        children: list[int] = []
        deadline = time.monotonic() + 30
        while not children and time.monotonic() < deadline:
            # the spawned interpreter; multiprocessing's resource tracker is another
            children = [
                c for c in _children_of(parent.pid)
                if "spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")
            ]  # fmt: skip
            time.sleep(0.005)
        assert children, "no control process started"
        parent.send_signal(signal.SIGKILL)  # before it could have started the loop
        parent.wait(10)
        _gone_within(children[0], 30, "the orphaned control process outlived its parent")
        stderr = parent.stderr.read() if parent.stderr else ""
        assert "Traceback" not in stderr, stderr
        if trace.exists():
            with can.BLFReader(str(trace)) as frames:
                sent = [m.arbitration_id for m in frames]
            assert 0x080 not in sent and 0x000 not in sent, sent[:20]
    finally:
        parent.kill()
