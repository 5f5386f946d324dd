"""The optimiser in the loop: the box, the restore on every way a run ends, the CLI."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.storage import Store
from controller.config import ConfigError, Params, load_params
from controller.optimise import (
    CHECK_SPREAD,
    OPTIMISABLE,
    Box,
    OptimiseRun,
    OptimiseSettings,
    Proposer,
    get_value,
    hard_bounds,
    lock_constraint,
    optimise_sim,
)

REPO = Path(__file__).resolve().parent.parent
BOX = Box({"assistance.k_a": (0.2, 0.7), "assistance.horizon": (0.05, 0.3)})
SHORT = {"settle_strides": 0.5, "measure_strides": 2.0}


# ---------------------------------------------------------------- the box
def test_hard_bounds_are_the_config_fields() -> None:
    field = Params.model_fields["assistance"].annotation.model_fields["k_a"]  # type: ignore[union-attr]
    lo, hi, lo_open, hi_open = hard_bounds("assistance.k_a")
    assert (lo, hi) == (field.metadata[0].ge, field.metadata[1].le)
    assert not lo_open and not hi_open
    # p_max > 0 in the config: an open bound
    assert hard_bounds("assistance.p_max")[2] is True


@pytest.mark.parametrize(
    ("ranges", "message"),
    [
        ({"assistance.k_a": (0.0, 10.5)}, "above the safety bound 10"),
        ({"assistance.p_max": (0.0, 0.1)}, "below the safety bound 0"),
        ({"assistance.k_a": (0.8, 0.2)}, "must be below"),
        ({"assistance.k_a": (0.2, math.inf)}, "finite"),
        ({"control.torque_limit": (0.1, 0.2)}, "cannot be optimised"),
        ({}, "empty"),
    ],
)
def test_a_box_outside_the_safety_bounds_is_refused(ranges: Any, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        Box(ranges)


def test_box_parse_and_check() -> None:
    box = Box.parse(["assistance.k_a=0.2:1.5", "assistance.horizon=0:0.3"])
    assert box.ranges == {"assistance.k_a": (0.2, 1.5), "assistance.horizon": (0.0, 0.3)}
    with pytest.raises(ConfigError, match="key=low:high"):
        Box.parse(["assistance.k_a=0.2"])
    with pytest.raises(RuntimeError, match="outside the box"):
        box.check({"assistance.k_a": 1.6, "assistance.horizon": 0.1})
    with pytest.raises(RuntimeError, match="outside the box"):
        box.check({"assistance.k_a": 0.5})  # a key missing
    # a range of a few denormals made optuna's TPE sampler propose NaN
    with pytest.raises(ConfigError, match="too narrow to search"):
        Box({"assistance.horizon": (0.0, 5e-324)})


@st.composite
def boxes(draw: Any) -> Box:
    keys = draw(st.lists(st.sampled_from(OPTIMISABLE), min_size=1, max_size=4, unique=True))
    ranges = {}
    for key in keys:
        lo, hi, lo_open, _ = hard_bounds(key)
        a = draw(st.floats(lo, hi, exclude_min=lo_open))
        b = draw(st.floats(lo, hi, exclude_min=lo_open))
        if abs(a - b) < 1e-3:  # a range a box refuses as too narrow to search
            b = min(hi, a + 1e-3) if a + 1e-3 <= hi else a - 1e-3
        ranges[key] = (min(a, b), max(a, b))
    return Box(ranges)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(box=boxes(), sampler=st.sampled_from(["tpe", "random"]), seed=st.integers(0, 2**16))
def test_no_candidate_ever_leaves_the_box(box: Box, sampler: str, seed: int) -> None:
    proposer = Proposer(box, sampler, seed)
    for i in range(12):
        point = proposer.ask()
        assert box.contains(point)
        # costs that pull the sampler toward the edges, and a failed one
        cost = sum(v for v in point.values()) if i % 5 else -1e6
        proposer.tell(cost)


def test_the_gp_sampler_keeps_to_the_box() -> None:
    pytest.importorskip("torch")
    box = Box({"assistance.k_a": (0.2, 0.7), "assistance.horizon": (0.0, 0.3)})
    proposer = Proposer(box, "gp", 3)
    for _ in range(9):
        point = proposer.ask()
        assert box.contains(point)
        # the best lies beyond the box's corner: the GP is pulled against its edges
        proposer.tell(-point["assistance.k_a"] - point["assistance.horizon"])


def test_the_lock_constraint_reaches_the_sampler() -> None:
    # optuna's GP and TPE samplers read a trial's constraints (feasible at <= 0)
    proposer = Proposer(BOX, "tpe", 1)
    proposer.add({"assistance.k_a": 0.35, "assistance.horizon": 0.2}, 28.0, -0.5)
    proposer.ask()
    proposer.tell(25.0, 0.5)
    proposer.ask()
    proposer.tell(26.0)  # without: no constraint (the lock_constraint setting off)
    assert [t.constraints for t in proposer.study.trials] == [{"lock": -0.5}, {"lock": 0.5}, {}]


def test_settings_are_validated() -> None:
    with pytest.raises(ConfigError, match="budget"):
        OptimiseSettings(BOX, 0)
    with pytest.raises(ConfigError, match="unknown cost"):
        OptimiseSettings(BOX, 3, cost="happiness")
    with pytest.raises(ConfigError, match="measured strides"):
        OptimiseSettings(BOX, 3, measure_strides=0.0)
    with pytest.raises(ConfigError, match="re-checks per candidate"):
        OptimiseSettings(BOX, 3, confirm=-1)
    with pytest.raises(ConfigError, match="confirm top"):
        OptimiseSettings(BOX, 3, confirm_top=0)


def test_no_assistance_no_run() -> None:
    from controller.hardware import build_controller

    params = load_params(overrides=["assistance.right=false", "assistance.left=false"])
    loop, _hw = build_controller(params, scenario="walk", duration=1.0)
    try:
        with pytest.raises(ConfigError, match="switch the assistance on"):
            OptimiseRun(loop, OptimiseSettings(BOX, 2), meter=None)  # type: ignore[arg-type]
    finally:
        loop.close()


# ---------------------------------------------------------------- the restore
class Scripted(Proposer):
    """Hands out the given points in order, unchecked (the run must check them), and
    keeps what it was told."""

    def __init__(self, box: Box, points: list[dict[str, float]]) -> None:
        super().__init__(box, "random")
        self.points = [dict(p) for p in points]
        self.told: list[float] = []
        self.locks: list[float | None] = []

    def ask(self) -> dict[str, float]:
        return dict(self.points.pop(0))

    def tell(self, cost: float, lock: float | None = None) -> None:
        self.told.append(cost)
        self.locks.append(lock)

    def add(self, point: Any, cost: float, lock: float | None = None) -> None:
        pass


# A box without the starting preset (Δt 0.2 s): only candidates that beat the starting
# preset are re-checked where it lies in the box, and a re-check is what these tests
# watch, so the starting preset is kept out of the race
AWAY = Box({"assistance.k_a": (0.2, 0.7), "assistance.horizon": (0.05, 0.19)})
# K_A and Δt near the default (0.35, 0.2 s): the estimator keeps its lock with them
HOLDS = [
    {"assistance.k_a": 0.3, "assistance.horizon": 0.18},
    {"assistance.k_a": 0.25, "assistance.horizon": 0.15},
]


def _run_with(
    action: Any,
    when: Any = lambda run: True,
    settings_: OptimiseSettings | None = None,
    **kw: Any,
) -> tuple[OptimiseRun, Any]:
    """A run whose on_cycle calls action(run, loop) once a candidate is in and settling
    (and when(run) holds)."""
    params = load_params()
    box_start = {k: get_value(params, k) for k in BOX.keys}
    holder: dict[str, Any] = {}

    def on_cycle(run: OptimiseRun, loop: Any) -> None:
        holder["loop"] = loop
        cand = run.state.candidate
        if (
            cand not in (None, box_start)
            and "done" not in holder
            and run.state.phase == "settle"
            and when(run)
        ):
            holder["done"] = True
            holder["candidate"] = dict(cand or {})
            holder["in_effect"] = {k: get_value(loop.params(), k) for k in BOX.keys}
            action(run, loop)

    if settings_ is None:
        settings_ = OptimiseSettings(BOX, 5, sampler="random", seed=2, **SHORT)
    run = optimise_sim(params, settings_, on_cycle=on_cycle, **kw)
    holder["start"] = box_start
    return run, holder


def _assert_restored(run: OptimiseRun, holder: dict[str, Any]) -> None:
    loop = holder["loop"]
    # the candidate was in effect when the run was ended
    assert holder["in_effect"] == holder["candidate"] != holder["start"]
    assert {k: get_value(loop.params(), k) for k in BOX.keys} == holder["start"]
    changes = [c for c in loop.changes(0) if c.source == "optimise"]
    # the last changes of the log: the candidate's keys back to their starting values
    last = {c.key: c for c in changes[-len(BOX.keys) :]}
    assert set(last) == set(BOX.keys)
    for key, c in last.items():
        assert c.new == holder["start"][key] and c.old == holder["candidate"][key]
    # within one cycle of the end
    t_end = max(c.t for c in last.values())
    assert run.state.stopped_reason is not None
    assert t_end - holder["t_stop"] <= loop.dt + 1e-9


@pytest.mark.parametrize("how", ["abort", "fault", "estop", "assistance off"])
def test_every_end_restores_the_starting_values_within_one_cycle(how: str) -> None:
    actions = {
        "abort": lambda run, loop: run.abort(),
        "fault": lambda run, loop: loop.request_fault("drive", "injected by the test"),
        "estop": lambda run, loop: loop.estop("test"),
        "assistance off": lambda run, loop: loop.set_assist("left", False, "gui"),
    }
    holder_ref: dict[str, Any] = {}

    def action(run: OptimiseRun, loop: Any) -> None:
        actions[how](run, loop)
        holder_ref["t_stop"] = loop.t

    run, holder = _run_with(action)
    holder.update(holder_ref)
    _assert_restored(run, holder)
    loop = holder["loop"]
    if how == "abort":
        assert run.state.stopped_reason == "aborted by the clinician"
        assert loop.params().assistance.right  # the clinician's abort leaves it on
    elif how == "assistance off":
        assert run.state.stopped_reason == "the assistance was switched off"
        assert loop.params().assistance.right and not loop.params().assistance.left
    else:
        assert loop.mode in ("fault", "estop")
        # the loop switched the assistance off; the restore did not switch it on again
        assert not loop.params().assistance.right and not loop.params().assistance.left
    assert len([e for e in run.evaluations if not e.baseline]) == 0


def test_an_abort_while_re_checking_restores_within_one_cycle() -> None:
    holder_ref: dict[str, Any] = {}

    def action(run: OptimiseRun, loop: Any) -> None:
        run.abort()
        holder_ref["t_stop"] = loop.t

    settings_ = OptimiseSettings(AWAY, 1, sampler="random", confirm=1, confirm_top=1, **SHORT)
    run, holder = _run_with(
        action,
        when=lambda run: run.confirming,
        settings_=settings_,
        proposer=Scripted(AWAY, HOLDS[:1]),
    )
    assert "t_stop" in holder_ref, "the re-check never reached its settling phase"
    holder.update(holder_ref)
    _assert_restored(run, holder)
    assert run.state.stopped_reason == "aborted by the clinician"
    # stopped before its re-check: the recommendation is the search's, and says so
    assert run.summary()["confirmed"][0]["costs"] == []


def test_a_candidate_outside_the_box_never_reaches_the_loop() -> None:
    # a proposer that hands out a point beyond the box (K_A 0.9 > 0.7): the run checks
    # every point itself, refuses it, and ends with the starting values back
    params = load_params()
    start = {k: get_value(params, k) for k in BOX.keys}
    seen: dict[str, Any] = {}
    rogue = {"assistance.k_a": 0.9, "assistance.horizon": 0.1}
    proposer = Scripted(BOX, [HOLDS[0], rogue])
    settings_ = OptimiseSettings(BOX, 3, sampler="random", confirm=0, **SHORT)
    run = optimise_sim(
        params, settings_, proposer=proposer, on_cycle=lambda r, lp: seen.update(loop=lp)
    )
    assert run.state.stopped_reason is not None
    assert "outside the box" in run.state.stopped_reason
    loop = seen["loop"]
    k_a = [c.new for c in loop.changes(0) if c.source == "optimise" and c.key == "assistance.k_a"]
    assert k_a == [HOLDS[0]["assistance.k_a"], start["assistance.k_a"]]  # 0.9 never applied
    assert {k: get_value(loop.params(), k) for k in BOX.keys} == start
    assert [e.params for e in run.evaluations if not e.baseline] == [HOLDS[0]]


def test_near_copies_of_a_candidate_are_not_re_checked_twice() -> None:
    # a search converged on one setting measures near-copies of it: they hold or lose
    # the lock together, so the re-checks go to the next distinct setting instead
    params = load_params()
    copy = {"assistance.k_a": HOLDS[0]["assistance.k_a"] + 0.01, "assistance.horizon": 0.18}
    assert AWAY.distance(copy, HOLDS[0]) < CHECK_SPREAD <= AWAY.distance(HOLDS[0], HOLDS[1])
    proposer = Scripted(AWAY, [HOLDS[0], copy, HOLDS[1]])
    settings_ = OptimiseSettings(AWAY, 3, sampler="random", confirm=1, confirm_top=2, **SHORT)
    run = optimise_sim(params, settings_, proposer=proposer)
    assert run.state.stopped_reason is None and run.state.phase == "done"
    search = [e for e in run.evaluations if not e.baseline and not e.confirm]
    assert all(math.isfinite(e.cost) and not e.marginal for e in search), [e.lock for e in search]
    checked = [c["params"] for c in run.confirmations()]
    # the cheaper of the two near-copies, and the other setting
    near = min((e for e in search if e.params != HOLDS[1]), key=lambda e: e.cost)
    assert len(checked) == 2 and HOLDS[1] in checked
    assert [p for p in checked if p != HOLDS[1]] == [near.params]


def test_the_best_candidates_are_re_checked_from_the_starting_values() -> None:
    params = load_params()
    start = {k: get_value(params, k) for k in BOX.keys}
    seen: dict[str, Any] = {}
    proposer = Scripted(AWAY, HOLDS)
    settings_ = OptimiseSettings(
        AWAY, 2, sampler="random", confirm=2, confirm_top=2, lock_constraint=True, **SHORT
    )
    run = optimise_sim(
        params, settings_, proposer=proposer, on_cycle=lambda r, lp: seen.update(loop=lp)
    )
    assert run.state.stopped_reason is None and run.state.phase == "done"
    search = [e for e in run.evaluations if not e.baseline and not e.confirm]
    checks = [e for e in run.evaluations if e.confirm]
    assert [e.params for e in search] == HOLDS
    assert len(proposer.told) == 2  # the re-checks are not told to the sampler
    # with each cost, the lock constraint: feasible (<= 0) exactly where not marginal
    assert proposer.locks == [lock_constraint(e) for e in search]
    for e, lock in zip(search, proposer.locks, strict=True):
        assert (lock is not None and lock <= 0.0) is (e.failed is None and not e.marginal)
    # re-checked: the best candidates by search cost, the marginal ones last, interleaved
    done = [e for e in search if math.isfinite(e.cost)]
    ranked = [e.params for e in sorted(done, key=lambda e: (e.marginal, e.cost))]
    assert ranked, [e.failed for e in search]
    assert [e.params for e in checks] == ranked * 2
    # each re-check switched on anew: the starting values back, then the candidate
    loop = seen["loop"]
    k_a = [c.new for c in loop.changes(0) if c.source == "optimise" and c.key == "assistance.k_a"]
    s0 = start["assistance.k_a"]
    expected = [p["assistance.k_a"] for p in HOLDS]
    for p in ranked * 2:
        expected += [s0, p["assistance.k_a"]]
    assert k_a == [*expected, s0]
    for c in loop.changes(0):
        if c.source == "optimise":  # a candidate in the box, or the starting value
            lo, hi = AWAY.ranges[c.key]
            assert lo <= c.new <= hi or c.new == start[c.key]
    # every measurement carries how firmly the lock held
    for e in search + checks:
        if math.isfinite(e.cost):
            assert 0.0 <= e.lock["w_min"] <= e.lock["w_mean"] <= 1.0  # type: ignore[operator]
            assert e.lock["below_s"] >= 0.0 and e.lock["p_rms"] > 0.0  # type: ignore[operator]
    # the recommendation: the held candidate with the least mean of its re-checks
    confirmed = run.confirmations()
    held = [c for c in confirmed if c["held"]]
    best = run.best()
    if held:
        assert best is not None
        top = min(held, key=lambda c: c["mean"])
        assert best.params == top["params"] and best.cost == pytest.approx(top["mean"])
        assert top["mean"] == pytest.approx(
            np.mean([e.cost for e in checks if e.params == top["params"]])
        )
    else:
        assert best is None  # nothing held, and the starting preset lies outside the box
    summary = run.summary()
    assert set(summary["best"]) == {"params", "cost", "checks"}
    if held:
        # the recommendation carries the re-checks it rests on
        assert summary["best"]["checks"] == {"costs": top["costs"], "sd": top["sd"]}
    assert summary["confirmed"] == confirmed
    assert sum(1 for e in summary["evaluations"] if e.get("confirm")) == len(checks)


def test_the_subject_stopping_ends_the_run_and_restores() -> None:
    # stop-go: the subject walks a quarter of the duration (after 0.5 s standing),
    # then stands: the baseline and the first candidate's start fit into the walk
    params = load_params()
    start = {k: get_value(params, k) for k in BOX.keys}
    seen: dict[str, Any] = {}

    def on_cycle(run: OptimiseRun, loop: Any) -> None:
        seen["loop"] = loop
        if run.state.candidate not in (None, start):
            seen["candidate"] = dict(run.state.candidate)

    settings_ = OptimiseSettings(BOX, 20, sampler="random", seed=1, **SHORT)
    run = optimise_sim(params, settings_, on_cycle=on_cycle, scenario="stop-go", duration=90.0)
    loop = seen["loop"]
    assert run.state.stopped_reason == "the subject stopped walking"
    assert "candidate" in seen
    assert {k: get_value(loop.params(), k) for k in BOX.keys} == start
    last = [c for c in loop.changes(0) if c.source == "optimise"][-len(BOX.keys) :]
    assert {c.key: c.new for c in last} == start
    assert run.default_cost() is not None and math.isfinite(run.default_cost() or math.nan)


# ---------------------------------------------------------------- the command
def _cli(tmp_path: Path, name: str, *extra: str) -> tuple[list[str], dict[str, Any]]:
    out = tmp_path / f"{name}.toml"
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "optimise", "--budget", "2", "--seed", "7",
         "--sampler", "tpe", "--strides", "2", "--settle", "0.5", "--out", str(out),
         "--box", "assistance.k_a=0.2:0.7", "--box", "assistance.horizon=0.05:0.3",
        "--confirm", "1", "--confirm-top", "2", *extra],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    return lines[:-1], json.loads(lines[-1])


def test_cli_json_is_the_spec_shape_deterministic_and_out_is_a_preset(tmp_path: Path) -> None:
    lines, summary = _cli(tmp_path, "first")
    assert set(summary) >= {"best", "default_cost", "evaluations"}
    assert set(summary["best"]) == {"params", "cost", "checks"}
    search = [e for e in summary["evaluations"] if not e.get("confirm")]
    checks = [e for e in summary["evaluations"] if e.get("confirm")]
    assert len(search) == 2
    for ev in summary["evaluations"]:
        assert set(ev) >= {"params", "cost"}
        assert BOX.contains(ev["params"])
    assert isinstance(summary["default_cost"], float) and summary["default_cost"] > 0
    # the starting preset, one line per candidate, then one per re-check
    assert len(lines) == 3 + len(checks)
    assert lines[0].startswith("eval default") and "1/2" in lines[1]
    assert all(line.startswith("check") for line in lines[3:])
    # the best: a candidate that held its lock when re-checked, at its re-checks' mean;
    # else the starting preset
    # and only where they beat the starting preset; else the starting preset
    held = [c for c in summary["confirmed"] if c["held"]]
    assert all(c["search_cost"] < summary["default_cost"] for c in summary["confirmed"])
    top = min(held, key=lambda c: c["mean"]) if held else None
    if top is not None and top["mean"] < summary["default_cost"]:
        best = summary["best"]
        assert (best["params"], best["cost"]) == (top["params"], top["mean"])
    else:
        assert summary["best"]["cost"] == summary["default_cost"]

    _, again = _cli(tmp_path, "second")
    assert again == summary  # the same seed, the same walk: the same figures

    store = Store(tmp_path / "db")
    subject = store.create_subject("S1")
    preset = store.import_preset_toml(subject.id, (tmp_path / "first.toml").read_text())
    assert preset.name == "first"
    best = summary["best"]["params"]
    assert preset.params["assistance"]["k_a"] == pytest.approx(best["assistance.k_a"])
    assert preset.params["assistance"]["horizon"] == pytest.approx(best["assistance.horizon"])


def test_cli_refuses_a_box_beyond_the_safety_bounds(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "optimise", "--budget", "2",
         "--box", "assistance.k_a=0.2:12"],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 2
    assert "above the safety bound 10" in proc.stderr
    assert proc.stdout == ""


# ---------------------------------------------------------------- the simulated subjects
def test_subjects_walk_by_dynamic_similarity() -> None:
    from controller.sim.gait import scenario, similar_speed, stride_frequency, synthesize

    ref = synthesize(scenario("walk", 12.0, seed=2), 1000.0)
    same = synthesize(scenario("walk", 12.0, seed=2, speed=1.0, leg_length=0.9), 1000.0)
    assert np.array_equal(ref.q_true["right"], same.q_true["right"])  # the defaults: unchanged
    tall = synthesize(scenario("walk", 12.0, seed=2, leg_length=1.2), 1000.0)
    expected = stride_frequency(float(similar_speed(1.0, 1.2))) * math.sqrt(0.9 / 1.2)
    walking = tall.walking
    assert float(np.mean(tall.freq[walking])) == pytest.approx(expected, rel=0.03)
    assert expected < stride_frequency(1.0)  # longer legs, slower strides at one speed
    asym = synthesize(scenario("walk", 12.0, seed=2, asymmetry=0.2), 1000.0)
    rom = {leg: np.ptp(asym.q_true[leg][walking]) for leg in ("right", "left")}
    assert rom["left"] / rom["right"] == pytest.approx(0.8, rel=0.05)
    # and the config's sim section reaches the simulated subject
    from controller.sim.exoskeleton import build_joints

    params = load_params(overrides=["sim.walk_speed=1.3", "sim.leg_length=1.0"])
    joints = build_joints(params, "walk", 5.0)
    human = joints["hip_right"].human
    f = stride_frequency(float(similar_speed(1.3, 1.0))) * math.sqrt(0.9 / 1.0)
    assert (human.phase(4.5) - human.phase(2.5)) / 2.0 == pytest.approx(f, rel=0.05)


def test_the_device_cost_is_the_transparency_torque() -> None:
    # the interaction effort, computable on real drives: RMS of tau_T over the strides
    # K_A up to 0.45: stronger assistance can lose the estimator's lock (a candidate
    # recorded as failed, without a cost), which is not this test's matter
    box = Box({"assistance.k_a": (0.2, 0.45), "assistance.horizon": (0.05, 0.3)})
    settings_ = OptimiseSettings(box, 1, cost="interaction", sampler="random", seed=4, **SHORT)
    run = optimise_sim(load_params(), settings_)
    assert run.state.stopped_reason is None
    costs = [e.cost for e in run.evaluations]
    assert len(costs) == 2 and all(math.isfinite(c) and 0.0 < c < 0.3 for c in costs), costs


def test_without_the_gp_extra_tpe_is_the_default_and_gp_a_clear_error(monkeypatch) -> None:
    import controller.optimise as optimise

    monkeypatch.setattr(optimise, "gp_available", lambda: False)
    assert OptimiseSettings(BOX, 1).sampler == "tpe"
    with pytest.raises(ConfigError, match=r"exoassist\[gp\]"):
        OptimiseSettings(BOX, 1, sampler="gp")
    monkeypatch.setattr(optimise, "gp_available", lambda: True)
    assert OptimiseSettings(BOX, 1).sampler == "gp"
