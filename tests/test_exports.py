"""A trial's derived files (app/exports.py): made in a child process; a failure is one
line in the log, never a traceback."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from app.exports import export, export_targets


@pytest.mark.parametrize("kind", ["mcap", "report_png"])
def test_an_export_that_fails_logs_one_line(tmp_path: Path, kind: str, caplog) -> None:
    # a trial killed as it started: a header and no row to show
    csv = tmp_path / "trial-0001.csv"
    csv.write_text("t,q_right,q_left\n")
    out = export_targets(csv)[kind]
    with caplog.at_level(logging.WARNING, logger="exoassist.exports"):
        assert export(kind, csv, out) is None
    (line,) = [r.getMessage() for r in caplog.records]
    assert line.startswith(f"{kind} of trial-0001.csv failed: ")
    assert "Traceback" not in line and "\n" not in line
    assert not out.exists()
