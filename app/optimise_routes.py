"""The optimiser through the API and the dashboard: one run at a time per clinic.

The run (controller/optimise.py OptimiseRun) lives on the web side and drives the loop
through the narrow interface only: candidates and the restore go through
`update_params` with source "optimise" (the slider's path and audit log), the
measures come from the telemetry ring, the mode from the snapshot. The torque's safety
stays where it is, on the control side: the loop's supervisor zeroes the torque and
switches the assistance off on a fault or an e-stop by itself; the run, polling every
POLL_S, then ends and restores the starting values with one update (taken by the loop
at the top of its next cycle).

Costs here are those the device can compute: the interaction effort (telemetry) or the
clinician's rating (POST /api/optimise/rating after each evaluation). The simulated
user's effort lives inside the simulator's process: `exoassist optimise` measures it.

At the end the best candidate is saved as a preset of the subject named in the start
request (the parameters in effect with the candidate merged in), and the evidence, every
evaluation, is written as a JSON sidecar next to the running recording's files (the
trial), or in the data folder's `optimise/` when none runs.

    POST /api/optimise          start {box, budget, cost, sampler, seed, ...}
    GET  /api/optimise          status: phase, evaluations so far, best, default cost
    POST /api/optimise/pause    POST /api/optimise/resume    POST /api/optimise/abort
    POST /api/optimise/rating   {value}: the rating of the evaluation just walked

After the search the best candidates are re-checked (`confirm` times each, switched on
anew from the starting values): the preset saved is the best of those that held the
estimator's lock every time, its cost their mean (docs/optimise.md).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import weakref
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Request
from pydantic import BaseModel, ConfigDict, Field

from app import models
from app.clinic import Busy, Clinic
from controller.config import ConfigError
from controller.optimise import (
    DEFAULT_BOX,
    OPTIMISABLE,
    SIM_COSTS,
    Box,
    InteractionMeter,
    Meter,
    OptimiseRun,
    OptimiseSettings,
    RatingMeter,
)
from controller.recording import write_json_atomic

log = logging.getLogger("exoassist.optimise")
POLL_S = 0.02  # how often the run reads the telemetry and the mode
DEVICE_COSTS = ("interaction", "rating")


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class OptimiseStart(_Body):
    box: dict[str, tuple[float, float]] = Field(
        default_factory=lambda: dict(DEFAULT_BOX),
        description=f"per parameter [low, high] (SI); keys from {', '.join(OPTIMISABLE)}",
    )
    budget: int = Field(15, ge=1, le=500, description="candidates to evaluate")
    cost: Literal["interaction", "rating", "metabolic", "positive_work"] = "interaction"
    sampler: Literal["gp", "tpe", "random"] | None = Field(
        None, description="default: gp where the `gp` extra is installed, else tpe"
    )
    seed: int = Field(0, ge=0, le=2**31)
    settle_strides: float = Field(2.0, ge=0.0, le=100.0)
    measure_strides: float = Field(5.0, ge=1.0, le=200.0)
    confirm: int = Field(
        2, ge=0, le=20, description="re-checks of each of the best candidates after the search"
    )
    confirm_top: int = Field(3, ge=1, le=10, description="how many of the best are re-checked")
    subject_id: int | None = Field(None, ge=1, le=models.MAX_ID, description="save the best")
    preset_name: str | None = Field(None, min_length=1, max_length=models.MAX_NAME)


class Rating(_Body):
    value: float = Field(..., ge=-1e6, le=1e6, description="lower is better")


class OptimiseStatus(BaseModel):
    active: bool
    phase: str
    budget: int = 0
    cost: str | None = None
    box: dict[str, list[float]] = Field(default_factory=dict)
    candidate: dict[str, float] | None = None
    evaluations: list[dict[str, Any]] = Field(default_factory=list)
    best: dict[str, Any] | None = None
    default_cost: float | None = None
    confirmed: list[dict[str, Any]] = Field(default_factory=list)
    stopped: str | None = None
    waiting_for_rating: bool = False
    paused: bool = False
    preset_id: int | None = None
    evidence: str | None = None


class Optimiser:
    """The clinic's one optimisation run and its polling thread."""

    def __init__(self, clinic: Clinic) -> None:
        self.clinic = clinic
        self._lock = threading.Lock()
        self.run: OptimiseRun | None = None
        self._thread: threading.Thread | None = None
        self._body: OptimiseStart | None = None
        self._rating: RatingMeter | None = None
        self._paused = False
        self.preset_id: int | None = None
        self.evidence: str | None = None
        self.error: str | None = None

    @property
    def active(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, body: OptimiseStart) -> OptimiseStatus:
        with self._lock:
            if self.active:
                raise Busy("an optimisation is running: abort it first")
            if body.cost in SIM_COSTS:
                raise ConfigError(
                    f"the {body.cost} cost is the simulated user's effort, measured inside "
                    "the simulator: run `exoassist optimise`; here choose interaction or rating"
                )
            if body.subject_id is not None:
                self.clinic.store.get_subject(body.subject_id)  # NotFound: 404
            box = Box(body.box)
            settings = OptimiseSettings(
                box,
                body.budget,
                cost=body.cost,
                sampler=body.sampler,
                seed=body.seed,
                settle_strides=body.settle_strides,
                measure_strides=body.measure_strides,
                confirm=body.confirm,
                confirm_top=body.confirm_top,
            )
            control = self.clinic.control
            params = control.params()
            meter: Meter
            if body.cost == "rating":
                meter = self._rating = RatingMeter()
            else:
                legs = [leg for leg in ("right", "left") if getattr(params.assistance, leg)]
                meter, self._rating = InteractionMeter(legs), None
            self.run = OptimiseRun(control, settings, meter)
            self._body = body
            self._paused = False
            self.preset_id = self.evidence = self.error = None
            _, seq = control.telemetry(2**62)  # from now on
            self._thread = threading.Thread(
                target=self._main, args=(self.run, seq), name="optimise", daemon=True
            )
            self._thread.start()
        return self.status()

    def _main(self, run: OptimiseRun, seq: int) -> None:
        control = self.clinic.control
        try:
            while not run.finished:
                frames, seq = control.telemetry(seq)
                mode = str(control.snapshot().get("mode", "stopped"))
                if not frames:
                    run.step(math.nan, None, mode)
                for frame in frames:
                    if run.step(float(frame["t"]), frame, mode):
                        break
                time.sleep(POLL_S)
        except Exception as exc:  # the control process went away, a bug: end safely
            log.exception("optimisation")
            self.error = str(exc)
            run.abort(f"error: {exc}")
            try:
                run.step(math.nan, None, "stopped")
            except Exception:
                log.exception("optimisation: the restore failed")
        self._finish(run)

    def _finish(self, run: OptimiseRun) -> None:
        body = self._body
        summary = run.summary()
        best = run.best()
        stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
        try:
            if body is not None and body.subject_id is not None and best is not None:
                name = body.preset_name or f"optimised {stamp}"
                notes = (
                    f"optimised ({summary['cost']}): cost {best.cost:.4g} over "
                    f"{len(summary['evaluations'])} evaluations; start {summary['default_cost']}"
                )
                from controller.optimise import nested

                self.preset_id = self.clinic.create_preset(
                    body.subject_id, name, notes, nested(best.params)
                ).id
            rec = self.clinic.recording
            folder = self.clinic.store.data_dir / "optimise"
            if rec is not None and rec.files.csv:
                csv = Path(rec.files.csv)
                path = csv.with_name(csv.stem + ".optimise.json")
            else:
                folder.mkdir(exist_ok=True)
                path = folder / f"optimise-{stamp}.json"
            evidence = {
                **summary,
                "trial_id": None if rec is None else rec.id,
                "subject_id": None if body is None else body.subject_id,
                "preset_id": self.preset_id,
                "all": [
                    {**e.to_json(), "baseline": e.baseline, "t_start": e.t_start, "t_end": e.t_end}
                    for e in run.evaluations
                ],
            }
            write_json_atomic(path, evidence)
            self.evidence = path.name
        except Exception as exc:
            log.exception("optimisation: saving the result")
            self.error = f"saving the result failed: {exc}"

    def pause(self, paused: bool) -> OptimiseStatus:
        run = self._need_run()
        run.pause(paused)
        self._paused = paused
        return self.status()

    def abort(self) -> OptimiseStatus:
        run = self._need_run()
        run.abort()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        return self.status()

    def rate(self, value: float) -> OptimiseStatus:
        self._need_run()
        if self._rating is None:
            raise ConfigError("this run's cost is not a rating")
        self._rating.submit(value)
        return self.status()

    def _need_run(self) -> OptimiseRun:
        if self.run is None or not self.active:
            raise ConfigError("no optimisation is running")
        return self.run

    def close(self) -> None:
        if self.run is not None and self.active:
            self.run.abort("the server is shutting down")
            if self._thread is not None:
                self._thread.join(timeout=2.0)

    def status(self) -> OptimiseStatus:
        run = self.run
        if run is None:
            return OptimiseStatus(active=False, phase="idle")
        summary = run.summary()
        return OptimiseStatus(
            active=self.active,
            phase=run.state.phase,
            budget=run.settings.budget,
            cost=run.settings.cost,
            box=summary["box"],
            candidate=run.state.candidate,
            evaluations=summary["evaluations"],
            best=summary["best"],
            default_cost=summary["default_cost"],
            confirmed=summary["confirmed"],
            stopped=self.error or summary["stopped"],
            waiting_for_rating=self._rating is not None and run.state.phase == "rating",
            paused=self._paused and self.active,
            preset_id=self.preset_id,
            evidence=self.evidence,
        )


_OPTIMISERS: weakref.WeakKeyDictionary[Clinic, Optimiser] = weakref.WeakKeyDictionary()


def optimiser_for(clinic: Clinic) -> Optimiser:
    """The clinic's optimiser: the API and the dashboard share it."""
    opt = _OPTIMISERS.get(clinic)
    if opt is None:
        opt = _OPTIMISERS[clinic] = Optimiser(clinic)
    return opt


def _optimiser(request: Request) -> Optimiser:
    return optimiser_for(request.app.state.clinic)


OptimiserDep = Annotated[Optimiser, Depends(_optimiser)]
router = APIRouter(prefix="/api/optimise", tags=["optimise"])


@router.post("", response_model=OptimiseStatus, status_code=201)
def start(opt: OptimiserDep, body: OptimiseStart) -> OptimiseStatus:
    return opt.start(body)


@router.get("", response_model=OptimiseStatus)
def status(opt: OptimiserDep) -> OptimiseStatus:
    return opt.status()


@router.post("/pause", response_model=OptimiseStatus)
def pause(opt: OptimiserDep) -> OptimiseStatus:
    return opt.pause(True)


@router.post("/resume", response_model=OptimiseStatus)
def resume(opt: OptimiserDep) -> OptimiseStatus:
    return opt.pause(False)


@router.post("/abort", response_model=OptimiseStatus)
def abort(opt: OptimiserDep) -> OptimiseStatus:
    return opt.abort()


@router.post("/rating", response_model=OptimiseStatus)
def rating(opt: OptimiserDep, body: Rating) -> OptimiseStatus:
    return opt.rate(body.value)


def install(app: FastAPI) -> None:
    """create_app's one line: the routes."""
    app.include_router(router)
