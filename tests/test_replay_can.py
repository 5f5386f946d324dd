"""CAN traces and `exoassist replay-can`: a paced `run --hardware can` against the
simulated drives (answering from their own thread, on a `virtual` bus) with tracing on,
then the trace replayed through the master's decoding.

Alignment: a recording's sidecar names its trace and `first_sync`, the number (from 1
in that file) of the SYNC whose answers are row 0; row k is SYNC first_sync + k. The
session trace (hardware.can.trace) has `session_first_sync` for the same rows.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from canopen_rig import drives_on_a_bus

from app.cli import main
from controller.canopen import cia402, od
from controller.config import Params
from controller.recording import read_recording
from controller.safety import STATUSWORD_FAULT
from tests.conftest import ROOT, TEST_SET

# the code path, not the timing of a shared machine (tests/test_can_hardware.py)
LENIENT = ["--set", "safety.stale_cycles=50", "--set", "safety.overrun_streak=10000"]
DT = 0.001
LEGS = ("right", "left")


def _can_run(tmp_path: Path, duration: float, inject=None, at: float = 0.0, extra=()):
    """A paced run on a virtual CAN bus, traced and recorded; `inject(sim)` after `at` s
    of the run. Returns (exit code, recording columns, sidecar, session trace)."""
    channel = f"test-replay-{uuid.uuid4()}"
    session = tmp_path / "session.blf"
    rec = tmp_path / "trial.csv"
    with drives_on_a_bus(Params(), channel) as sim:
        timer = None
        if inject is not None:
            timer = threading.Timer(at, inject, args=(sim,))
        args = ["run", "--hardware", "can", "--set", "hardware.can.interface=virtual",
                "--set", f"hardware.can.channel={channel}", *LENIENT, *extra,
                "--set", f"hardware.can.trace={session}", "--duration", str(duration),
                "--record", str(rec)]  # fmt: skip
        if timer is not None:
            # the bring-up takes a moment; the timer starts with the loop's first cycle
            orig = sim.pump
            started = []

            def pump() -> None:
                if not started and any(d.state == "Operation enabled" for d in sim.drives.values()):
                    started.append(True)
                    timer.start()
                orig()

            sim.pump = pump
        try:
            rc = main(args)
        finally:
            if timer is not None:
                timer.cancel()
    cols, meta = read_recording(rec)
    return rc, cols, meta, session


def _replay(trace: Path, *extra: str) -> tuple[int, dict, list[dict[str, str]]]:
    out = trace.with_suffix(".feedback.csv")
    # the run's config: --hardware can (its TPDO deadline) and the same --set
    args = ["replay-can", str(trace), "--hardware", "can", *LENIENT, *extra,
            "--json", "--out", str(out)]  # fmt: skip
    rc, text = _main_stdout(args)
    rows = list(csv.DictReader(out.open())) if out.exists() else []
    return rc, json.loads(text), rows


def _main_stdout(args: list[str]) -> tuple[int, str]:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(args)
    return rc, buf.getvalue()


def _why_unusable(r: dict[str, str], leg: str) -> str | None:
    """Why the loop's supervisor would not take this replayed feedback (its rule,
    controller/safety.py), or None: no fresh TPDOs, a fault in the statusword, a drive
    out of Operation enabled (the simulated drives fault on their own when a loaded
    machine stalls the loop past their heartbeat watch of the host: EMCY 0x8130)."""
    if r[f"fresh_{leg}"] != "1":
        return "not fresh"
    if int(r[f"statusword_{leg}"]) & STATUSWORD_FAULT:
        return "fault"
    if r[f"state_{leg}"] != cia402.OPERATION_ENABLED:
        return r[f"state_{leg}"]
    return None


def _assert_rows_equal(
    cols: dict, rows: list[dict[str, str]], first_sync: int, t0: float = 0.0
) -> int:
    """The replayed feedback is the recorded one, row k against SYNC first_sync + k, as
    the loop used it. Where the loop took the feedback (q_M recorded), the replay has it
    usable and the same q, q_M and tau_actual; where it did not (the loop recorded q_M
    as NaN and kept the last q), the replay shows why (_why_unusable). tau_actual is
    what the drive reported whenever a TPDO2 came, used or not. The replay counts loop
    time from the SYNC after the bring-up: row k at its t - t0. Returns how many rows x
    legs were compared value for value."""
    by_sync = {int(r["sync"]): r for r in rows}
    compared = 0
    for k in range(len(cols["t"])):
        r = by_sync[first_sync + k]
        for leg in LEGS:
            usable = math.isfinite(cols[f"q_motor_{leg}"][k])
            why = _why_unusable(r, leg)
            assert (why is None) == usable, (k, leg, why, r)
            tau = cols[f"tau_actual_{leg}"][k]
            if r[f"tau_actual_{leg}"] == "":  # no feedback at all: none recorded
                assert not math.isfinite(tau), (k, leg, r)
            else:
                assert float(r[f"tau_actual_{leg}"]) == pytest.approx(tau, abs=6e-10), (k, leg)
            if not usable:
                if k > 0:  # the loop held the last q (the estimates stay finite)
                    assert cols[f"q_{leg}"][k] == cols[f"q_{leg}"][k - 1], (k, leg)
                continue
            for c in ("q", "q_motor"):
                recorded = float(cols[f"{c}_{leg}"][k])
                # the recording keeps 9 decimals (controller/recording/csvformat.py)
                assert float(r[f"{c}_{leg}"]) == pytest.approx(recorded, abs=6e-10), (k, leg, c)
            compared += 1
        assert float(r["t"]) == pytest.approx(cols["t"][k] - t0, abs=1e-9)
    return compared


def _drop_some_tpdos(sim) -> None:
    # TPDO1 missing for a few cycles, five times: the master times out on them (stale
    # cycles, not a fault with stale_cycles = 50), which the replay must see the same
    for _ in range(5):
        sim.drive("hip_left").drop_tpdos(cycles=3, pdo=1)
        time.sleep(0.05)


def test_a_traced_can_run_replays_to_its_recording_sample_for_sample(tmp_path) -> None:
    rc, cols, meta, session = _can_run(tmp_path, 1.0, inject=_drop_some_tpdos, at=0.2)
    stale = sum(not math.isfinite(x) for x in cols["q_motor_left"])
    assert stale >= 5  # the dropped TPDOs: cycles the master timed out on
    trace = meta["trace"]
    assert trace["file"] == "trial.blf" and trace["complete_bring_up"] is True
    trial = tmp_path / trace["file"]
    assert trial.exists() and session.exists()
    n = len(cols["t"])
    assert n == 1000
    moved = max(abs(x) for x in cols["q_right"])
    assert moved > 0.01  # the simulated user walked: the samples are not all zero

    # the trial's own trace: its bring-up copy first, then the trial's cycles
    rc_t, s_t, rows_t = _replay(trial)
    assert s_t["errors"] == [] and s_t["truncated"] is None
    assert s_t["faults"] == [] and rc_t == 0 == rc
    assert _assert_rows_equal(cols, rows_t, trace["first_sync"]) >= 0.9 * 2 * n
    assert s_t["loop_cycles"] == n
    # the torque commands: the RPDO before SYNC first_sync + k + 1 carries row k's tau,
    # in per mille of the drive's rated torque, toward zero (never more than row k's)
    by_sync = {int(r["sync"]): r for r in rows_t}
    for k in range(n - 1):
        for leg in LEGS:
            rated = meta["drives"][f"hip_{leg}"]["rated_torque_nm"]
            sent = float(by_sync[trace["first_sync"] + k + 1][f"tau_command_{leg}"])
            tau = cols[f"tau_{leg}"][k]
            assert abs(sent) <= abs(tau) + 1e-9 and abs(tau - sent) < rated / 1000 + 1e-9

    # the session trace: the same rows from session_first_sync on
    rc_s, s_s, rows_s = _replay(session)
    assert s_s["errors"] == [] and s_s["faults"] == [] and rc_s == 0
    assert _assert_rows_equal(cols, rows_s, trace["session_first_sync"]) >= 0.9 * 2 * n
    assert s_s["syncs"] > s_t["syncs"]  # the shutdown's SYNCs are only in the session's
    for node in ("1", "2"):
        counts = s_s["nodes"][node]
        assert counts["rpdo1"] == counts["tpdo2"] == s_s["syncs"]
        assert counts["sdo_request"] == counts["sdo_answer"] > 40
    # hip_left (node 2) left out the TPDO1s dropped, hip_right none
    assert s_s["nodes"]["1"]["tpdo1"] == s_s["syncs"] > s_s["nodes"]["2"]["tpdo1"]


def _same_fault(meta: dict, summary: dict, first_sync: int, kind: str) -> dict:
    recorded = [f for f in meta["faults"] if f["kind"] == kind]
    assert recorded, meta["faults"]
    replayed = [f for f in summary["faults"] if f["kind"] == kind]
    assert replayed, summary["faults"]
    rf, pf = recorded[0], replayed[0]
    assert pf["reason"] == rf["message"]
    assert pf["t"] == pytest.approx(rf["t"], abs=1e-9)
    # the recording's t is loop cycles since the start: row round(t / dt)
    assert pf["sync"] == first_sync + round(rf["t"] / DT)
    return pf


def test_an_emcy_fault_replays_as_the_same_fault_at_the_same_sync(tmp_path) -> None:
    rc, cols, meta, _ = _can_run(
        tmp_path, 0.8, inject=lambda sim: sim.drive("hip_left").raise_emcy(0x2310), at=0.3
    )
    assert rc == 1
    rc_r, summary, rows = _replay(tmp_path / meta["trace"]["file"])
    assert rc_r == 1  # a trace that holds a fault exits non-zero, like the run
    # the rows after the fault too: hip_left in Fault (its feedback unused, q held)
    assert 0 < _assert_rows_equal(cols, rows, meta["trace"]["first_sync"]) < 2 * len(cols["t"])
    f = _same_fault(meta, summary, meta["trace"]["first_sync"], "emcy")
    assert "0x2310" in f["reason"] and f["joint"] == "hip_left"
    # and everything the run latched, in the same order
    assert [x["reason"] for x in summary["faults"]] == [x["message"] for x in meta["faults"]]


def test_a_heartbeat_loss_replays_as_the_same_fault_at_the_same_sync(tmp_path) -> None:
    rc, _cols, meta, session = _can_run(
        tmp_path, 1.0, inject=lambda sim: sim.drive("hip_right").stop_heartbeat(), at=0.2
    )
    assert rc == 1
    for trace, first in ((tmp_path / meta["trace"]["file"], meta["trace"]["first_sync"]),
                         (session, meta["trace"]["session_first_sync"])):  # fmt: skip
        rc_r, summary, _ = _replay(trace)
        assert rc_r == 1
        f = _same_fault(meta, summary, first, "heartbeat")
        assert f["joint"] == "hip_right" and "no heartbeat for" in f["reason"]


def test_the_sim_traces_too_and_replays_exactly(tmp_path) -> None:
    # hardware.kind = sim: the same DriveNetwork on the simulator's bus, synchronous
    trace, rec = tmp_path / "s.blf", tmp_path / "r.csv"
    rc = main(["run", "--duration", "0.5", "--scenario", "walk",
               "--set", f"hardware.can.trace={trace}", "--record", str(rec)])  # fmt: skip
    assert rc == 0
    cols, meta = read_recording(rec)
    out = tmp_path / "fb.csv"
    rc, text = _main_stdout(["replay-can", str(trace), "--out", str(out), "--json"])
    assert rc == 0 and json.loads(text)["faults"] == []
    rows = list(csv.DictReader(out.open()))
    assert _assert_rows_equal(cols, rows, meta["trace"]["session_first_sync"]) == 2 * 500


def _sim_trace(tmp_path: Path, seconds: float = 0.5) -> Path:
    trace = tmp_path / "s.blf"
    assert main(["run", "--duration", str(seconds), "--set", f"hardware.can.trace={trace}"]) == 0
    return trace


def test_a_truncated_trace_replays_up_to_where_it_ends(tmp_path, capsys) -> None:
    trace = _sim_trace(tmp_path, 3.0)
    data = trace.read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) // 2 + 7])  # in the middle of a container
    capsys.readouterr()
    rc = main(["replay-can", str(cut)])
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    assert "the trace ends early" in out.out
    assert rc == 0  # what was there is clean
    full = main(["replay-can", str(trace), "--json"])
    assert full == 0
    whole = json.loads(capsys.readouterr().out)
    rc, text = _main_stdout(["replay-can", str(cut), "--json"])
    part = json.loads(text)
    assert 0 < part["syncs"] < whole["syncs"] and part["truncated"]


def test_foreign_frames_and_files_that_are_no_trace_give_a_clear_summary(tmp_path, capsys) -> None:
    foreign = tmp_path / "other.blf"
    writer = can.Logger(str(foreign))
    for i in range(50):  # another device's traffic: extended ids, an error frame, node 99
        t = i * 0.01
        for cob, ext, data in ((0x18FF0000 + i, True, b"\x01\x02"), (0x180 + 99, False, bytes(8))):
            msg = can.Message(arbitration_id=cob, data=data, is_extended_id=ext, timestamp=t)
            writer.on_message_received(msg)
    writer.on_message_received(can.Message(is_error_frame=True, timestamp=1.0))
    writer.stop()
    rc, text = _main_stdout(["replay-can", str(foreign), "--json"])
    s = json.loads(text)
    assert rc == 2
    assert s["frames"] == 101 and s["foreign_frames"] == 101 and s["syncs"] == 0
    assert any("no SYNC" in e for e in s["errors"])

    garbage = tmp_path / "garbage.blf"
    garbage.write_bytes(os.urandom(4096))
    unknown = tmp_path / "trace.xyz"
    unknown.write_text("not a trace\n")
    for path, says in ((garbage, "cannot read it as a CAN trace"),
                       (unknown, "cannot read it as a CAN trace"),
                       (tmp_path / "missing.blf", "no such file")):  # fmt: skip
        capsys.readouterr()
        assert main(["replay-can", str(path)]) == 2
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err, err


def test_a_malformed_master_frame_is_counted_not_a_traceback(tmp_path) -> None:
    trace = _sim_trace(tmp_path)
    frames = list(can.LogReader(str(trace)))
    spoiled = tmp_path / "spoiled.blf"
    writer = can.Logger(str(spoiled))
    bad = 0
    for m in frames:
        if m.arbitration_id == 0x201 and bad < 3:
            m = can.Message(arbitration_id=0x201, data=b"\x0f", timestamp=m.timestamp,
                            is_extended_id=False, is_rx=False)  # fmt: skip
            bad += 1
        if m.arbitration_id == 0x181 and bad == 3:  # a TPDO1 of 3 bytes, in the loop
            m = can.Message(arbitration_id=0x181, data=b"\x00\x01\x02", timestamp=m.timestamp,
                            is_extended_id=False)  # fmt: skip
            bad += 1
        writer.on_message_received(m)
    writer.stop()
    rc, text = _main_stdout(["replay-can", str(spoiled), "--json"])
    s = json.loads(text)
    assert s["malformed_frames"] == 3
    # the short TPDO1 is what the master itself reports as a bus fault
    assert rc == 1 and any("TPDO1 (0x181) has 3 bytes" in f["reason"] for f in s["faults"])


def test_a_killed_run_leaves_a_trace_readable_up_to_its_last_container(tmp_path) -> None:
    """kill -9: no close, so the BLF header keeps its zero counts and the frames not yet
    written (the writer thread's queue, the container being filled: at most 128 KiB of
    frames) are lost; python-can reads what was written before the kill, and replay-can
    replays it and says the file was never closed."""
    trace = tmp_path / "killed.blf"
    cmd = [sys.executable, "-m", "app.cli", "run", "--duration", "60", "--realtime",
           "--set", f"hardware.can.trace={trace}"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        # two containers at least: about 4 s of a 1 kHz exchange of two drives
        while time.monotonic() < deadline and (
            not trace.exists() or trace.stat().st_size < 150_000
        ):
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    frames = list(can.LogReader(str(trace)))  # no exception for the cut tail
    assert len(frames) > 1000, trace.stat().st_size
    rc, text = _main_stdout(["replay-can", str(trace), "--json"])
    s = json.loads(text)
    assert s["errors"] == [] and s["syncs"] > 500, s
    assert "never closed" in s["truncated"], s
    # a paced run on a loaded machine may fault on its own (the drive's 0x1016 watch of
    # a host that stalled): the replay then says so, as the run would have
    assert rc == (1 if s["faults"] else 0), s


def test_sigterm_closes_the_trace_whole(tmp_path) -> None:
    trace = tmp_path / "term.blf"
    cmd = [sys.executable, "-m", "app.cli", "run", "--duration", "60", "--realtime",
           "--set", f"hardware.can.trace={trace}"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not trace.exists() or trace.stat().st_size < 1000):
        time.sleep(0.1)
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signal.SIGTERM, err
    reader = can.BLFReader(str(trace))
    frames = list(reader)
    assert reader.object_count == len(frames)  # the header was written on close
    # and the file ends with the shutdown (controlword disable voltage, then NMT
    # pre-operational to all): nothing was left in the writer's buffer
    tail = [(m.arbitration_id, bytes(m.data)) for m in frames[-40:]]
    assert (0x201, struct.pack("<Hh", 0, 0)) in tail
    assert tail[-1] == (od.NMT_COB_ID, bytes([0x80, 0]))


def test_serve_links_each_trials_trace_and_serves_it(serve, tmp_path) -> None:
    import httpx

    from tests.conftest import wait_for

    session = tmp_path / "session.blf"
    # a lenient heartbeat: the drives must not fault because a loaded machine stalled
    # the loop (the code path, not the timing of a shared machine)
    server = serve("--set", f"hardware.can.trace={session}", "--set", SERVE_HEARTBEAT)
    with httpx.Client(base_url=server.api, timeout=10) as api:
        got = []
        for _ in range(2):  # two trials: each its own trace, from its own first row
            rec = api.post("/api/recordings", json={"notes": "traced"}).json()
            t0 = api.get("/api/state").json()["t"]
            wait_for(lambda t0=t0: api.get("/api/state").json()["t"] > t0 + 0.5, timeout=30)
            api.post(f"/api/recordings/{rec['id']}/stop").raise_for_status()
            done = api.get(f"/api/recordings/{rec['id']}").json()
            assert done["files"]["trace"] == f"trial-{rec['id']:04d}.blf"
            assert done["urls"]["trace"] == f"/api/recordings/{rec['id']}/trace.blf"
            r = api.get(done["urls"]["trace"])
            assert r.status_code == 200, r.text
            assert r.headers["content-type"] == "application/octet-stream"
            trace = tmp_path / f"got-{rec['id']}.blf"
            trace.write_bytes(r.content)
            csv_path = tmp_path / f"got-{rec['id']}.csv"
            csv_path.write_bytes(api.get(done["urls"]["csv"]).content)
            meta = api.get(done["urls"]["json_sidecar"]).json()
            assert meta["trace"]["file"] == done["files"]["trace"]
            got.append((trace, csv_path, meta))
        missing = api.get("/api/recordings/999/trace.blf")
        assert missing.status_code == 404
        # a trial whose trace is gone (deleted by hand): 404 naming it, not a 500
        (server.data_dir / "recordings" / got[0][2]["trace"]["file"]).unlink()
        gone = api.get(f"/api/recordings/{got[0][2]['recording_id']}/trace.blf")
        assert gone.status_code == 404 and "trace.blf is not available" in gone.text
    # the serve's config: TEST_SET (500 Hz, ...) and the heartbeat; the simulator: the
    # exact split
    sets = [a for s in (*TEST_SET, SERVE_HEARTBEAT) for a in ("--set", s)]
    for trace, csv_path, meta in got:
        out = tmp_path / "fb.csv"
        rc, text = _main_stdout(["replay-can", str(trace), *sets, "--json", "--out", str(out)])
        s = json.loads(text)
        assert s["errors"] == [] and s["truncated"] is None, s
        cols = _csv_columns(csv_path)
        assert len(cols["t"]) > 200
        # the trial's replay counts loop time from its first row
        compared = _assert_rows_equal(
            cols, list(csv.DictReader(out.open())), meta["trace"]["first_sync"], cols["t"][0]
        )
        assert rc == (1 if s["faults"] else 0)
        if not s["faults"]:  # the drives ran throughout: every row, value for value
            assert compared == 2 * len(cols["t"])
    # Rows whose feedback the loop did not use (the drives faulted all the same: a
    # machine that stalled the loop for seconds) say nothing of the alignment; the
    # session trace does, faults or not:

    # The same rows in the session trace, frame for frame from session_first_sync on,
    # and at the loop's own time there (its t is the loop's cycle count since the start)
    server.stop()  # the session trace closed
    out = tmp_path / "session.feedback.csv"
    rc, text = _main_stdout(["replay-can", str(session), *sets, "--json", "--out", str(out)])
    s = json.loads(text)
    assert s["errors"] == [] and s["truncated"] is None, s
    by_sync = {int(r["sync"]): r for r in csv.DictReader(out.open())}
    session_frames = list(can.LogReader(str(session)))
    for trace, csv_path, meta in got:
        cols = _csv_columns(csv_path)
        first = meta["trace"]["session_first_sync"]
        for k, t in enumerate(cols["t"]):
            assert float(by_sync[first + k]["t"]) == pytest.approx(t, abs=1e-9), k
        trial = _from_sync(list(can.LogReader(str(trace))), meta["trace"]["first_sync"])
        ours = _from_sync(session_frames, first)[: len(trial)]
        assert len(trial) > 3 * len(cols["t"])
        assert [_key(m) for m in trial] == [_key(m) for m in ours]
        # stamped once, on the frame both files got (times relative to that first SYNC:
        # each file keeps its own start)
        for a, b in zip(trial, ours, strict=True):
            assert a.timestamp - trial[0].timestamp == pytest.approx(
                b.timestamp - ours[0].timestamp, abs=1e-6
            )


SERVE_HEARTBEAT = "hardware.heartbeat_ms=1000"  # the drives' watch of the host: 3 s


def _csv_columns(path: Path) -> dict[str, list[float]]:
    rows = list(csv.DictReader(path.open()))
    return {c: [float(r[c]) for r in rows] for c in rows[0]}


def _from_sync(frames: list[can.Message], n: int) -> list[can.Message]:
    """The frames from the n-th SYNC (counted from 1) on."""
    syncs = [i for i, m in enumerate(frames) if m.arbitration_id == od.SYNC_COB_ID]
    return frames[syncs[n - 1] :]


def _key(m: can.Message) -> tuple[int, bytes, bool]:
    return m.arbitration_id, bytes(m.data), m.is_rx


def test_a_config_with_other_node_ids_is_named_not_replayed_silently(tmp_path) -> None:
    trace = _sim_trace(tmp_path)
    rc, text = _main_stdout(["replay-can", str(trace), "--json",
                             "--set", "hardware.joints.hip_right.node_id=7"])  # fmt: skip
    s = json.loads(text)
    assert rc == 2
    assert s["errors"][0].startswith("node 7 (hip_right) has no frame in the trace")


def test_a_recording_named_like_the_session_trace_is_one_line_not_a_clobbered_file(
    tmp_path, capsys
) -> None:
    trace, rec = tmp_path / "same.blf", tmp_path / "same.csv"
    rc = main(["run", "--duration", "0.2", "--set", f"hardware.can.trace={trace}",
               "--record", str(rec)])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "trial trace" in err and "is hardware.can.trace" in err, err
    assert "Traceback" not in err
    assert len(list(can.LogReader(str(trace)))) > 100  # the session trace is whole


def test_the_replayed_master_is_the_recorded_one_cycle_for_cycle(tmp_path) -> None:
    """In process, against the drives answering from their own thread: the master's
    feedback at every SYNC (bring-up included) and its heartbeat watch at the end are
    the replay's, with TPDOs dropped (timeouts) and a heartbeat lost on the way."""
    from controller.canopen.network import DriveNetwork, NetworkSettings
    from controller.canopen.replay import replay_trace
    from controller.config import apply_patch

    channel, trace = f"test-state-{uuid.uuid4()}", tmp_path / "state.blf"
    p = apply_patch(Params(), {"hardware": {"kind": "can", "can": {
        "interface": "virtual", "channel": channel, "trace": str(trace)}}})  # fmt: skip
    seen: dict[int, dict] = {}
    with drives_on_a_bus(p, channel) as sim:
        bus = can.Bus(interface="virtual", channel=channel)
        # as controller/hardware.py opens real drives: heartbeats in real time
        net = DriveNetwork(bus, p.hardware.joints, NetworkSettings.of(p), clock=time.monotonic)
        cycle = net.cycle

        def recorded(torques):
            out = cycle(torques)
            seen[net.cycles] = {
                n: None if f is None else (f.q, f.q_motor, f.torque_actual, f.statusword, f.fresh)
                for n, f in out.items()
            }
            return out

        net.cycle = recorded  # bring-up's cycles too
        try:
            net.bring_up()
            for k in range(700):
                if k == 100:
                    sim.drive("hip_left").drop_tpdos(cycles=4, pdo=1)
                if k == 200:
                    sim.drive("hip_right").stop_heartbeat()
                net.cycle({"hip_right": 0.02, "hip_left": -0.02})
                time.sleep(0.001)
            watch = {d.name: (d.last_heartbeat, d.heartbeat_lost) for d in net.drives}
            events_lost = net.heartbeats.lost
        finally:
            assert net.trace is not None
            net.trace.close()  # the file whole, before close() adds its own frames
            net.close()
            bus.shutdown()
    result = replay_trace(trace, p)
    assert result.errors == [] and result.network is not None
    rows = {r.sync: r for r in result.rows}
    stale = 0
    for sync, fb in seen.items():
        got = {
            n: None if f is None else (f.q, f.q_motor, f.torque_actual, f.statusword, f.fresh)
            for n, f in rows[sync].feedback.items()
        }
        assert got == fb, sync
        stale += sum(1 for f in fb.values() if f is not None and not f[4])
    assert stale >= 4  # the dropped TPDOs
    replayed = {d.name: (d.last_heartbeat, d.heartbeat_lost) for d in result.network.drives}
    # the same verdicts; the times agree to within the SYNC's stamp (the trace's clock)
    # and the master's reading of its own clock at the top of that cycle
    assert {n: lost for n, (_, lost) in replayed.items()} == {
        n: lost for n, (_, lost) in watch.items()
    }
    for name, (t, _) in replayed.items():
        assert t == pytest.approx(watch[name][0], abs=1e-6), name
    assert events_lost == result.network.heartbeats.lost == 1


def test_a_trial_recorded_after_a_drive_faulted_replays_row_for_row(tmp_path) -> None:
    """The serve test's flake, deterministic: a drive that faulted before the recording
    started (there a loaded machine had stalled the loop past the drives' heartbeat
    watch). Every row of the trial then has that drive's q_M NaN and its last usable q
    held; its trial trace replays with the fault in each of those rows, on the same
    SYNCs, and the other drive's feedback value for value."""
    from controller.config import apply_patch
    from controller.hardware import build_controller

    session, rec = tmp_path / "s.blf", tmp_path / "trial.csv"
    p = apply_patch(Params(), {"hardware": {"can": {"trace": str(session)}}})
    loop, hw = build_controller(p, scenario="walk", duration=1.0)

    def on_cycle(k: int) -> None:
        if k == 50:
            hw.sim.drive("hip_left").raise_emcy(0x2310)
        elif k == 100:  # between two cycles, as the mailbox takes a "record"
            loop.start_recording(rec, {"source": "test"})
        elif k == 700:
            loop.stop_recording()

    try:
        loop.run_for(0.8, on_cycle=on_cycle)
    finally:
        loop.close()
    cols, meta = read_recording(rec)
    assert len(cols["t"]) == 600 and cols["t"][0] == pytest.approx(0.101, abs=1e-9)
    assert not any(math.isfinite(x) for x in cols["q_motor_left"])  # faulted throughout
    trace = meta["trace"]
    out = tmp_path / "fb.csv"
    rc, text = _main_stdout(["replay-can", str(tmp_path / trace["file"]), "--json",
                             "--out", str(out)])  # fmt: skip
    assert json.loads(text)["errors"] == [] and rc == 1  # the fault, in the trace
    rows = list(csv.DictReader(out.open()))
    assert _assert_rows_equal(cols, rows, trace["first_sync"], cols["t"][0]) == 600  # right
    # and in the session trace, at the loop's own time
    rc, text = _main_stdout(["replay-can", str(session), "--json", "--out", str(out)])
    rows = list(csv.DictReader(out.open()))
    assert _assert_rows_equal(cols, rows, trace["session_first_sync"]) == 600


def test_a_trace_whose_bring_up_stopped_at_an_sdo_abort_says_so(tmp_path) -> None:
    # replay-can called such a trace clean (exit 0, no fault, no error): the loop never
    # ran, and the drive's refusal is what the trace shows
    from controller.sim.od import SdoAbort

    def refuse_the_mode(sim) -> None:
        od_ = sim.drive(1).od
        write = od_.decode_write

        def decode_write(index: int, subindex: int, data: bytes) -> int:
            if (index, subindex) == (0x6060, 0):
                raise SdoAbort(0x0609_0030)  # value range of parameter exceeded
            return write(index, subindex, data)

        od_.decode_write = decode_write

    channel = f"test-replay-{uuid.uuid4()}"
    session = tmp_path / "session.blf"
    with drives_on_a_bus(Params(), channel, prepare=refuse_the_mode):
        rc = main(["run", "--hardware", "can", "--set", "hardware.can.interface=virtual",
                   "--set", f"hardware.can.channel={channel}", *LENIENT,
                   "--set", f"hardware.can.trace={session}", "--duration", "0.5"])  # fmt: skip
    assert rc != 0
    rc, text = _main_stdout(["replay-can", str(session), "--json"])
    s = json.loads(text)
    assert rc == 1, s
    assert s["loop_cycles"] == 0
    assert s["sdo_aborts"] and s["sdo_aborts"][0].startswith("node 1: 0x6060:00: ")
    assert "0x06090030" in s["sdo_aborts"][0]
