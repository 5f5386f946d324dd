"""The estimators in closed loop: the `family` scenario through `exoassist run` and the
real loop (app/gait_closed_loop.py) against the simulated drives."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from app.cli import main
from app.gait_closed_loop import assistance_off, run_family
from controller.config import Params, apply_patch
from controller.recording import read_recording
from controller.sim.gait_families import family


def _run_assisted(tmp_path, name: str, duration: float) -> tuple[dict[str, Any], dict[str, Any]]:
    """`exoassist run` of family `name` with assistance on, normalised estimator: the
    recording's columns and its metadata."""
    rec = tmp_path / "r.csv"
    args = ["run", "--scenario", "family", "--drive", "assist", "--duration", f"{duration:g}",
            "--record", str(rec), "--set", f"sim.family={name}",
            "--set", "oscillator.variant=normalised"]  # fmt: skip
    assert main(args) == 0
    return read_recording(rec)


def test_the_family_scenario_rises_from_a_chair_without_assistance(tmp_path) -> None:
    # the first stand-sit-stand of sit_stand (12 s), assistance on both legs: the user
    # really sits and rises through the simulated drives, and gets no assistance
    data, meta = _run_assisted(tmp_path, "sit_stand", 12.0)
    assert meta["faults"] == []
    ref = family("sit_stand", seed=Params().sim.seed)
    q = data["q_right"]
    n = len(q)
    assert math.degrees(q.max()) > 80.0  # seated and at seat-off
    # the leg as moved follows the family's angle (the cuff and the user's feedback)
    assert math.degrees(np.max(np.abs(q - ref.q_true["right"][:n]))) < 5.0
    assert np.all(data["assist_right"] == 1) and np.all(data["assist_left"] == 1)
    assert np.max(np.abs(data["tau_a_right"] * data["w_right"])) == 0.0
    assert np.max(np.abs(data["tau_a_left"] * data["w_left"])) == 0.0


def test_a_five_times_chair_stand_test_gets_no_assistance(tmp_path) -> None:
    # chair_stands begins with the five-times sit-to-stand test (a stand every 2.2 s):
    # periodic like walking, through the loop and the simulated drives, and no torque
    data, meta = _run_assisted(tmp_path, "chair_stands", 13.5)
    assert meta["faults"] == []
    q = np.degrees(data["q_right"])
    assert np.count_nonzero((q[1:] >= 80.0) & (q[:-1] < 80.0)) >= 5  # five sits at least
    for leg in ("right", "left"):
        assert np.all(data[f"assist_{leg}"] == 1)
        assert np.max(np.abs(data[f"tau_a_{leg}"] * data[f"w_{leg}"])) == 0.0


def test_chair_stands_from_a_high_seat_get_no_assistance(tmp_path) -> None:
    # from a high seat the hip never passes 80° (which a sit passes on an ordinary
    # chair): the five-times test repeated like stair strides, and got assistance (up to
    # 15° of assistance position open loop) until the hips had to alternate
    data, meta = _run_assisted(tmp_path, "chair_stands_high", 13.5)
    assert meta["faults"] == []
    q = np.degrees(data["q_right"])
    assert q.max() < 80.0 and np.count_nonzero((q[1:] >= 40.0) & (q[:-1] < 40.0)) >= 5
    for leg in ("right", "left"):
        assert np.all(data[f"assist_{leg}"] == 1)
        assert np.max(np.abs(data[f"tau_a_{leg}"] * data[f"w_{leg}"])) == 0.0


def test_a_walk_between_two_seats_is_assisted_and_the_seats_are_not() -> None:
    # sit-to-walk and walk-to-sit through the loop and the simulated drives: the sits
    # and rises get nothing (idle: from the start and from 0.4 s after each stop), and
    # each walk after a rise gets the assistance within its bout (onset: the worst walk)
    r = run_family(Params(), "sit_walk", seed=0)
    assert r.faults == [] and len(r.walked.starts) == 2
    assert r.scores.idle == 0.0 and r.scores.onset < 10.0
    # the rise is no stride: 17° RMS off over the walks while it was learnt as one
    assert r.scores.pred < 10.0


def test_an_unknown_family_is_one_error_and_nothing_runs(tmp_path, capsys) -> None:
    rec = tmp_path / "r.csv"
    args = ["run", "--scenario", "family", "--duration", "1", "--record", str(rec),
            "--set", "sim.family=marathon"]  # fmt: skip
    assert main(args) != 0
    err = capsys.readouterr().err
    assert "marathon" in err and "stairs_up" in err
    assert not rec.exists()


def test_closed_loop_steady_walking_is_assisted_and_takes_work_off_the_user() -> None:
    # the first 12 s of `steady` (about 11 strides at 1.2 m/s), normalised estimator
    p = apply_patch(Params(), {"oscillator": {"variant": "normalised"}})
    assisted = run_family(p, "steady", seed=0, duration=12.0)
    transparent = run_family(p, "steady", seed=0, mode="transparent", duration=12.0)
    assert assisted.faults == [] and transparent.faults == []
    s = assisted.scores
    assert s.onset < 10.0  # assistance came on, and stayed on for 1 s
    assert s.pred < 8.0 and s.f_err < 0.1  # locked onto the leg as it moved
    assert s.idle == 0.0  # the quiet stand before the start
    assert assisted.positive_work_j is not None and transparent.positive_work_j is not None
    assert assisted.positive_work_j < 0.9 * transparent.positive_work_j
    # the scores were judged on the leg as it moved, not on the reference: the
    # assistance (K_A 0.35 Nm/rad motor side, ~52 Nm/rad at the hip) against the user's
    # 150 Nm/rad feedback moves the leg by up to ~12° off the family's angle
    ref = family("steady", seed=0)
    n = len(assisted.walked.t)
    assert n == 12000
    moved = assisted.walked.q_true["right"] - ref.q_true["right"][:n]
    assert math.radians(2.0) < np.max(np.abs(moved)) < math.radians(20.0)


def test_closed_loop_normalised_assistance_holds_once_it_is_on(tmp_path) -> None:
    data, _ = _run_assisted(tmp_path, "steady", 10.0)
    for leg in ("right", "left"):
        w = data[f"w_{leg}"]
        on = int(np.argmax(w > 0.5))
        assert 0 < on < 6000  # assistance came on within the first 6 s (a 1 s stand first)
        # once on it may dip (the RMS innovation), but a locked estimator keeps it on: the
        # periodicity test compares the assisted stride with the unassisted one before
        # it, and must not take the assistance's own change of the leg for a change of
        # gait (it did: 26-45 % of the time off after the onset, depending on the leg)
        assert np.mean(w[on:] <= 0.5) < 0.1


def test_assistance_off_counts_each_bout_from_its_first_assistance() -> None:
    walking = np.array([0, 1, 1, 1, 1, 1, 0, 0, 1, 1, 1, 1], dtype=bool)
    w = np.array([0.0, 0.0, 0.9, 0.2, 0.9, 0.9, 0.0, 0.0, 0.0, 0.0, 0.8, 0.8])
    # bout 1 from its sample 2: 4 samples, one off; bout 2 from its sample 10: 2, none off
    assert assistance_off(w, walking) == 1 / 6
    # a walk never assisted counts nothing (onset is the figure for that)
    assert assistance_off(np.zeros(12), walking) == 0.0


def test_closed_loop_stops_at_a_patients_slow_pace_end_the_assistance() -> None:
    # `slow` (0.45-0.7 Hz strides, three stops), through the loop and the simulated
    # drives: a stop late in stance matched the angle a stride ago, and the assistance
    # went on after it (4.35° of assistance position from 0.4 s after a stop, seed 1)
    p = apply_patch(Params(), {"oscillator": {"variant": "normalised"}})
    r = run_family(p, "slow", seed=1)
    assert r.faults == []
    assert r.scores.idle == 0.0
    assert r.scores.onset < 10.0  # every bout is assisted
