"""The gait estimators in closed loop: the real control loop against the simulated drives,
the torque-driven user walking an evaluation family (the `family` scenario), assistance
on at the configured gains.

Open loop (controller/gait_eval.py) the estimator only listens; here the assistance it
commands moves the user's leg, and what it then sees is the leg as moved. So each figure
is judged against the angle the output encoder measured (`q` of the recording), not the
family's reference: the prediction error is qpred(t) - q(t + horizon) at the horizon the
loop predicted at (`assistance.horizon`), the stride frequency against the family's (the
user's timing follows the reference), and the walking, steady and idle labels are the
family's. On top of the open-loop figures:

- work: the user's positive hip work per stride with assistance over that of the same
  family walked with the device transparent (-0.10 = 10 % less work); only for families
  that walk on the level throughout (the normative level-walking moment the torque-driven
  user is built on, controller/sim/human.py, says nothing of stairs or a sit-to-stand);
- faults: what the safety supervisor latched during the run;
- off: the share of walking, from the first assistance of each walking bout (w_A > 0.5)
  to its end, with w_A <= 0.5, on the worse leg: how much of the walk the estimator,
  once it has recognised the gait, withholds the assistance (its own change of the
  leg's path mistaken for a change of gait did so for a third of it).

The pendulum (the paper's free link, released 20° beyond its equilibrium) with assistance
on: how far it swings beyond the release (an estimator that takes the swing for gait pumps
it; a link that is not pumped decays below 20°).

The noise_spikes family is left out: in closed loop the angle comes from the simulated
encoder, which has no noise or spikes, so it would be `steady` under another name.
"""

from __future__ import annotations

import contextlib
import io
import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from controller.config import LEGS, Params, apply_patch
from controller.gait_eval import Run, Scores, score_family, true_runs
from controller.sim.gait_families import FAMILIES, FamilyTrace, family

CLOSED_LOOP_FAMILIES = tuple(f for f in FAMILIES if f != "noise_spikes")
PENDULUM_S = 8.0  # s: long enough for a pumped link to reach its stops (±130° in 5 s)


@dataclass
class ClosedLoop:
    """One variant on one family in closed loop."""

    scores: Scores  # the open-loop figures, judged on the leg as it moved
    positive_work_j: float | None  # per stride, mean of the legs; None: not level walking
    faults: list[str]
    off: float  # share of each bout after its first assistance with w_A <= 0.5, worse leg
    walked: FamilyTrace  # the family's labels with q_true = the measured angle

    def as_dict(self) -> dict[str, Any]:
        return {**self.scores.as_dict(), "positive_work_j": self.positive_work_j,
                "faults": self.faults, "off": self.off}  # fmt: skip


def family_params(params: Params, name: str, seed: int) -> Params:
    """`params` with the family scenario's user walking family `name` drawn with `seed`."""
    return apply_patch(params, {"sim": {"family": name, "seed": seed}})


def run_family(
    params: Params, name: str, seed: int = 0, mode: str = "assist", duration: float | None = None
) -> ClosedLoop:
    """Family `name` (seed `seed`) through the loop and the simulated drives in drive
    `mode` (controller/sim/exoskeleton.py DRIVE_MODES), for the family's length or the
    first `duration` s of it."""
    from app.commands.evaluate import simulate

    p = family_params(params, name, seed)
    rate = p.control.rate_hz
    tr = family(name, seed, rate)
    length = len(tr.t) / rate
    dur = length if duration is None else min(duration, length)
    with contextlib.redirect_stdout(io.StringIO()):  # the run's own summary is not wanted
        r = simulate(p, "family", dur, mode)
    cols = r["series"]["cols"]
    n = min(len(cols["t"]), len(tr.t))
    walked = _walked(tr, cols, n)
    runs = {
        leg: Run(*(cols[f"{c}_{leg}"][:n] for c in ("qhat", "qpred", "w", "omega"))) for leg in LEGS
    }
    scores = score_family(walked, runs, horizon=p.assistance.horizon)
    work = None
    if tr.level_only:
        vals = [m.get("positive_work_j") for m in r["measures"].values()]
        good = [float(v) for v in vals if v is not None and math.isfinite(v)]
        work = float(np.mean(good)) if good else None
    off = max(assistance_off(cols[f"w_{leg}"][:n], tr.walking[:n]) for leg in LEGS)
    return ClosedLoop(scores, work, list(r["faults"]), off, walked)


def assistance_off(w: np.ndarray, walking: np.ndarray) -> float:
    """The share of the walking samples, from the first with w > 0.5 of each walking bout
    to the bout's end, that have w <= 0.5 (0 where no bout was ever assisted)."""
    after = np.zeros(len(w), dtype=bool)
    for b0, b1 in true_runs(walking):
        on = np.flatnonzero(w[b0:b1] > 0.5)
        if len(on):
            after[b0 + on[0] : b1] = True
    return float(np.mean(w[after] <= 0.5)) if after.any() else 0.0


def _walked(tr: FamilyTrace, cols: dict[str, np.ndarray], n: int) -> FamilyTrace:
    """The first n samples of `tr`'s labels, with the measured angle as the truth."""
    end = n / tr.rate_hz
    return replace(
        tr,
        t=tr.t[:n],
        q={leg: cols[f"q_{leg}"][:n] for leg in LEGS},
        q_true={leg: cols[f"q_{leg}"][:n] for leg in LEGS},
        phase={leg: tr.phase[leg][:n] for leg in LEGS},
        freq=tr.freq[:n],
        walking=tr.walking[:n],
        steady=tr.steady[:n],
        starts=[s for s in tr.starts if s < end],
        steps=[s for s in tr.steps if s < end],
        speed=tr.speed[:n],
        envelope=tr.envelope[:n],
    )


def pendulum_swing(params: Params, mode: str = "assist", duration: float = PENDULUM_S) -> float:
    """The free pendulum (released 20° beyond its equilibrium at 0.5 s) in drive `mode`:
    its largest excursion from the equilibrium, deg."""
    from app.commands.evaluate import pendulum

    with contextlib.redirect_stdout(io.StringIO()):
        r = pendulum(params, mode, duration)
    q = r["series"]["q"]
    return float(np.degrees(np.max(np.abs(q - params.sim.com_angle))))
