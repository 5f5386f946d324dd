"""`exoassist replay`: output columns and rows, equality with JointLaw, metrics, bad input."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from controller.config import apply_patch, load_params
from controller.law import JointLaw, TransparencyLaw
from controller.metrics import leg_metrics
from controller.recording import columns, format_rows, read_recording, sidecar_path
from controller.sim.gait import scenario, synthesize

TOL = 5.1e-10  # the CSV holds 9 decimals
ROOT = Path(__file__).resolve().parent.parent


def _write_csv(path, cols: dict[str, np.ndarray]) -> None:
    a = np.column_stack(list(cols.values()))
    path.write_bytes((",".join(cols) + "\n").encode() + format_rows(a, [False] * len(cols)))


def _direct(params, q: np.ndarray, q_motor: np.ndarray, leg: str) -> dict[str, np.ndarray]:
    """The reference: JointLaw stepped sample by sample, no CSV in between."""
    law = JointLaw(params, leg, hip=True)
    outs = [law.step(float(a), float(b)) for a, b in zip(q, q_motor, strict=True)]
    res = {
        name: np.array([getattr(o, name) for o in outs], dtype=float)
        for name in ("q", "q_motor", "qhat", "qpred", "p", "w", "omega", "tau_t", "tau_a", "tau")
    }
    res["assist"] = np.array([o.assist for o in outs], dtype=float)
    for i in range(params.oscillator.n + 1):
        res[f"alpha{i}"] = np.array([o.alpha[i] for o in outs])
    return res


@pytest.fixture(scope="module")
def walk():
    return synthesize(scenario("walk", 12.0, seed=4), 1000.0)


def test_replay_of_a_synthetic_walk_equals_the_law(tmp_path, walk, capsys):
    inp = tmp_path / "walk.csv"
    # an extra column, and no q_motor columns
    _write_csv(inp, {"t": walk.t, "speed": walk.speed, "q_right": walk.q["right"],
                     "q_left": walk.q["left"]})  # fmt: skip
    out, met = tmp_path / "out.csv", tmp_path / "out.json"
    assert main(["replay", str(inp), "--out", str(out), "--metrics", str(met)]) == 0
    assert "replayed 12000 samples at 1000 Hz" in capsys.readouterr().err  # a diagnostic
    params = load_params()
    n = params.oscillator.n
    header = out.read_text().split("\n", 1)[0].split(",")
    assert header == columns(n, ["right", "left"])
    data, meta = read_recording(out)
    assert len(data["t"]) == len(walk.t) == 12000
    assert np.max(np.abs(data["t"] - walk.t)) <= TOL
    assert meta["complete"] is True and meta["source"] == "replay"
    assert meta["config"]["oscillator"]["n"] == n
    metrics = json.loads(met.read_text())
    assert set(metrics) >= {"legs", "rate_hz", "samples", "duration"}
    assert metrics["rate_hz"] == 1000.0 and metrics["samples"] == 12000
    assert math.isclose(metrics["duration"], walk.t[-1] - walk.t[0], abs_tol=1e-9)
    assert metrics["q_motor"] == {"right": "q", "left": "q"}
    # the input as written (9 decimals) is what the law saw
    q_in = {leg: np.round(walk.q[leg], 9) for leg in ("right", "left")}
    # no motor angles: the replay runs the paper's transparency term, zero on q_M = q
    motorless = apply_patch(params, {"transparency": {"variant": "paper"}})
    for leg in ("right", "left"):
        ref = _direct(motorless, q_in[leg], q_in[leg], leg)
        for name, values in ref.items():
            assert np.max(np.abs(data[f"{name}_{leg}"] - values)) <= TOL, (leg, name)
        assert np.all(data[f"q_motor_{leg}"] == data[f"q_{leg}"])
        assert np.all(data[f"tau_t_{leg}"] == 0.0)  # q_motor = q: no transparency torque
        assert set(metrics["legs"][leg]) == {"onset_s", "rms_est_deg", "rms_pred_deg",
                                             "omega_final"}  # fmt: skip
        expected = leg_metrics(walk.t, ref["q"], ref["qhat"], ref["qpred"], ref["w"],
                               ref["omega"], params.assistance.horizon)  # fmt: skip
        for key, value in expected.items():
            assert metrics["legs"][leg][key] == pytest.approx(value, abs=1e-9), (leg, key)
        # the estimator learned the walk: an onset, a stride frequency near the truth
        assert metrics["legs"][leg]["onset_s"] is not None
        true_omega = 2 * math.pi * walk.freq[-1]
        assert abs(metrics["legs"][leg]["omega_final"] - true_omega) < 0.15 * true_omega


def test_q_motor_columns_single_leg_and_rate_from_t(tmp_path, walk):
    k = slice(0, 6000, 2)  # 500 Hz, left leg only, with the motor angle
    t = walk.t[k]
    q = walk.q["left"][k]
    qm = q - 0.004 * np.sin(3.0 * t)
    inp = tmp_path / "left.csv"
    _write_csv(inp, {"t": t, "q_left": q, "q_motor_left": qm})
    out, met = tmp_path / "o.csv", tmp_path / "o.json"
    assert main(["replay", str(inp), "--out", str(out), "--metrics", str(met)]) == 0
    data, meta = read_recording(out)
    assert list(data) == columns(load_params().oscillator.n, ["left"])
    metrics = json.loads(met.read_text())
    assert metrics["rate_hz"] == pytest.approx(500.0, rel=1e-9)
    assert list(metrics["legs"]) == ["left"] and metrics["q_motor"] == {"left": "q_motor_left"}
    params = apply_patch(load_params(), {"control": {"rate_hz": metrics["rate_hz"]}})
    ref = _direct(params, np.round(q, 9), np.round(qm, 9), "left")
    for name, values in ref.items():
        assert np.max(np.abs(data[f"{name}_left"] - values)) <= TOL, name
    # with motor angles the configured (damped) transparency runs on them
    law = TransparencyLaw(params, 1.0 / params.control.rate_hz)
    cmd = data["w_left"] * data["tau_a_left"] * data["assist_left"]
    # the assistance as applied: w_A tau_A through the first-order smoothing
    dt = 1.0 / params.control.rate_hz
    gain, u, applied = dt / (params.assistance.smoothing_tau + dt), 0.0, []
    for c in cmd:
        u += gain * (c - u)
        applied.append(u)
    rows = zip(data["q_left"], data["q_motor_left"], applied, strict=True)
    expected = [law.torque(a, b, c) for a, b, c in rows]
    assert np.allclose(data["tau_t_left"], expected, atol=1e-8)
    assert meta["config"]["control"]["rate_hz"] == pytest.approx(500.0)


def test_text_in_an_ignored_column_is_fine(tmp_path):
    inp = tmp_path / "notes.csv"
    inp.write_text("t,note,q_right\n" + "".join(f"{k / 1000},step {k},0.1\n" for k in range(50)))
    out = tmp_path / "o.csv"
    assert main(["replay", str(inp), "--out", str(out), "--quiet"]) == 0
    data, _ = read_recording(out)
    assert len(data["t"]) == 50 and np.all(data["q_right"] == 0.1)


def test_jitter_within_tolerance_is_accepted(tmp_path):
    rng = np.random.default_rng(1)
    t = np.arange(2000) * 1e-3 + rng.uniform(-1e-4, 1e-4, 2000)  # ±10 % of a period
    inp = tmp_path / "jitter.csv"
    _write_csv(inp, {"t": t, "q_right": 0.3 * np.sin(5.0 * t)})
    out = tmp_path / "o.csv"
    assert main(["replay", str(inp), "--out", str(out), "--quiet"]) == 0
    data, meta = read_recording(out)
    assert np.max(np.abs(data["t"] - t)) <= TOL  # the recorded times are kept
    assert meta["metrics"]["rate_hz"] == 1000.0  # within 0.5 % of the config: its rate


HEADER = "t,q_right,q_left\n"
GOOD = [f"{k * 0.001:.3f},0.1,0.2\n" for k in range(5)]

BAD_INPUTS = {
    "empty": ("", "empty file"),
    "header only": (HEADER, "no data rows, only the header; at least 2 are needed"),
    "one row": (HEADER + GOOD[0], "1 data row; at least 2 are needed"),
    "no t": ("time,q_right\n0,0.1\n0.001,0.1\n", "no 't' column"),
    "no q": ("t,q_knee\n0,0.1\n0.001,0.1\n", "needs a q_right and/or a q_left column"),
    "nan": (HEADER + "".join(GOOD[:3]) + "0.003,nan,0.2\n", "line 5, column q_right: nan is not"),
    "inf": (HEADER + "".join(GOOD[:2]) + "0.002,0.1,-inf\n", "line 4, column q_left: -inf is not"),
    "text": (HEADER + "".join(GOOD[:2]) + "0.002,abc,0.2\n", "line 4, column q_right: 'abc'"),
    "empty cell": (HEADER + GOOD[0] + "0.001,,0.2\n", "line 3, column q_right: an empty cell"),
    "ragged": (HEADER + GOOD[0] + "0.001,0.1\n", "line 3: 2 cells, the header has 3"),
    "backwards": (HEADER + "".join(GOOD[:3]) + "0.001,0.1,0.2\n",
                  "not strictly increasing at line 5 (0.002 then 0.001)"),
    "repeated t": (HEADER + GOOD[0] + GOOD[0], "not strictly increasing at line 3"),
    "gap": (HEADER + "".join(GOOD) + "0.006,0.1,0.2\n0.007,0.1,0.2\n",
            "irregular sampling at line 7: step 2 ms, median step 1 ms"),
    "too slow": (HEADER + "0,0.1,0.2\n0.1,0.1,0.2\n0.2,0.1,0.2\n",
                 "sample rate 10 Hz is not usable"),
    "duplicate": ("t,q_right,q_right\n0,1,1\n0.001,1,1\n", "duplicate columns q_right"),
    "text in q": ("t,note,q_right\n0,ok,0.1\n0.001,fine,abc\n",
                  "line 3, column q_right: 'abc' is not a number"),
    "binary": ("t,q_right\n\x00\x01\x02,\xff\n", "is not a number"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_exits_2_with_a_message_and_writes_nothing(tmp_path, capsys, case):
    text, message = BAD_INPUTS[case]
    inp = tmp_path / "in.csv"
    inp.write_text(text)
    out, met = tmp_path / "out.csv", tmp_path / "out.json"
    assert main(["replay", str(inp), "--out", str(out), "--metrics", str(met)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("exoassist replay: error: ")
    assert message in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]


def test_bad_input_leaves_earlier_outputs_untouched(tmp_path, capsys):
    inp = tmp_path / "in.csv"
    inp.write_text(HEADER + "".join(GOOD[:2]) + "0.002,nan,0.2\n")
    old = {"out.csv": "old recording\n", "out.meta.json": "{}\n", "out.json": "{}\n"}
    for name, text in old.items():
        (tmp_path / name).write_text(text)
    argv = ["replay", str(inp), "--out", str(tmp_path / "out.csv"), "--metrics"]
    assert main([*argv, str(tmp_path / "out.json")]) == 2
    assert "is not finite" in capsys.readouterr().err
    assert {name: (tmp_path / name).read_text() for name in old} == old
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*old, "in.csv"])


def test_bad_paths_exit_2_and_write_nothing(tmp_path, capsys):
    inp = tmp_path / "in.csv"
    inp.write_text(HEADER + "".join(GOOD))
    cases = [
        ([str(tmp_path / "missing.csv"), "--out", str(tmp_path / "o.csv")], "file not found"),
        ([str(tmp_path), "--out", str(tmp_path / "o.csv")], "is a folder"),
        ([str(inp), "--out", str(tmp_path / "nodir" / "o.csv")], "does not exist"),
        ([str(inp), "--out", str(inp)], "would overwrite the input"),
        ([str(inp), "--out", str(tmp_path / "o.csv"), "--metrics", str(tmp_path / "o.meta.json")],
         "the outputs collide"),
    ]  # fmt: skip
    for argv, message in cases:
        assert main(["replay", *argv]) == 2, argv
        assert message in capsys.readouterr().err, argv
        assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv"]
    assert inp.read_text() == HEADER + "".join(GOOD)
    # and the good file replays, writing exactly the three outputs
    out = tmp_path / "o.csv"
    assert main(["replay", str(inp), "--out", str(out), "--metrics", str(tmp_path / "m.json")]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv", "m.json", "o.csv",
                                                           "o.meta.json"]  # fmt: skip
    assert sidecar_path(out).exists()


def test_outputs_never_replace_the_inputs_sidecar(tmp_path, capsys):
    """--out rec.csv.gz writes rec.meta.json, the sidecar of rec.csv; --metrics can name
    it too: both refused before anything is written, the input's files untouched."""
    inp = tmp_path / "rec.csv"
    inp.write_text(HEADER + "".join(GOOD))
    side = sidecar_path(inp)
    side.write_text('{"subject": "S01"}\n')
    cases = [
        ["--out", str(tmp_path / "rec.csv.gz")],
        ["--out", str(tmp_path / "o.csv"), "--metrics", str(side)],
        ["--out", str(tmp_path / "o.csv"), "--metrics", str(tmp_path / "rec.blf")],
    ]
    for argv in cases:
        assert main(["replay", str(inp), *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("exoassist replay: error: ") and "would overwrite the" in err, err
        assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.csv", "rec.meta.json"], argv
    assert side.read_text() == '{"subject": "S01"}\n'
    assert inp.read_text() == HEADER + "".join(GOOD)


def test_a_cut_last_line_is_dropped_or_refused_as_the_recording_reader_does(tmp_path, capsys):
    """A last line without its newline may hold a number cut in the middle ("0.2" of
    "0.25"): dropped when no sidecar says the file was closed (read_recording drops it
    after a crash), refused when one does; never replayed as a value."""
    inp = tmp_path / "in.csv"
    inp.write_text(HEADER + "".join(GOOD) + "0.005,0.1,0.2")  # cut before the row's end
    met = tmp_path / "m.json"
    assert main(["replay", str(inp), "--out", str(tmp_path / "o.csv"), "--metrics", str(met)]) == 0
    assert json.loads(met.read_text())["samples"] == len(GOOD)
    data, _ = read_recording(tmp_path / "o.csv")
    assert len(data["t"]) == len(GOOD) and data["t"][-1] == pytest.approx(0.004)
    for name in ("o.csv", "o.meta.json", "m.json"):
        (tmp_path / name).unlink()
    sidecar_path(inp).write_text('{"complete": true}\n')
    assert main(["replay", str(inp), "--out", str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "line 7 is cut short (no end of line), but the sidecar says" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.csv", "in.meta.json"]


def test_second_leg_in_a_worker_process_gives_the_same_result():
    """Long two-leg inputs replay the left leg in a forked worker: the same numbers.

    Run in a fresh interpreter: the worker path is (by design) off in a process that has
    other threads, which an earlier test of the suite may have left behind."""
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one usable core: the worker path is off by design")
    code = textwrap.dedent(
        f"""
        import os, sys
        sys.path.insert(0, {str(ROOT)!r})
        import numpy as np
        from controller import replay as rp
        from controller.config import load_params
        from controller.sim.gait import scenario, synthesize
        n = rp.PARALLEL_MIN_SAMPLES + 1000
        assert rp._worker_allowed(n, 2), "the worker path should be used here"
        walk = synthesize(scenario("walk", n / 1000.0, seed=9), 1000.0)
        inp = rp.ReplayInput(t=walk.t, q=dict(walk.q), q_motor=dict(walk.q),
                             q_motor_from={{"right": "q", "left": "q"}})
        params = load_params()
        parallel = rp.replay(inp, params)
        os.environ["EXOASSIST_REPLAY_WORKERS"] = "0"
        assert not rp._worker_allowed(n, 2)
        sequential = rp.replay(inp, params)
        assert parallel.arrays.keys() == sequential.arrays.keys()
        for name, values in sequential.arrays.items():
            assert np.array_equal(parallel.arrays[name], values, equal_nan=True), name
        assert parallel.metrics == sequential.metrics
        print("identical", len(sequential.arrays["t"]))
        """
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "identical 21000"


def test_replay_of_a_recording_reproduces_it(tmp_path, walk):
    """A recording (as the loop writes it) is a valid input: replaying it with the same
    config gives back its estimator and torque columns, to the CSV's rounding."""
    from controller.law import ControlLaw
    from controller.recording import RecordingWriter

    params = load_params()
    law = ControlLaw(params)
    names = {j.side: j.name for j in params.hardware.joints if j.role == "hip"}
    rec_path = tmp_path / "trial.csv"
    k = slice(0, 5000)
    with RecordingWriter(
        rec_path, params.oscillator.n, ["right", "left"], {"config": params}
    ) as rec:
        for i, t in enumerate(walk.t[k]):
            q = {names[leg]: round(float(walk.q[leg][i]), 9) for leg in ("right", "left")}
            qm = {name: round(v - 0.003 * math.sin(7.0 * t), 9) for name, v in q.items()}
            out = law.step(q, qm)
            rec.append(float(t), {leg: out[names[leg]] for leg in ("right", "left")})
    out_path = tmp_path / "again.csv"
    assert main(["replay", str(rec_path), "--out", str(out_path), "--quiet"]) == 0
    original, _ = read_recording(rec_path)
    again, meta = read_recording(out_path)
    assert meta["metrics"]["q_motor"] == {"right": "q_motor_right", "left": "q_motor_left"}
    assert list(again) == list(original)
    for name, values in original.items():
        if name.startswith("tau_actual_"):  # a replay has no drive to report a torque
            assert np.isnan(again[name]).all(), name
            continue
        # the law saw the very numbers the CSV holds: only the 9-decimal text differs
        assert np.max(np.abs(again[name] - values)) <= 2 * TOL, name
