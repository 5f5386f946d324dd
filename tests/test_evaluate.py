"""`exoassist evaluate`: the three modes and the pendulum side by side, or recordings."""

from __future__ import annotations

import contextlib
import io
import json

from app.cli import main


def _main(*argv: str) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(list(argv))
    return rc, out.getvalue()


def test_evaluate_prints_a_table_and_writes_json_and_a_figure(tmp_path) -> None:
    js, fig = tmp_path / "ev.json", tmp_path / "ev.png"
    rc, text = _main("evaluate", "--duration", "4", "--json", str(js), "--figure", str(fig))
    assert rc == 0
    assert "cuff torque RMS" in text and "transparent" in text.splitlines()[0]
    body = json.loads(js.read_text())
    assert set(body["modes"]) == {"passive", "transparent", "assist"}
    for mode in body["modes"].values():
        assert set(mode["measures"]) == {"right", "left"}
        assert mode["faults"] == []
    right = body["modes"]["assist"]["measures"]["right"]
    keys = ("interaction_rms", "chatter_rms", "chatter_hz", "delivered_fraction")
    keys += ("assist_power_w", "moment_rms", "positive_work_j", "metabolic_proxy_w")
    assert all(right[k] is not None for k in keys)
    # the paper's check: the transparent pendulum comes to rest near its equilibrium,
    # the passive one is held by the gear's friction far from it
    pend = body["pendulum"]
    assert abs(pend["transparent"]["rest_error_deg"]) < 1.0
    assert pend["passive"]["rest_error_deg"] > 5.0
    assert pend["transparent"]["overshoot_deg"] > 5.0  # it swung through
    s = body["summary"]
    assert s["cuff_transparent_over_passive"] < 0.25
    assert fig.stat().st_size > 10_000


def test_evaluate_takes_a_recording(tmp_path) -> None:
    rec = tmp_path / "r.csv"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", "--duration", "4", "--drive", "transparent", "--record", str(rec)]) == 0
    js = tmp_path / "r.json"
    rc, text = _main("evaluate", "--recording", str(rec), "--json", str(js))
    assert rc == 0 and "chatter" in text
    right = json.loads(js.read_text())["recordings"]["r.csv"]["measures"]["right"]
    # from a recording alone: no cuff sensor, no user's effort
    assert "interaction_rms" not in right and "moment_rms" not in right
    assert right["chatter_rms"] < 0.02 and 0.0 < right["play_usage"] < 1.5
    assert right["tau_actual_rms_error"] < 1e-3


def test_the_report_figure_shows_the_recordings_measures(tmp_path) -> None:
    import matplotlib.pyplot as plt

    from app.report import build_figure
    from controller.recording import read_recording

    rec = tmp_path / "r.csv"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", "--duration", "4", "--drive", "transparent", "--record", str(rec)]) == 0
    data, meta = read_recording(rec)
    fig = build_figure(data, meta)
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    plt.close(fig)
    assert sum("chatter" in t and "play usage" in t for t in texts) == 2  # one per leg


def test_evaluate_grid_runs_every_combination(tmp_path, capsys) -> None:
    js = tmp_path / "grid.json"
    # 5 s: the default (normalised) estimator assists once the angle has repeated for
    # about two strides, which 3 s (0.5 s standing, a 0.8 s start) do not hold
    argv = ["evaluate", "--duration", "5", "--json", str(js),
            "--grid", "assistance.k_a=0,0.5", "--grid", "transparency.d_t=0.1,0.2"]  # fmt: skip
    rc, text = _main(*argv)
    assert rc == 0
    rows = json.loads(js.read_text())["grid"]
    assert [r["set"] for r in rows] == [
        ["assistance.k_a=0", "transparency.d_t=0.1"],
        ["assistance.k_a=0", "transparency.d_t=0.2"],
        ["assistance.k_a=0.5", "transparency.d_t=0.1"],
        ["assistance.k_a=0.5", "transparency.d_t=0.2"],
    ]
    for r in rows:
        assert r["faults"] == [] and r["summary"]["chatter_transparent"] < 0.05
    # no assistance, nothing delivered; with it, most of it
    assert rows[0]["summary"]["delivered_fraction"] is None
    assert rows[2]["summary"]["delivered_fraction"] > 0.6
    assert "assistance.k_a=0.5 transparency.d_t=0.2" in text and "lower is better" in text
    # a value the config refuses: one line naming it, nothing run
    capsys.readouterr()
    assert main(["evaluate", "--grid", "assistance.k_a=0.5,11"]) == 2
    assert "--grid assistance.k_a=11" in capsys.readouterr().err


def test_a_grid_over_the_plant_runs_passive_for_each_plant(tmp_path) -> None:
    # a heavier rotor is harder to backdrive: the passive cuff torque, and with it the
    # transparent/passive ratio, must come from each plant's own passive run
    js = tmp_path / "grid.json"
    rc, _ = _main("evaluate", "--duration", "3", "--json", str(js),
                  "--grid", "sim.motor_inertia=6e-6,14e-6")  # fmt: skip
    assert rc == 0
    light, heavy = (r["summary"] for r in json.loads(js.read_text())["grid"])
    assert heavy["cuff_transparent_over_passive"] < 0.8 * light["cuff_transparent_over_passive"]


def _recording(path, rows: int = 1000) -> None:
    """A closed two-leg recording (with its sidecar) from the real law, 1 kHz."""
    import math

    from controller.config import Params
    from controller.law import ControlLaw
    from controller.recording import RecordingWriter

    params = Params()
    law = ControlLaw(params)
    with RecordingWriter(path, params.oscillator.n, ["right", "left"], {"config": params}) as rec:
        for k in range(rows):
            t = k * 0.001
            q = {"hip_right": 0.3 * math.sin(5.0 * t), "hip_left": 0.3 * math.cos(5.0 * t)}
            out = law.step(q, {n: v - 0.002 for n, v in q.items()})
            rec.append(t, {"right": out["hip_right"], "left": out["hip_left"]})


def _files(folder) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def test_bad_outputs_are_refused_before_any_work(tmp_path, capsys) -> None:
    """--json or --figure naming the input, its sidecar, a folder, the other output or
    a format that cannot be written: exit 2 before anything is written, inputs intact."""
    rec = tmp_path / "rec.csv"
    _recording(rec)
    (tmp_path / "adir").mkdir()
    (tmp_path / "x.json").mkdir()
    before = _files(tmp_path)
    cases = [
        (["--json", str(rec)], "must name a .json file"),
        (["--json", str(tmp_path / "rec.meta.json")], "would overwrite the sidecar of"),
        (["--json", str(tmp_path / "x.json")], "is a folder"),
        (["--json", str(tmp_path / "e.json"), "--figure", str(tmp_path / "f.txt")],
         "--figure must end in .png, .pdf, .svg"),
        (["--figure", str(rec)], "--figure must end in"),
        (["--figure", str(tmp_path / "adir" / "no" / "f.png")], "does not exist"),
    ]  # fmt: skip
    for argv, message in cases:
        capsys.readouterr()
        rc, text = _main("evaluate", "--recording", str(rec), *argv)
        err = capsys.readouterr().err
        assert rc == 2, (argv, err)
        assert err.startswith("exoassist evaluate: error: ") and message in err, (argv, err)
        assert text == ""  # refused before the table: no work done
        assert _files(tmp_path) == before, argv
    # the good paths: both written
    argv = ["--json", str(tmp_path / "e.json"), "--figure", str(tmp_path / "f.png")]
    assert _main("evaluate", "--recording", str(rec), *argv)[0] == 0
    assert json.loads((tmp_path / "e.json").read_text())["recordings"]["rec.csv"]
    assert (tmp_path / "f.png").read_bytes()[:4] == b"\x89PNG"


def test_a_bad_recording_exits_2_with_one_line(tmp_path, capsys) -> None:
    """Every recording the reader refuses (and a header-only one, as report, replay and
    export refuse it): `exoassist evaluate: error: FILE: reason`, exit 2, no JSON."""
    good = tmp_path / "good.csv"
    _recording(good, rows=50)
    text = good.read_text()
    header = text.splitlines()[0]
    bad = {
        "missing.csv": None,
        "empty.csv": "",
        "header.csv": header + "\n",
        "cut.csv": text[:-7],  # the sidecar (copied below) says it was closed
        "backwards.csv": text.replace("\n0.002000000,", "\n0.000500000,", 1),
        "inf_t.csv": text.replace("\n0.049000000,", "\ninf,", 1),
        "words.csv": text.replace("\n0.001000000,", "\nabc,", 1),
    }
    meta = (tmp_path / "good.meta.json").read_text()
    for name, body in bad.items():
        if body is not None:
            (tmp_path / name).write_text(body)
            (tmp_path / name.replace(".csv", ".meta.json")).write_text(meta)
    (tmp_path / "badside.csv").write_text(text)
    (tmp_path / "badside.meta.json").write_text("{not json")
    messages = {
        "missing.csv": "file not found",
        "empty.csv": "empty file",
        "header.csv": "no data rows, only the header; at least 2 are needed",
        "cut.csv": "line 51 is cut short",
        "backwards.csv": "t is not strictly increasing at line 4",
        "inf_t.csv": "line 51, column t: inf is not a time",
        "words.csv": "line 3, column t: 'abc' is not a number",
        "badside.csv": "unreadable sidecar",
        "": "is a folder, not a CSV file",
    }
    js = tmp_path / "e.json"
    for name, message in messages.items():
        capsys.readouterr()
        rc, _ = _main("evaluate", "--recording", str(tmp_path / name), "--json", str(js))
        err = capsys.readouterr().err
        assert rc == 2, (name, err)
        assert err.startswith("exoassist evaluate: error: ") and message in err, (name, err)
        assert "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert not js.exists()
