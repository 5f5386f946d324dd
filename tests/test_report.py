"""`exoassist report`: a figure of the expected size from a recording; bad input -> exit 2."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from app.cli import main
from app.report import DPI, FIG_SIZE, draw_report
from controller.config import Params, apply_patch
from controller.law import ControlLaw
from controller.recording import RecordingError, RecordingWriter


def _png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


@pytest.fixture()
def recording(tmp_path):
    params = apply_patch(Params(), {"control": {"rate_hz": 500.0}})
    law = ControlLaw(params)
    path = tmp_path / "rec.csv"
    with RecordingWriter(path, params.oscillator.n, ["right", "left"],
                         {"config": params, "subject": "S07"}) as rec:  # fmt: skip
        for k in range(2500):
            t = k / 500.0
            ph = 2 * math.pi * 0.9 * t
            q = {
                "hip_right": 0.2 + 0.35 * math.sin(ph),
                "hip_left": 0.2 + 0.35 * math.sin(ph + 3.1),
            }
            out = law.step(q, {n: v - 0.003 for n, v in q.items()})
            rec.append(t, {"right": out["hip_right"], "left": out["hip_left"]})
    return path


def test_report_writes_a_png_of_the_expected_size(tmp_path, recording, capsys):
    fig = tmp_path / "fig.png"
    assert main(["report", str(recording), "--out", str(fig)]) == 0
    assert f"wrote {fig}" in capsys.readouterr().err  # a diagnostic: stderr
    assert _png_size(fig) == (round(FIG_SIZE[0] * DPI), round(FIG_SIZE[1] * DPI))
    # the web trials page calls the function directly; other formats by suffix
    svg = draw_report(recording, tmp_path / "fig.svg")
    assert svg.read_text().lstrip().startswith("<?xml")
    assert "right hip" in svg.read_text() and "left hip" in svg.read_text()


def test_a_time_window_is_drawn(tmp_path, recording):
    fig = tmp_path / "window.svg"
    argv = ["report", str(recording), "--out", str(fig), "--start", "1.5", "--end", "3.5"]
    assert main(argv) == 0
    assert "2.0 s, 1001 cycles" in fig.read_text()  # the title counts the window's rows


def test_single_leg_recording_is_drawn(tmp_path):
    path = tmp_path / "left.csv"
    n = 400
    with RecordingWriter(path, 2, ["left"], atomic=True) as rec:
        cols = {c: np.zeros(n) for c in rec.columns}
        cols["t"] = np.arange(n) * 0.002
        cols["q_left"] = 0.3 * np.sin(cols["t"] * 5.0)
        cols["omega_left"] = np.full(n, 5.0)
        rec.write_block(cols)
    fig = tmp_path / "left.png"
    assert draw_report(path, fig) == fig
    assert _png_size(fig) == (round(FIG_SIZE[0] * DPI), round(FIG_SIZE[1] * DPI))


def test_bad_input_exits_2_and_writes_nothing(tmp_path, recording, capsys):
    plain = tmp_path / "angles.csv"
    plain.write_text("t,q_right\n0,0.1\n0.001,0.1\n")
    one_row = tmp_path / "one.csv"
    one_row.write_text("".join(recording.read_text().splitlines(keepends=True)[:2]))
    before = sorted(p.name for p in tmp_path.iterdir())
    cases = [
        ([str(tmp_path / "missing.csv"), "--out", str(tmp_path / "f.png")], "file not found"),
        ([str(plain), "--out", str(tmp_path / "f.png")], "not a recording header"),
        ([str(one_row), "--out", str(tmp_path / "f.png")], "1 data row; at least 2 are needed"),
        ([str(recording), "--out", str(tmp_path / "f.jpg")], "must end in .png"),
        ([str(recording), "--out", str(tmp_path / "no" / "f.png")], "does not exist"),
        (
            [str(recording), "--out", str(tmp_path / "f.png"), "--start", "3", "--end", "2"],
            "the window is empty",
        ),
        (
            [str(recording), "--out", str(tmp_path / "f.png"), "--start", "60"],
            "fewer than 2 rows between 60.0 and None s (the recording spans 0 to 4.998 s)",
        ),
        ([str(recording), "--out", str(tmp_path / "f.png"), "--start", "nan"], "finite"),
    ]
    for argv, message in cases:
        assert main(["report", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("exoassist report: error: ") and message in err, (argv, err)
        assert sorted(p.name for p in tmp_path.iterdir()) == before
    with pytest.raises(RecordingError, match="not a recording header"):
        draw_report(plain, tmp_path / "f.png")


def test_a_time_or_sidecar_that_is_no_recordings_exits_2(tmp_path, recording, capsys):
    """t that is not a time (a TypeError traceback for -1e300 before, a matplotlib
    message for inf), a sidecar that disagrees with the header, a header alone, a
    folder as output: one line, exit 2, no figure."""
    import json

    lines = recording.read_text().splitlines(keepends=True)
    meta = json.loads(recording.with_name("rec.meta.json").read_text())

    def t_at(row: int, value: str) -> str:
        out = list(lines)
        out[row] = value + out[row][out[row].index(",") :]
        return "".join(out)

    cases = {
        "inf_t.csv": (t_at(len(lines) - 1, "inf"), meta, "line 2501, column t: inf is not a time"),
        "neg_t.csv": (t_at(1, "-1e300"), meta, "line 2, column t: -1e+300 is not a time"),
        "legs.csv": ("".join(lines), {**meta, "legs": "right"}, "the sidecar's legs 'right'"),
        "header.csv": (lines[0], meta, "no data rows, only the header; at least 2 are needed"),
    }
    (tmp_path / "x.png").mkdir()
    for name, (text, side, _) in cases.items():
        (tmp_path / name).write_text(text)
        (tmp_path / name.replace(".csv", ".meta.json")).write_text(json.dumps(side))
    before = sorted(p.name for p in tmp_path.iterdir())
    runs = [([str(tmp_path / name), "--out", str(tmp_path / "f.png")], m)
            for name, (_, _, m) in cases.items()]  # fmt: skip
    runs.append(([str(recording), "--out", str(tmp_path / "x.png")], "x.png: is a folder"))
    for argv, message in runs:
        assert main(["report", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("exoassist report: error: ") and message in err, (argv, err)
        assert len(err.strip().splitlines()) == 1
        assert sorted(p.name for p in tmp_path.iterdir()) == before
