"""The optimiser through HTTP: start, rating, pause/resume, abort, status, the saved
preset and its evidence, on a real loop walking the simulated user in real time."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from app.api import create_app
from controller.config import Params, apply_patch
from controller.loop_process import ControlProcess
from tests.conftest import wait_for
from tests.test_api import BASE, store  # noqa: F401  (the fixture)


@pytest.fixture
def client(sim_params: Params, store: Any) -> Iterator[TestClient]:  # noqa: F811
    """The app around the loop in its own process, as serve runs it: the run's thread
    and the sampler then share no interpreter with the loop. The web side's watchdog
    waits its longest (a loaded test machine leaves this process unscheduled for a
    second at times, and the watchdog would switch the assistance off)."""
    params = apply_patch(sim_params, {"safety": {"web_timeout_s": 2.0}})
    proc = ControlProcess(params, scenario="walk", duration=60.0, repeat=True)
    proc.start()
    try:
        app = create_app(proc, store)
        with TestClient(app, base_url=BASE) as c:
            c.app.state.clinic.start()  # type: ignore[attr-defined]
            yield c
            c.app.state.clinic.close()  # type: ignore[attr-defined]
    finally:
        proc.close()


# K_A up to 0.45: stronger assistance can lose the estimator's lock on the simulated
# walk, and a candidate without a lock is recorded as failed without waiting for a rating
BOX = {"assistance.k_a": [0.2, 0.45], "assistance.horizon": [0.05, 0.3]}
FAST = {"settle_strides": 0.5, "measure_strides": 1.0, "sampler": "random", "seed": 3}


def _status(c: TestClient) -> dict[str, Any]:
    r = c.get("/api/optimise")
    assert r.status_code == 200, r.text
    return r.json()


def _rate(c: TestClient, value: float) -> dict[str, Any]:
    n = len(_status(c)["evaluations"])
    ready = wait_for(lambda: (s := _status(c))["waiting_for_rating"] or not s["active"], 120.0)
    assert _status(c)["waiting_for_rating"], (ready, c.get("/api/state").json()["faults"])
    r = c.post("/api/optimise/rating", json={"value": value})
    assert r.status_code == 200, r.text
    # the rated evaluation is recorded (the baseline as the default cost)
    wait_for(lambda: not _status(c)["waiting_for_rating"] or len(_status(c)["evaluations"]) > n)
    return _status(c)


def _assist_on(c: TestClient) -> None:
    for leg in ("right", "left"):
        r = c.put(f"/api/legs/{leg}/assist", json={"enabled": True})
        assert r.status_code == 200, r.text


def _k_a_and_horizon(c: TestClient) -> tuple[float, float]:
    p = c.get("/api/params").json()["assistance"]
    return p["k_a"], p["horizon"]


def test_bad_starts_are_refused_and_change_nothing(client: TestClient) -> None:
    before = _k_a_and_horizon(client)
    for body, code, text in (
        ({"box": {"assistance.k_a": [0.2, 12.0]}}, 422, "above the safety bound"),
        ({"box": {"control.torque_limit": [0.1, 0.2]}}, 422, "cannot be optimised"),
        ({"cost": "metabolic"}, 422, "exoassist optimise"),
        ({"budget": 0}, 422, "budget"),
        ({"subject_id": 99}, 404, "subject 99"),
        ({"surprise": 1}, 422, "surprise"),
    ):
        r = client.post("/api/optimise", json=body)
        assert r.status_code == code, (body, r.text)
        assert text in r.json()["detail"], r.text
    assert _status(client)["phase"] == "idle"
    assert _k_a_and_horizon(client) == before
    r = client.post("/api/optimise/abort")
    assert r.status_code == 422 and "no optimisation is running" in r.json()["detail"]


def test_a_rated_run_saves_the_best_as_a_preset_with_its_evidence(
    client: TestClient,
) -> None:
    clinic = client.app.state.clinic  # type: ignore[attr-defined]
    _assist_on(client)
    start = _k_a_and_horizon(client)
    subject = client.post("/api/subjects", json={"name": "S-opt"}).json()
    body = {"box": BOX, "budget": 2, "cost": "rating", "subject_id": subject["id"], **FAST}
    body |= {"confirm": 1, "confirm_top": 1}
    r = client.post("/api/optimise", json={**body, "preset_name": "tuned"})
    assert r.status_code == 201, r.text
    assert client.post("/api/optimise", json=body).status_code == 409  # one run at a time
    _rate(client, 5.0)  # the starting parameters
    s = _rate(client, 3.0)
    s = _rate(client, 4.0)
    # the search is over: its best-rated candidate is re-checked (switched on anew from
    # the starting values); one whose w_A dipped below 0.5 while it was measured only
    # where no other beat the starting preset
    wait_for(lambda: (st := _status(client))["waiting_for_rating"] or not st["active"], 120.0)
    s = _status(client)
    search = s["evaluations"][:2]
    assert [e["cost"] for e in search] == [3.0, 4.0]
    eligible = [e for e in search if not e.get("marginal")] or search
    assert s["phase"] == "rating" and s["candidate"] == eligible[0]["params"]
    _rate(client, 3.5)
    wait_for(lambda: not _status(client)["active"], timeout=10.0)
    s = _status(client)
    assert s["phase"] == "done" and s["stopped"] is None
    assert s["default_cost"] == 5.0
    best = eligible[0]["params"]
    check = s["evaluations"][2]
    assert (check["params"], check["cost"], check["confirm"]) == (best, 3.5, True)
    assert s["confirmed"][0]["held"] is (not s["evaluations"][2].get("marginal"))
    if s["confirmed"][0]["held"]:
        # the re-check's rating, and the re-checks it rests on
        assert s["best"] == {"params": best, "cost": 3.5,
                             "checks": {"costs": [3.5], "sd": None}}  # fmt: skip
    else:
        assert s["best"]["cost"] == 5.0  # nothing held: the starting preset
    best = s["best"]["params"]
    for key, (lo, hi) in BOX.items():
        assert all(lo <= e["params"][key] <= hi for e in s["evaluations"])
    # the loop is back at the starting values; every change went through the one path
    assert _k_a_and_horizon(client) == start
    changes = [c for c in clinic.control.changes(0) if c.source == "optimise"]
    assert {c.key for c in changes} == {"assistance.k_a", "assistance.horizon"}
    # the preset: the parameters in effect with the best candidate
    preset = client.get(f"/api/presets/{s['preset_id']}").json()
    assert preset["name"] == "tuned" and preset["subject_id"] == subject["id"]
    assert preset["params"]["assistance"]["k_a"] == best["assistance.k_a"]
    assert preset["params"]["assistance"]["horizon"] == best["assistance.horizon"]
    # the evidence: every evaluation, the starting one too
    evidence = json.loads((clinic.store.data_dir / "optimise" / s["evidence"]).read_text())
    assert [e["cost"] for e in evidence["all"]] == [5.0, 3.0, 4.0] + [3.5] * bool(eligible)
    assert evidence["preset_id"] == s["preset_id"]


def test_pause_resume_and_abort_restore_the_start(client: TestClient) -> None:
    _assist_on(client)
    start = _k_a_and_horizon(client)
    r = client.post("/api/optimise", json={"box": BOX, "budget": 5, "cost": "rating", **FAST})
    assert r.status_code == 201, r.text
    _rate(client, 5.0)
    wait_for(lambda: _status(client)["candidate"] not in (None,), timeout=10.0)
    cand = _status(client)["candidate"]
    wait_for(
        lambda: _k_a_and_horizon(client) == (cand["assistance.k_a"], cand["assistance.horizon"])
    )
    assert client.post("/api/optimise/pause").json()["paused"] is True
    wait_for(lambda: _k_a_and_horizon(client) == start)
    assert client.post("/api/optimise/resume").json()["paused"] is False
    wait_for(lambda: _k_a_and_horizon(client) != start)
    s = client.post("/api/optimise/abort").json()
    assert s["phase"] == "stopped" and s["stopped"] == "aborted by the clinician"
    assert not s["active"]
    assert _k_a_and_horizon(client) == start
