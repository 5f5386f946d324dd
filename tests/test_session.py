"""app/session.py: the summary of a trial in progress, read from its CSV while it grows,
is the summary of the rows written so far (the same computation as a finished trial's);
through `exoassist serve`, a running trial's summary comes with it over HTTP."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest

from app.session import LiveSummary
from app.summary import summarize_file
from controller.config import LEGS
from controller.measures import run_measures
from tests.conftest import wait_for
from tests.test_summary import RATE, recording  # noqa: F401  (the module's fixture)


def test_the_live_summary_of_a_growing_file_is_the_summary_of_its_rows(
    recording,  # noqa: F811
    tmp_path: Path,
) -> None:
    path, _, _ = recording
    lines = path.read_bytes().splitlines(keepends=True)
    header, rows = lines[0], lines[1:]
    grow = tmp_path / "trial-0001.csv"
    live = LiveSummary(grow)
    grow.write_bytes(header[:10])  # not even the header yet
    assert live.refresh().duration_s == 0.0

    # the recorder has written 40 % of the rows and is in the middle of the next one
    cut = int(0.4 * len(rows))
    grow.write_bytes(header + b"".join(rows[:cut]) + rows[cut][:7])
    part = live.refresh()
    assert part.complete is False
    assert part.duration_s == pytest.approx(cut / RATE, abs=1.5 / RATE)
    first = tmp_path / "first.csv"
    first.write_bytes(header + b"".join(rows[:cut]))
    assert part.model_dump(exclude={"complete"}) == summarize_file(first).model_dump(
        exclude={"complete"}
    )

    # the rest, in two more looks: the same figures as the finished file's
    with grow.open("ab") as f:
        f.write(rows[cut][7:] + b"".join(rows[cut + 1 : cut + 1000]))
    live.refresh()
    with grow.open("ab") as f:
        f.write(b"".join(rows[cut + 1000 :]))
    final = live.refresh()
    done = summarize_file(path)
    assert final.model_dump(exclude={"complete"}) == done.model_dump(exclude={"complete"})
    assert done.complete is True
    assert final.strides > part.strides > 0


def test_the_summary_carries_the_objective_measures_per_leg(recording) -> None:  # noqa: F811
    path, _, params = recording
    s = summarize_file(path)
    from app.summary import load_recording

    expected = run_measures(params, load_recording(path))
    for leg in LEGS:
        m = s.legs[leg].measures
        assert m["chatter_rms"] == pytest.approx(expected[leg]["chatter_rms"], rel=1e-3)
        assert m["play_usage"] == pytest.approx(expected[leg]["play_usage"], rel=1e-3)
        assert m["chatter_rms"] >= 0.0


def test_a_running_trial_has_its_summary_so_far(serve) -> None:
    s = serve()
    with httpx.Client(base_url=s.api, timeout=30) as api:
        rec = api.post("/api/recordings", json={"notes": "live"}).json()
        assert rec["status"] == "recording"

        def live() -> dict | None:
            got = api.get(f"/api/recordings/{rec['id']}").json()
            return got["summary"] if got["summary"] and got["summary"]["duration_s"] > 3 else None

        first = wait_for(live, timeout=30)
        assert first["complete"] is False
        assert set(first["legs"]) == set(LEGS)
        assert first["legs"]["right"]["measures"]["chatter_rms"] is not None
        listed = next(t for t in api.get("/api/recordings").json() if t["id"] == rec["id"])
        assert listed["summary"]["complete"] is False
        time.sleep(2.5)  # the next refresh: more rows
        later = api.get(f"/api/recordings/{rec['id']}").json()["summary"]
        assert later["duration_s"] > first["duration_s"]
        done = api.post(f"/api/recordings/{rec['id']}/stop").json()
        assert done["summary"]["complete"] is True
        assert done["summary"]["duration_s"] >= later["duration_s"]


def test_the_final_summary_from_the_live_reader_is_the_files(
    recording,  # noqa: F811
    tmp_path: Path,
) -> None:
    """At the stop, the live reader takes the last rows: the summary of the closed file."""
    from app.session import LiveSession

    path, _, _ = recording
    lines = path.read_bytes().splitlines(keepends=True)
    grow = tmp_path / "trial-0002.csv"
    grow.write_bytes(b"".join(lines[: len(lines) // 2]))
    session = LiveSession(grow)
    session._live.refresh()  # a look mid-trial, as the thread makes them
    grow.write_bytes(b"".join(lines))  # the recorder's last blocks, then the close
    final = session.final()
    assert final.complete is True
    assert final.model_dump() == summarize_file(path).model_dump()
