"""The dashboard's "Optimise" panel: find the subject's assistance gains while they walk.

The clinician ticks the gains to search and drags each one's range (in the units of the
sliders above it: ms for Δt, degrees for p_max), sets the number of rounds and what to
minimise (the device's interaction effort, or their own rating after each round), and
presses Start. Each round tries one setting for a few strides; the panel shows the
cost of each round as it comes, the best so far and the explored landscape. The run is
app/optimise_routes.py's Optimiser, the one the API drives: the same rules (the box is
checked against the sliders' own bounds; a stop, a fault or Abort puts back the gains
it started from).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot

from app.clinic import Clinic
from app.optimise_routes import OptimiseStart, OptimiseStatus, optimiser_for
from controller.optimise import DEFAULT_BOX, OPTIMISABLE

# (what the clinician reads, what the run minimises)
GOALS = {
    "Interaction effort (measured by the device)": "interaction",
    "My rating after each round (lower is better)": "rating",
}
# per searchable gain: the tick box's and the range's label (the sliders' symbols, so
# that the two panels meet, without repeating the sliders' own labels)
SEARCH_LABELS = {
    "assistance.k_a": ("Search strength K_A", "K_A range (Nm/rad)"),
    "assistance.horizon": ("Search look-ahead Δt", "Δt range (ms)"),
    "assistance.p_max": ("Search window p_max", "p_max range (deg)"),
    "transparency.k_t": ("Search transparency K_T", "K_T range (Nm/rad)"),
}
PHASES = {
    "idle": "Not running.",
    "starting": "Starting…",
    "lock": "Waiting for the gait to be recognised (w_A up)…",
    "relock": "Re-checking the best: the starting gains again, then the candidate…",
    "settle": "Settling into the new setting…",
    "measure": "Measuring…",
    "rating": "Waiting for your rating of this round.",
    "paused": "Paused: the starting gains are back.",
    "done": "Finished.",
    "stopped": "Stopped.",
}


class OptimisePanel:
    """Built inside the dashboard's "Optimise" folder; update() from its update thread."""

    def __init__(
        self, clinic: Clinic, gui: viser.GuiApi, subject_id: Callable[[], int | None]
    ) -> None:
        from app.dashboard import KNOBS  # the sliders' labels, units and steps

        self.clinic = clinic
        self.subject_id = subject_id
        self.opt = optimiser_for(clinic)
        self._knobs = {
            f"{k.section}.{k.key}": k for k in KNOBS if f"{k.section}.{k.key}" in OPTIMISABLE
        }
        self._last = ""
        gui.add_markdown(
            "Finds the gains that make walking easiest for this subject. Keep them walking: "
            "stopping, a fault or **Stop** ends the search and puts the starting gains back."
        )
        params = clinic.params()
        self._use: dict[str, Any] = {}
        self._range: dict[str, Any] = {}
        for key, knob in self._knobs.items():
            lo, hi = knob.bounds()
            current = knob.show(getattr(getattr(params, knob.section), knob.key))
            box = DEFAULT_BOX.get(key)
            initial = (
                (knob.show(box[0]), knob.show(box[1]))
                if box is not None
                else (max(lo, current * 0.5), min(hi, current * 1.5 or hi))
            )
            use_label, range_label = SEARCH_LABELS[key]
            self._use[key] = gui.add_checkbox(use_label, box is not None)
            self._range[key] = gui.add_multi_slider(
                range_label,
                min=lo,
                max=hi,
                step=knob.step,
                initial_value=initial,
                min_range=knob.step,
                hint="the search never leaves this range",
            )
        self._budget: Any = gui.add_number("Rounds", 15, min=1, max=200, step=1)
        self._goal: Any = gui.add_dropdown("Minimise", tuple(GOALS))
        self._start = gui.add_button("Start search", color="green", icon=viser.Icon.PLAYER_PLAY)
        self._pause = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE, visible=False)
        self._abort = gui.add_button("Abort search", color="red", icon=viser.Icon.X, visible=False)
        self._rating: Any = gui.add_number("Your rating", 5.0, step=0.5, visible=False)
        self._rate = gui.add_button("Submit rating", visible=False)
        self._status: Any = gui.add_markdown(PHASES["idle"])
        empty = (np.zeros(1), np.zeros(1), np.zeros(1))
        self._rounds = gui.add_uplot(
            data=empty,
            series=(
                uplot.Series(label="round"),
                uplot.Series(
                    label="cost", stroke="#1971c2", width=0, points={"show": True, "size": 7}
                ),
                uplot.Series(label="best so far", stroke="#2f9e44", width=1.5),
            ),
            title="Cost of each round",
            scales={"x": uplot.Scale(time=False, auto=True)},
            height=140,
            legend=uplot.Legend(show=True, live=False),
        )
        self._landscape = gui.add_uplot(
            data=(np.zeros(1), np.zeros(1)),
            series=(
                uplot.Series(label="gain"),
                uplot.Series(
                    label="cost", stroke="#e8590c", width=0, points={"show": True, "size": 7}
                ),
            ),
            title="Explored: cost against the first searched gain",
            scales={"x": uplot.Scale(time=False, auto=True)},
            height=140,
            legend=uplot.Legend(show=True, live=False),
        )
        self._start.on_click(lambda event: self._act(event, self._on_start))
        self._pause.on_click(lambda event: self._act(event, self._on_pause))
        self._abort.on_click(lambda event: self._act(event, self._on_abort))
        self._rate.on_click(lambda event: self._act(event, self._on_rate))

    # ---- callbacks ----
    def _act(self, event: Any, action: Callable[[], str]) -> None:
        from app.dashboard import Dashboard

        try:
            done = action()
        except Exception as exc:  # refused: said to the clinician who clicked
            Dashboard._notify(event, "Not done", str(exc), "red")
            return
        Dashboard._notify(event, done, "", "green")
        self.update()

    def body(self) -> OptimiseStart:
        box = {}
        for key, knob in self._knobs.items():
            if self._use[key].value:
                lo, hi = self._range[key].value
                box[key] = (knob.from_gui(float(lo)), knob.from_gui(float(hi)))
        return OptimiseStart(
            box=box,
            budget=int(self._budget.value),
            cost=GOALS[self._goal.value],
            subject_id=self.subject_id(),
        )

    def _on_start(self) -> str:
        self.opt.start(self.body())
        return "Search started"

    def _on_pause(self) -> str:
        paused = self.opt.status().paused
        self.opt.pause(not paused)
        return "Search resumed" if paused else "Search paused: starting gains back"

    def _on_abort(self) -> str:
        self.opt.abort()
        return "Search aborted: starting gains back"

    def _on_rate(self) -> str:
        self.opt.rate(float(self._rating.value))
        return "Rating recorded"

    # ---- the update thread ----
    def update(self) -> None:
        s = self.opt.status()
        text = self._markdown(s)
        if text == self._last:
            return
        self._last = text
        self._status.content = text
        self._start.visible = not s.active
        self._pause.visible = self._abort.visible = s.active
        self._pause.label = "Resume" if s.paused else "Pause"
        self._rating.visible = self._rate.visible = s.waiting_for_rating
        costs = [math.nan if e["cost"] is None else float(e["cost"]) for e in s.evaluations]
        if costs:
            x = np.arange(1, len(costs) + 1, dtype=float)
            best = np.fmin.accumulate(np.array(costs))
            self._rounds.data = (x, np.array(costs), best)
            key = next(iter(s.box))
            gains = np.array([e["params"][key] for e in s.evaluations])
            order = np.argsort(gains)
            knob = self._knobs[key]
            shown = np.array([knob.to_gui(v) for v in gains[order]])
            self._landscape.data = (shown, np.array(costs)[order])
            self._landscape.title = f"Explored: cost against {SEARCH_LABELS[key][1]}"

    def _markdown(self, s: OptimiseStatus) -> str:
        lines = [PHASES.get(s.phase, s.phase)]
        if s.stopped:
            lines.append(f"Why: {s.stopped}.")
        if s.active or s.evaluations:
            search = [e for e in s.evaluations if not e.get("confirm")]
            checks = len(s.evaluations) - len(search)
            lines.append(
                f"Round {len(search)} of {s.budget} done."
                + (f" Re-checks of the best: {checks}." if checks else "")
            )
        if s.default_cost is not None:
            lines.append(f"Starting gains: cost {s.default_cost:.3g}.")
        if s.best is not None:
            shown = ", ".join(
                f"{SEARCH_LABELS[k][1].split(' ')[0]} {self._knobs[k].show(v):g}"
                for k, v in s.best["params"].items()
            )
            rechecked = s.best.get("checks")
            if rechecked and not s.active:
                sd = rechecked["sd"]
                lines.append(
                    f"**Best, re-checked: {s.best['cost']:.3g}**"
                    + (f" (SD {sd:.2g})" if sd is not None else "")
                    + f" with {shown}."
                )
            else:
                lines.append(f"**Best so far: {s.best['cost']:.3g}** with {shown}.")
            lost = sum(1 for c in s.confirmed if not c["held"] and c["costs"])
            if lost:
                lines.append(
                    f"{lost} of the best did not hold the gait lock when re-checked "
                    "(lost, or w_A dipped): not kept."
                )
        if s.preset_id is not None:
            lines.append(f"Saved as a preset of the subject (preset {s.preset_id}).")
        return "  \n".join(lines)
