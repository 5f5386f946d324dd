"""MCAP export: read back with mcap's own reader and compare with the recording."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from controller.config import Params
from controller.law import ControlLaw
from controller.mcap_export import export_mcap, main
from controller.recording import RecordingError, RecordingWriter, leg_signals, read_recording


@pytest.fixture()
def recording(tmp_path):
    params = Params()
    law = ControlLaw(params)
    path = tmp_path / "trial.csv"
    t_offset = 12.5  # the loop's clock had been running before the recording started
    with RecordingWriter(path, params.oscillator.n, ["right", "left"],
                         {"config": params, "subject": "S03"}) as rec:  # fmt: skip
        for k in range(600):
            t = t_offset + k * 0.001
            q = {"hip_right": 0.3 * math.sin(5.0 * t), "hip_left": 0.3 * math.cos(5.0 * t)}
            if k == 300:
                q["hip_left"] = math.nan  # lost feedback: recorded as NaN
            out = law.step(q, {n: v - 0.002 for n, v in q.items()})
            rec.append(t, {"right": out["hip_right"], "left": out["hip_left"]})
            if k == 100:
                rec.log_change(t, "assistance.k_a", 0.7, 0.9, "gui")
            if k == 400:
                rec.log_fault(t, "stale_feedback", "hip_left: no feedback for 3 cycles")
    return path


def _read(path):
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [
            (ch.topic, sch, msg.log_time, json.loads(msg.data))
            for sch, ch, msg in reader.iter_messages(log_time_order=True)
        ]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return summary, messages, metadata


def test_export_reads_back_with_the_mcap_reader(tmp_path, recording):
    out = export_mcap(recording, tmp_path / "trial.mcap")
    data, meta = read_recording(recording)
    summary, messages, metadata = _read(out)
    topics = {c.topic: c for c in summary.channels.values()}
    assert set(topics) == {"/leg/right", "/leg/left", "/events", "/log"}
    assert all(c.message_encoding == "json" for c in topics.values())
    for sch in summary.schemas.values():
        assert sch.encoding == "jsonschema"
        schema = json.loads(sch.data)
        assert schema["type"] == "object" and "properties" in schema
    counts = {c.topic: summary.statistics.channel_message_counts.get(cid, 0)
              for cid, c in summary.channels.items()}  # fmt: skip
    assert counts == {"/leg/right": 600, "/leg/left": 600, "/events": 2, "/log": 2}

    start_ns = round(meta["start_wall"] * 1e9)
    t = data["t"]
    for leg in ("right", "left"):
        msgs = [(lt, m) for topic, _, lt, m in messages if topic == f"/leg/{leg}"]
        assert len(msgs) == 600
        log_times = np.array([lt for lt, _ in msgs])
        expected_ns = start_ns + np.rint((t - t[0]) * 1e9)
        assert np.max(np.abs(log_times - expected_ns)) <= 2  # ns
        assert all(m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] == lt for lt, m in msgs)
        for name in leg_signals(4):
            if name.startswith("alpha"):
                got = np.array([m["alpha"][int(name[5:])] for _, m in msgs], dtype=float)
            elif name == "assist":
                got = np.array([m["assist"] for _, m in msgs], dtype=float)
            else:
                got = np.array([np.nan if m[name] is None else m[name] for _, m in msgs])
            ref = data[f"{name}_{leg}"]
            assert np.array_equal(got, ref, equal_nan=True), (leg, name)
        assert np.array_equal([m["t"] for _, m in msgs], t)
    nan_msg = [m for topic, _, _, m in messages if topic == "/leg/left"][300]
    assert nan_msg["q"] is None and nan_msg["tau"] == 0.0

    events = [m for topic, _, _, m in messages if topic == "/events"]
    assert events[0] | {"timestamp": None} == {
        "timestamp": None, "t": t[100], "kind": "change", "key": "assistance.k_a",
        "old": 0.7, "new": 0.9, "source": "gui",
    }  # fmt: skip
    assert events[1]["kind"] == "fault" and events[1]["fault"] == "stale_feedback"
    assert events[1]["t"] == t[400]
    # the same events as Foxglove's own log message, which its Log panel shows as it is
    log_schema = next(s for s in summary.schemas.values() if s.name == "foxglove.Log")
    assert topics["/log"].schema_id == log_schema.id
    logs = [(lt, m) for topic, _, lt, m in messages if topic == "/log"]
    assert [m["level"] for _, m in logs] == [2, 4]  # foxglove.LogLevel INFO, ERROR
    assert logs[0][1]["message"] == "assistance.k_a: 0.7 -> 0.9 (by gui)"
    assert logs[1][1]["message"] == "fault stale_feedback: hip_left: no feedback for 3 cycles"
    assert all(m["name"] == "exoassist" for _, m in logs)
    ev_times = [lt for topic, _, lt, _ in messages if topic == "/events"]
    assert [lt for lt, _ in logs] == ev_times
    assert all(m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] == lt for lt, m in logs)
    assert metadata["recording"]["subject"] == "S03"
    assert json.loads(metadata["config"]["assistance"])["k_a"] == Params().assistance.k_a


def test_bad_input_leaves_no_file(tmp_path, recording, capsys):
    plain = tmp_path / "angles.csv"
    plain.write_text("t,q_right\n0,0.1\n")
    with pytest.raises(ValueError, match=r"must end in \.mcap"):
        export_mcap(recording, tmp_path / "x.json")
    with pytest.raises(RecordingError, match="not a recording header"):
        export_mcap(plain, tmp_path / "x.mcap")
    assert main([str(tmp_path / "missing.csv"), str(tmp_path / "x.mcap")]) == 2
    assert "file not found" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["angles.csv", "trial.csv", "trial.meta.json"]
    )


def _lines(path) -> list[str]:
    return path.read_text().splitlines(keepends=True)


def _set_t(lines: list[str], k: int, value: str) -> str:
    """The CSV with the t cell of data row k (0 = first row, -1 = last) replaced."""
    out = list(lines)
    row = k + 1 if k >= 0 else k
    out[row] = value + out[row][out[row].index(",") :]
    return "".join(out)


def _sidecar(recording, **changes) -> str:
    meta = json.loads((recording.with_name("trial.meta.json")).read_text())
    return json.dumps({**meta, **changes})


BAD_RECORDINGS = {
    # a t that is no time: struct.error / OverflowError tracebacks before
    "inf t last": (lambda r: _set_t(_lines(r), -1, "inf"), None,
                   "line 601, column t: inf is not a time"),
    "huge t last": (lambda r: _set_t(_lines(r), -1, "1e300"), None,
                    "line 601, column t: 1e+300 is not a time"),
    "negative t first": (lambda r: _set_t(_lines(r), 0, "-1e300"), None,
                         "line 2, column t: -1e+300 is not a time"),
    # a sidecar that disagrees with the header (the columns): KeyError before
    "n 99": (None, lambda r: _sidecar(r, n=99), "the sidecar's n 99 does not match the header's 4"),
    "legs x": (None, lambda r: _sidecar(r, legs=["x"]), "the sidecar's legs ['x'] do not match"),
    "legs str": (None, lambda r: _sidecar(r, legs="right"), "the sidecar's legs 'right' do not"),
    "start_wall 1e300": (None, lambda r: _sidecar(r, start_wall=1e300),
                         "start_wall 1e+300 is not a Unix time"),
    # exported as an empty file before, where report and replay refuse it
    "header only": (lambda r: _lines(r)[0], None,
                    "no data rows, only the header; at least 2 are needed"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_RECORDINGS))
def test_export_refuses_a_bad_recording_with_one_line(tmp_path, recording, capsys, case):
    from app.cli import main as cli

    csv_text, meta_text, message = BAD_RECORDINGS[case]
    if csv_text is not None:
        recording.write_text(csv_text(recording))
    if meta_text is not None:
        recording.with_name("trial.meta.json").write_text(meta_text(recording))
    out = tmp_path / "x.mcap"
    assert cli(["export", str(recording), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("exoassist export: error: ") and message in err, err
    assert len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["trial.csv", "trial.meta.json"]


def test_export_refuses_a_folder_or_the_input_as_output(tmp_path, recording, capsys):
    from app.cli import main as cli

    (tmp_path / "x.mcap").mkdir()
    assert cli(["export", str(recording), "--out", str(tmp_path / "x.mcap")]) == 2
    assert "x.mcap: is a folder" in capsys.readouterr().err
    odd = tmp_path / "odd.mcap"  # a recording under an odd name: not replaced by its export
    odd.write_bytes(recording.read_bytes())
    assert cli(["export", str(odd), "--out", str(odd)]) == 2
    assert "would overwrite the input" in capsys.readouterr().err
    assert odd.read_bytes() == recording.read_bytes()
