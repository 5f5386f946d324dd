"""Progress bars and diagnostics of the long commands: on a terminal only, never in
the command's result, silent with -q."""

from __future__ import annotations

import logging
import math
import os
import pty
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from app.cli import main
from controller.config import Params
from controller.law import ControlLaw
from controller.recording import RecordingWriter

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture()
def recording(tmp_path: Path) -> Path:
    params = Params()
    law = ControlLaw(params)
    path = tmp_path / "trial.csv"
    with RecordingWriter(path, params.oscillator.n, ["right", "left"]) as rec:
        for k in range(5000):  # more than two of the export's progress steps
            t = k * 0.001
            q = {"hip_right": 0.2 * math.sin(5 * t), "hip_left": 0.2 * math.cos(5 * t)}
            out = law.step(q, q)
            rec.append(t, {"right": out["hip_right"], "left": out["hip_left"]})
    return path


def _on_a_terminal(*args: str) -> tuple[int, str, str]:
    """`exoassist ARGS` with stderr on a pseudo-terminal; (exit code, stdout, terminal)."""
    master, slave = pty.openpty()
    env = {**os.environ, "TERM": "xterm", "COLUMNS": "100", "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", *args], stdout=subprocess.PIPE, stderr=slave,
        env=env, text=True,
    )  # fmt: skip
    os.close(slave)
    seen: list[bytes] = []

    def read() -> None:  # drain the terminal, or a long bar would block the child
        while True:
            try:
                data = os.read(master, 4096)
            except OSError:  # the child closed the terminal
                return
            if not data:
                return
            seen.append(data)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    out, _ = proc.communicate(timeout=300)
    reader.join(timeout=10)
    os.close(master)
    return proc.returncode, out, b"".join(seen).decode(errors="replace")


def test_export_shows_a_bar_on_a_terminal_and_not_with_q(tmp_path, recording):
    rc, out, term = _on_a_terminal("export", str(recording), "--out", str(tmp_path / "a.mcap"))
    assert rc == 0 and out == ""
    assert "export" in term and "%" in term  # the bar, with its percentage
    assert "exoassist export: wrote" in term
    rc, out, term = _on_a_terminal(
        "export", str(recording), "--out", str(tmp_path / "b.mcap"), "-q"
    )
    assert rc == 0 and out == "" and term == ""


def test_no_bar_when_stderr_is_not_a_terminal(tmp_path, recording, capsys):
    assert main(["export", str(recording), "--out", str(tmp_path / "a.mcap")]) == 0
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == f"exoassist export: wrote {tmp_path / 'a.mcap'}\n"


def test_tune_keeps_its_table_on_stdout_and_its_diagnostics_on_stderr(tmp_path, capsys):
    out = tmp_path / "t.toml"
    args = ["tune", "--quick", "--candidates", "4", "--generations", "1", "--duration", "4"]
    # the robust variant's batch search (generations, each with a progress line)
    assert main([*args, "--out", str(out), "--set", "oscillator.variant=robust"]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert lines[0].startswith("every column: lower is better")  # the legend, then the table
    assert any(line.split()[:2] == ["score", "onset"] for line in lines)
    assert "start" in captured.out and "[oscillator]" in captured.out
    err = captured.err.splitlines()
    assert err and all(line.startswith("exoassist tune: ") for line in err)
    assert any("generation 1/1" in line for line in err)
    # the default (normalised) variant's search, quiet: the table alone, and on stderr at
    # most a warning (none of the progress lines)
    assert main([*args, "--out", str(out), "-q"]) == 0
    captured = capsys.readouterr()
    assert all(line.startswith("exoassist tune: warning: ") for line in captured.err.splitlines())
    assert "[oscillator]" in captured.out
    assert any(line.split()[:2] == ["score", "pred°"] for line in captured.out.splitlines())


def test_verbose_and_quiet_set_what_the_exoassist_loggers_show(
    tmp_path, recording, monkeypatch, capsys
):
    import app.commands.report as report

    seen: list[int] = []

    def spy(args, params):  # what a command's logger lets through while it runs
        seen.append(logging.getLogger("exoassist.report").getEffectiveLevel())
        return 0

    monkeypatch.setattr(report, "run", spy)
    fig = str(tmp_path / "f.png")
    for flags in ([], ["-v"], ["-q"]):
        assert main(["report", str(recording), "--out", fig, *flags]) == 0
    assert seen == [logging.INFO, logging.DEBUG, logging.WARNING]
    assert main(["report", str(recording), "--out", fig, "-v", "-q"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err
