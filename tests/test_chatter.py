"""app/chatter.py and app/summary_view.py: the live smooth / vibrating indicator is
controller/measures.chatter over a sliding window of every cycle's command, in words;
the summary's rows keep the figures of the session apart from the per-leg ones."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.chatter import CHATTER_BAR_NM, LiveChatter, smoothness
from app.models import LegSummary, Summary
from app.summary_view import summary_html, summary_view
from controller.measures import chatter
from tests.conftest import wait_for

RATE = 1000.0


def _feed(live: LiveChatter, tau: np.ndarray, first_seq: int = 0) -> None:
    for k, v in enumerate(tau):
        live.add(first_seq + k, float(v))


def test_a_limit_cycle_reads_vibrating_and_gait_alone_smooth() -> None:
    t = np.arange(0, 6.0, 1 / RATE)
    gait = 0.05 * np.sin(2 * math.pi * 1.0 * t)  # a stride a second: below 5 Hz
    limit_cycle = 0.02 * np.sin(2 * math.pi * 19.0 * t)  # 0.0141 Nm RMS
    live = LiveChatter(RATE)
    _feed(live, gait + limit_cycle)
    r = live.reading()
    window = (gait + limit_cycle)[-live.size :]
    assert r.rms == chatter(window, 1 / RATE)[0]  # the measures' formula, not a copy
    assert r.rms == pytest.approx(0.02 / math.sqrt(2), rel=0.05)
    assert r.hz == pytest.approx(19.0, abs=0.5)
    assert r.words == "device vibrating"

    smooth = LiveChatter(RATE)
    _feed(smooth, gait)
    assert smooth.reading().rms < CHATTER_BAR_NM
    assert smooth.reading().words == "device smooth"


def test_missed_cycles_restart_the_window() -> None:
    live = LiveChatter(RATE)
    _feed(live, np.zeros(int(4 * RATE)))
    assert live.reading().rms is not None
    live.add(10**6, 0.0)  # cycles left the ring before the dashboard read them
    assert live.reading().rms is None and live.reading().words == "measuring"
    assert live.add(10**6 + 1, math.nan) is None  # a NaN command: no figure either
    assert live.reading().rms is None
    assert smoothness(None) == "measuring" and smoothness(0.02) == "device vibrating"


def test_the_live_figure_from_the_controllers_telemetry(sim_process) -> None:
    """Every cycle's frame from the real control process: the live figure is chatter()
    of the same commands."""
    rate = sim_process.params().control.rate_hz
    live = LiveChatter(rate, window_s=2.0)
    taus: list[float] = []
    seq = 0

    def full() -> bool:
        nonlocal seq
        frames, seq = sim_process.telemetry(seq)
        for f in frames:
            live.add(int(f["seq"]), float(f["tau_right"]))
            taus.append(float(f["tau_right"]))
        return live.reading().rms is not None

    wait_for(full, timeout=30, step=0.05)
    r = live.reading()
    assert r.rms == pytest.approx(chatter(np.asarray(taus[-live.size :]), 1 / rate)[0])
    assert r.words in ("device smooth", "device vibrating")


def test_the_summary_rows_keep_session_figures_out_of_the_leg_columns() -> None:
    leg = {
        "rom_deg": 40.0, "peak_flexion_deg": 25.0, "peak_extension_deg": -15.0, "strides": 20,
        "assist_enabled_s": 30.0, "assist_active_s": 25.0,
    }  # fmt: skip
    s = Summary(
        duration_s=75.0, walking_time_s=62.0, strides=20, cadence_steps_per_min=101.4,
        stride_time_s=1.18, rom_symmetry_index_pct=4.9, assist_active_s=26.0,
        max_abs_tau=0.2, faults=[{"key": "estop"}], complete=False,
        legs={
            "right": LegSummary(**leg, measures={"chatter_rms": 0.004, "chatter_hz": 12.0}),
            "left": LegSummary(**leg, measures={"chatter_rms": 0.031, "chatter_hz": 19.0}),
        },
    )  # fmt: skip
    v = summary_view(s)
    assert v.live is True
    session = {r.label: r.value for r in v.session}
    assert session["Cadence"] == "101 steps/min"
    assert session["Symmetry (hip range of motion)"] == "5 %"
    assert session["Walking time"] == "1 min 02 s of 1 min 15 s"
    assert session["Faults"] == "1"
    legs = {r.label: (r.right, r.left) for r in v.legs}
    assert not any("Cadence" in k or "Symmetry" in k for k in legs)
    assert legs["Hip range of motion"] == ("40.0°", "40.0°")
    assert legs["Vibration"] == ("device smooth", "device vibrating")
    assert legs["Chatter"] == ("0.004 Nm", "0.031 Nm at 19 Hz")
    html = summary_html("Trial 3", v)
    assert "so far" in html and "<b>Right</b>" in html and "101 steps/min" in html
