"""A web side that stops answering stops the assistance (the control process's watchdog).

Through real processes: `exoassist serve` (the web side, the control process's parent)
is stopped with SIGSTOP while the simulated user walks with assistance on; the test
reads the control process's own telemetry from shared memory meanwhile.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import httpx
import numpy as np
import pytest

from controller.config import ConfigError, Params, apply_patch
from controller.loop_process import ControlProcess
from tests.conftest import attach_serve_ring, wait_for


def _first_t(ring, since: int, predicate) -> tuple[float | None, int]:
    """The controller time of the first row after `since` where predicate(row) holds."""
    rows, end, _ = ring.since(since)
    for r in rows:
        if predicate(r):
            return float(r[ring.index["t"]]), end
    return None, end


def test_a_stopped_web_side_turns_assistance_off_and_torque_to_zero(serve) -> None:
    # the product's defaults: its threshold, real-time loop and raised web-side priority
    server = serve(
        "--no-gui", "--scenario", "walk", "--set", "safety.web_timeout_s=0.15", realtime=True
    )
    api = httpx.Client(base_url=server.api, timeout=10)
    ring = attach_serve_ring(server.proc.pid)
    try:
        col = ring.index
        a_r, a_l, tau_r, tau_l = (col[c] for c in ("assist_right", "assist_left",
                                                    "tau_right", "tau_left"))  # fmt: skip
        # walking, assistance on, torque flowing. The shared test machine can hold a web
        # side back past the threshold on its own (a true trip: docs/dashboard.md); then
        # enable, assistance on again, and start over, a few times at most
        wait_for(lambda: api.get("/api/state").json()["t"] > 2.0, timeout=30)
        for _ in range(5):
            if api.get("/api/state").json()["mode"] == "running":
                rows, _, _ = ring.since(ring.seq - 200)
                if np.all(rows[:, a_r] == 1.0) and np.all(rows[:, a_l] == 1.0):
                    break
            api.post("/api/enable")
            for leg in ("right", "left"):
                api.put(f"/api/legs/{leg}/assist", json={"enabled": True})
            time.sleep(0.5)
        else:
            pytest.fail("the web side was never on time long enough to start the test")
        assert np.any(rows[:, tau_r] != 0.0)

        seq0 = ring.seq
        t_stop = ring.latest()["t"]
        wall0 = time.monotonic()
        os.kill(server.proc.pid, signal.SIGSTOP)
        try:
            off = lambda r: r[a_r] == 0.0 and r[a_l] == 0.0  # noqa: E731
            zero = lambda r: r[tau_r] == 0.0 and r[tau_l] == 0.0  # noqa: E731
            t_off = wait_for(lambda: _first_t(ring, seq0, off)[0], timeout=10, step=0.002)
            wall_off = time.monotonic() - wall0
            t_zero = wait_for(lambda: _first_t(ring, seq0, zero)[0], timeout=10)
            time.sleep(1.0)  # and it stays so while the web side is stopped
            rows, _, _ = ring.since(seq0)
            after = rows[rows[:, col["t"]] >= t_zero]
            assert len(after) > 300
            assert np.all(after[:, tau_r] == 0.0) and np.all(after[:, tau_l] == 0.0)
            assert np.all(after[:, a_r] == 0.0) and np.all(after[:, a_l] == 0.0)
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
        print(
            f"web side stopped -> assistance off after {1000 * (t_off - t_stop):.0f} ms, "
            f"zero torque after {1000 * (t_zero - t_stop):.0f} ms (controller time); "
            f"seen by the test {1000 * wall_off:.0f} ms after SIGSTOP"
        )
        # the bars, in the loop's own time (what the drives were commanded, cycle by cycle)
        assert t_off - t_stop <= 0.2
        assert t_zero - t_stop <= 0.5

        # back from SIGSTOP: the fault stays latched, named, until an explicit enable
        time.sleep(0.5)
        state = api.get("/api/state").json()
        assert state["mode"] == "fault", state["faults"]
        assert any("web side silent" in f for f in state["faults"]), state["faults"]
        params = api.get("/api/params").json()
        assert not params["assistance"]["right"] and not params["assistance"]["left"]
        assert api.post("/api/enable").status_code == 200
        state = api.get("/api/state").json()
        assert state["mode"] == "running" and state["faults"] == []
    finally:
        ring.close()
        api.close()


def test_a_control_process_nobody_beats_to_is_not_watched() -> None:
    # a bench or a test drives a ControlProcess without a web side: no heartbeat, no trip
    params = apply_patch(
        Params(),
        {
            "hardware": {"can": {"channel": f"wd-{os.getpid()}"}},
            "safety": {"overrun_streak": 10000},
        },
    )
    cp = ControlProcess(params, scenario="walk", duration=30.0)
    cp.start()
    try:
        wait_for(lambda: cp.telemetry_ring.seq > 500, timeout=20)
        assert cp.snapshot()["mode"] == "running"
        cp.beat()  # armed from here on
        wait_for(lambda: cp.snapshot()["mode"] == "fault", timeout=5)
        assert any("web side silent" in f for f in cp.snapshot()["faults"])
        cp.disarm()  # a clean shutdown: zero torque at once, and no longer watched
        wait_for(lambda: cp.snapshot()["mode"] == "estop", timeout=5)
        time.sleep(0.5)
        state = cp.snapshot()  # the silence trips nothing any more: still the e-stop
        assert state["mode"] == "estop", state
    finally:
        cp.close()


@pytest.mark.parametrize("value", [0.0, 0.05, 5.0])
def test_web_timeout_is_validated(value: float) -> None:
    with pytest.raises(ConfigError, match=r"safety\.web_timeout_s"):
        apply_patch(Params(), {"safety": {"web_timeout_s": value}})


def test_a_short_silence_costs_the_assistance_not_the_transparency(sim_params) -> None:
    """The first stage: silence beyond web_timeout_s but shorter than the fault delay
    switches assistance off (source "watchdog"), no fault, transparency goes on."""
    from controller.loop_process import ControlProcess

    params = apply_patch(
        sim_params,
        {"safety": {"web_timeout_s": 0.1, "web_fault_delay_s": 2.0}},
    )
    proc = ControlProcess(params, scenario="walk", duration=60.0, repeat=True)
    proc.start()
    try:
        proc.update_params({"assistance": {"right": True, "left": True}}, "test")
        proc.beat()
        time.sleep(0.5)  # silence: more than 0.1 s, less than 0.1 + 2.0 s
        changes = proc.changes()
        assert any(c.source == "watchdog" and c.key == "assistance.right" for c in changes)
        state = proc.snapshot()
        assert state["mode"] == "running" and state["faults"] == []
        assert not state["legs"]["right"]["assist"] and not state["legs"]["left"]["assist"]
        t0 = state["t"]
        time.sleep(0.3)
        later = proc.snapshot()
        assert later["t"] > t0 and later["mode"] == "running"
    finally:
        proc.disarm()
        proc.close()


def _watched(sim_params, **safety: float) -> ControlProcess:
    """A control process for a web side that will beat (as `serve` starts it), walking,
    with the config's assistance on both legs."""
    params = apply_patch(
        sim_params, {"safety": safety, "assistance": {"right": True, "left": True}}
    )
    proc = ControlProcess(params, watch_web_side=True, scenario="walk", duration=60.0, repeat=True)
    proc.start()
    return proc


def test_no_leg_is_assisted_before_the_web_side_first_answers(sim_params) -> None:
    """A web side that hangs while it starts (before its first beat) used to leave the
    assistance on for good: nothing was watched before a first beat."""
    proc = _watched(sim_params, web_start_s=5.0, web_timeout_s=0.15)
    try:
        wait_for(lambda: proc.telemetry_ring.seq > 100, timeout=20)
        state = proc.snapshot()
        assert not state["legs"]["right"]["assist"] and not state["legs"]["left"]["assist"]
        # switched on meanwhile (the dashboard runs before the API's event loop): off again
        assert proc.update_params({"assistance": {"right": True}}, "gui").assistance.right
        wait_for(
            lambda: any(c.source == "watchdog" and c.key == "assistance.right"
                        for c in proc.changes()), timeout=2,
        )  # fmt: skip
        assert not proc.params().assistance.right
        assert proc.snapshot()["mode"] == "running"  # the startup beats stand in meanwhile
        # no API beat within safety.web_start_s: the web side stopped; zero torque
        wait_for(lambda: proc.snapshot()["mode"] == "fault", timeout=10)
        assert any("web side silent" in f for f in proc.snapshot()["faults"])
        row = proc.telemetry_ring.latest()
        assert row["tau_right"] == 0.0 and row["tau_left"] == 0.0
    finally:
        proc.close()


def test_the_first_beat_assists_as_configured_and_a_clean_shutdown_stops_the_torque(
    sim_params,
) -> None:
    proc = _watched(sim_params, web_timeout_s=1.0)
    try:
        wait_for(lambda: proc.telemetry_ring.seq > 100, timeout=20)
        assert not proc.params().assistance.right
        proc.beat()
        wait_for(lambda: proc.params().assistance.right and proc.params().assistance.left)
        assert any(c.source == "start" and c.key == "assistance.right" for c in proc.changes())
        wait_for(lambda: proc.telemetry_ring.latest()["assist_right"] == 1.0, timeout=5)
        assert proc.snapshot()["mode"] == "running"
        # a clean shutdown begins (the API's lifespan ends): zero torque before any of
        # its further steps (the dashboard, the recording), any of which could hang
        seq = proc.telemetry_ring.seq
        proc.disarm()
        wait_for(lambda: proc.snapshot()["mode"] == "estop", timeout=2)
        rows, _, _ = proc.telemetry_ring.since(seq)
        col = proc.telemetry_ring.index
        stop = np.nonzero((rows[:, col["tau_right"]] == 0.0) & (rows[:, col["tau_left"]] == 0.0))
        assert len(stop[0]) and np.all(rows[stop[0][0] :, col["tau_right"]] == 0.0)
        assert (rows[stop[0][0], col["t"]] - rows[0, col["t"]]) < 0.1  # within a few polls
    finally:
        proc.close()


def _no_torque_since(proc: ControlProcess, seq: int) -> int:
    """Assert that every cycle after telemetry row `seq` commanded exactly zero torque;
    the number of those cycles."""
    rows, _, _ = proc.telemetry_ring.since(seq)
    col = proc.telemetry_ring.index
    assert np.all(rows[:, col["tau_right"]] == 0.0) and np.all(rows[:, col["tau_left"]] == 0.0)
    return len(rows)


def _assisting(sim_params) -> ControlProcess:
    """A watched control process whose API has beaten: the right leg is assisted."""
    proc = _watched(sim_params, web_timeout_s=1.0)
    try:
        wait_for(lambda: proc.telemetry_ring.seq > 100, timeout=20)
        proc.beat()
        wait_for(lambda: proc.telemetry_ring.latest()["assist_right"] == 1.0, timeout=5)
    except BaseException:
        proc.close()
        raise
    return proc


def test_beats_after_a_disarm_do_not_undo_it(sim_params) -> None:
    """uvicorn's graceful shutdown runs the API's event loop on after the signal, and
    its beat task with it until the lifespan ends: those beats wrote over the shutdown
    mark, and a watchdog poll that fell between the two missed it (1 CI run in a few:
    the torque then only stopped at the web side's silence)."""
    proc = _assisting(sim_params)
    try:
        proc.disarm()
        proc.beat()  # before the child's next poll (10 ms): it must still see the disarm
        for _ in range(20):
            time.sleep(0.01)
            proc.beat()
        wait_for(lambda: proc.snapshot()["mode"] == "estop", timeout=2)
    finally:
        proc.close()


def test_no_enable_after_a_clean_shutdown_began(sim_params) -> None:
    """An enable in flight as SIGTERM came (an API request, a dashboard click) ran after
    the shutdown's e-stop: the torque came back, and nothing watched it any more while
    the web side hung in its graceful shutdown."""
    from controller.safety import EnableRefused

    proc = _assisting(sim_params)
    try:
        proc.disarm()
        # at once, before the child's watchdog has polled (10 ms), and again after it
        with pytest.raises(EnableRefused, match="shutting down"):
            proc.enable("api")
        wait_for(lambda: proc.snapshot()["mode"] == "estop", timeout=2)
        seq = proc.telemetry_ring.seq
        with pytest.raises(EnableRefused, match="shutting down"):
            proc.enable("gui")
        time.sleep(0.5)
        assert _no_torque_since(proc, seq) > 10  # cycles ran (fewer on a loaded machine)
        assert proc.snapshot()["mode"] == "estop"
    finally:
        proc.close()


def test_a_signal_during_the_first_beat_does_not_hang_the_shutdown(sim_params) -> None:
    """uvicorn calls disarm() from its signal handler, on the main thread, which may be
    inside the first beat's Event.set(): disarm() set the same Event, whose lock is not
    reentrant, and the server hung for good (no e-stop, no exit)."""
    proc = _watched(sim_params, web_timeout_s=1.0)
    try:
        wait_for(lambda: proc.telemetry_ring.seq > 100, timeout=20)
        inside_set = proc._startup_over._cond  # what Event.set() holds while it runs
        done = threading.Event()

        def first_beat_interrupted() -> None:
            with inside_set:
                proc.disarm()
            done.set()

        threading.Thread(target=first_beat_interrupted, daemon=True).start()
        assert done.wait(2.0), "disarm() waited on the lock its own thread holds"
        wait_for(lambda: proc.snapshot()["mode"] == "estop", timeout=2)
    finally:
        proc.close()


def test_no_restart_once_the_shutdown_began(sim_params) -> None:
    """A restart of a dead control process in flight as SIGTERM came started a loop
    that commanded torque for up to 1.2 s after it."""
    from controller.loop_process import ControlProcessError

    proc = _watched(sim_params, web_timeout_s=1.0)
    try:
        wait_for(lambda: proc.telemetry_ring.seq > 100, timeout=20)
        proc.beat()
        os.kill(proc._proc.pid, signal.SIGKILL)
        wait_for(lambda: proc.down_reason is not None, timeout=5)
        proc.disarm()
        with pytest.raises(ControlProcessError, match="shutting down"):
            proc.restart()
    finally:
        proc.close()


def test_no_enable_clears_the_web_fault_while_the_web_side_is_silent(sim_params) -> None:
    """Enable re-checks every source: an enable while the web side is still silent was
    accepted, and torque flowed until the watchdog's next poll tripped again."""
    from controller.safety import EnableRefused

    proc = _watched(sim_params, web_timeout_s=0.1, web_fault_delay_s=0.1)
    try:
        wait_for(lambda: proc.telemetry_ring.seq > 100, timeout=20)
        for _ in range(20):  # beating: walking, as configured
            proc.beat()
            time.sleep(0.05)
        assert proc.snapshot()["mode"] == "running"
        wait_for(lambda: proc.snapshot()["mode"] == "fault", timeout=5)  # silence
        seq = proc.telemetry_ring.seq
        with pytest.raises(EnableRefused, match="still present: web side silent for"):
            proc.enable("dashboard")
        time.sleep(0.1)
        _no_torque_since(proc, seq)
        assert proc.snapshot()["mode"] == "fault"
        # beating again: the cause is gone, and enable goes through
        proc.beat()
        time.sleep(0.05)
        proc.beat()
        proc.enable("dashboard")
        assert proc.snapshot()["mode"] == "running"
    finally:
        proc.close()


def test_ctrl_c_stops_the_torque_before_the_shutdown_that_follows(serve) -> None:
    """SIGTERM (or Ctrl-C) starts uvicorn's graceful shutdown, then the dashboard's and
    the recording's: a web side that hung there (SIGSTOP 0.05 s after the SIGTERM) left
    the assistance on, unwatched. The signal itself now stops the torque."""
    server = serve("--no-gui", "--scenario", "walk", "--set", "safety.web_timeout_s=1.0")
    api = httpx.Client(base_url=server.api, timeout=10)
    ring = attach_serve_ring(server.proc.pid)
    try:
        col = ring.index
        tau = (col["tau_right"], col["tau_left"])
        wait_for(lambda: api.get("/api/params").json()["assistance"]["right"], timeout=30)
        api.post("/api/recordings", json={})
        wait_for(lambda: ring.latest()["assist_right"] == 1.0, timeout=30)
        t_term = ring.latest()["t"]
        seq = ring.seq
        os.kill(server.proc.pid, signal.SIGTERM)
        time.sleep(0.05)
        os.kill(server.proc.pid, signal.SIGSTOP)
        try:
            zero = lambda r: r[tau[0]] == 0.0 and r[tau[1]] == 0.0  # noqa: E731
            t_zero = wait_for(lambda: _first_t(ring, seq, zero)[0], timeout=10, step=0.002)
            time.sleep(0.5)
            rows, _, _ = ring.since(seq)
            after = rows[rows[:, col["t"]] >= t_zero]
            assert np.all(after[:, tau[0]] == 0.0) and np.all(after[:, tau[1]] == 0.0)
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
        # well before the watchdog's silence (1.0 s here) could have stopped it
        assert t_zero - t_term < 0.5, t_zero - t_term
        assert server.proc.wait(30) == 128 + signal.SIGTERM
    finally:
        ring.close()
        api.close()
