"""The live clinician dashboard (viser): plots, sliders, toggles, presets, recording.

Built like viser's examples: one function per panel, top to bottom, each adding its GUI
elements and short callbacks. Every callback calls `Clinic` (app/api.py), the same
validated path as the HTTP API, with source "gui"; a refused value is reported to the
browser that sent it and the control snaps back to the value in effect.

All handles live on `server.gui`, so every connected browser sees the same state. One
update thread, UPDATE_HZ times a second, reads the controller (telemetry since the last
tick, parameters, mode) and pushes plots, the 3D legs and any change made elsewhere
(the API, another browser, a preset) back into the controls.

Layout from 1280x800 up: the control panel docked left, one plot panel docked right with
a tab per leg, the 3D legs in the middle. Labels are the clinician's words; the engineering
symbol (K_A, w_A, ω, τ) stays in the label or its hint, so that the two vocabularies meet.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from decimal import Decimal
from typing import Any, Literal

import annotated_types
import numpy as np
import viser
import viser.uplot as uplot
from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

from app.chatter import CHATTER_BAR_NM, LiveChatter
from app.clinic import Busy, Clinic
from app.dashboard_guard import guarded_viser
from app.models import PresetCreate, RecordingStart
from app.optimise_panel import OptimisePanel
from app.security import TrustPolicy
from app.storage import Conflict, NotFound
from app.summary_view import summary_html, summary_view
from controller.config import (
    GEAR_RATIO,
    LEGS,
    AssistanceParams,
    ConfigError,
    ControlParams,
    OscillatorParams,
    Params,
    TransparencyParams,
    apply_patch,
    hip_joint,
)
from controller.loop_process import ControlProcessError
from controller.safety import EnableRefused

log = logging.getLogger("exoassist.dashboard")

SOURCE = "gui"
UPDATE_HZ = 20.0  # readouts, health and controls
# The plots and the 3D legs every other tick (10 Hz). Every plot update resends its whole
# window, of both leg tabs (viser cannot tell which tab a browser shows): at 20 Hz and
# 25 samples/s that was about 1 MB/s per browser, which a software-rendered browser was
# still working through seconds after it opened the page (bench/bench_first_data.py).
PLOT_EVERY_TICKS = 2
CHATTER_EVERY_TICKS = 5  # the smooth / vibrating indicator, 4 times a second
WINDOW_S = 6.0  # seconds of history in the plots
PLOT_HZ = 20.0  # plot samples per second (decimated from the control rate): 120 per window
LEG_COLOR = {"right": (214, 69, 65), "left": (47, 110, 186)}
THIGH_M = 0.42
HIP_HALF_WIDTH_M = 0.12
NO_SUBJECT = "(no subject)"
NO_PRESET = "(no preset)"
DEG = math.degrees(1.0)
# ω is the stride's angular frequency (rad/s); a stride is two steps
CADENCE_PER_OMEGA = 2.0 * 60.0 / (2.0 * math.pi)
# A value entered for a parameter is applied once it has stood this long. The browser
# sends a box's value at every keystroke: typing 1999 into "Torque limit" passed through
# 1 (1 Nm, the highest allowed) on its way to a refusal, and the 1 stayed in effect. A
# slider dragged applies when it rests.
SETTLE_S = 0.6
# The 0.6 s are those of a live receiver: a keystroke typed while viser's event loop did
# not run (a loaded machine: the 1 of 1999 "stood" 0.6 s and 1 Nm was applied) is still
# queued. The loop stamps itself every STAMP_S; a value applies only once it has run
# again for LIVE_S (the queued keystrokes are taken meanwhile), and its silence does not
# count towards SETTLE_S
STAMP_S = 0.05
STALL_S = 2.0 * STAMP_S  # a stamp this late: the loop did not run meanwhile
LIVE_S = 0.1
TOUCH_GRACE_S = SETTLE_S + 0.5  # the mirror leaves a control alone this long after a touch
PANEL_WIDTH_PX = 440  # with the 400 px control panel, 440 px of 3D view stay at 1280 px
PLOT_HEIGHT_PX = 150
# the loop's timing bar (docs/dashboard.md, "What the web side costs the loop"): beyond
# it the health light turns amber
BAR_P99_US = 200.0
BAR_LATE_FRACTION = 0.001
HEALTH_COLOR = {"green": "#2b8a3e", "amber": "#e67700", "red": "#c92a2a"}


def to_deg(rad: float) -> float:
    """rad -> degrees on screen (rounded so that the display stays short)."""
    return round(math.degrees(rad), 3)


def from_deg(deg: float) -> float:
    return math.radians(deg)


def to_ms(s: float) -> float:
    return round(s * 1000.0, 3)


def from_ms(ms: float) -> float:
    return ms / 1000.0


_UNITS: dict[str, tuple[Callable[[float], float], Callable[[float], float]]] = {
    "": (lambda v: v, lambda v: v),
    "deg": (to_deg, from_deg),
    "ms": (to_ms, from_ms),
}
_SECTIONS: dict[str, type[BaseModel]] = {
    "control": ControlParams,
    "transparency": TransparencyParams,
    "assistance": AssistanceParams,
    "oscillator": OscillatorParams,
}


@dataclass(frozen=True)
class Knob:
    """One tunable parameter on the dashboard: label, where it lives, the unit shown."""

    label: str
    section: str
    key: str
    step: float  # in the unit shown
    unit: str = ""  # "" (SI as stored), "deg" (rad stored), "ms" (s stored)
    kind: str = "slider"  # or "number" (a field for the wide-ranged gains)
    advanced: bool = False  # in the "Advanced gains" folder

    def field(self) -> FieldInfo:
        return _SECTIONS[self.section].model_fields[self.key]

    def to_gui(self, value: float) -> float:
        return _UNITS[self.unit][0](value)

    def show(self, value: float) -> float:
        """The value as the control shows it: to the step's precision (3.6°, not 3.592°).
        Only for display; the bounds keep full precision so that they stay valid."""
        exponent = Decimal(str(self.step)).normalize().as_tuple().exponent
        return round(self.to_gui(value), max(0, -int(exponent)))

    def from_gui(self, value: float) -> float:
        return _UNITS[self.unit][1](value)

    def bounds(self) -> tuple[float, float]:
        """The field's bounds in the unit shown; an open lower bound (gt) starts one step
        above it, the smallest value a slider can offer that the validator accepts."""
        lo, hi = -math.inf, math.inf
        for m in self.field().metadata:
            if isinstance(m, annotated_types.Ge):
                lo = self.to_gui(float(m.ge))  # type: ignore[arg-type]
            elif isinstance(m, annotated_types.Gt):
                lo = self.to_gui(float(m.gt)) + self.step  # type: ignore[arg-type]
            elif isinstance(m, annotated_types.Le):
                hi = self.to_gui(float(m.le))  # type: ignore[arg-type]
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{self.section}.{self.key}: a knob needs a bounded field")
        steps = math.floor((hi - lo) / self.step + 1e-9)  # a slider ends on a step
        return lo, round(lo + steps * self.step, 9)


KNOBS = (
    Knob("Transparency gain K_T (Nm/rad)", "transparency", "k_t", 0.5),
    Knob("Assistance gain K_A (Nm/rad)", "assistance", "k_a", 0.05),
    Knob("Look-ahead Δt (ms)", "assistance", "horizon", 5.0, unit="ms"),
    Knob("Assistance window p_max (deg)", "assistance", "p_max", 0.1, unit="deg"),
    Knob("Window edge ε (deg)", "assistance", "epsilon", 0.1, unit="deg", advanced=True),
    Knob("Torque limit (Nm)", "control", "torque_limit", 0.005, advanced=True),
    Knob("k_φ (1/(rad s))", "oscillator", "k_phi", 0.5, kind="number", advanced=True),
    Knob("k_ω (1/(rad s²))", "oscillator", "k_omega", 0.5, kind="number", advanced=True),
    Knob("k_α (1/s)", "oscillator", "k_alpha", 0.05, kind="number", advanced=True),
    Knob("ω min (rad/s)", "oscillator", "omega_min", 0.1, kind="number", advanced=True),
    Knob("ω max (rad/s)", "oscillator", "omega_max", 0.1, kind="number", advanced=True),
)


@dataclass
class _Control:
    """A GUI input bound to one parameter: `to_gui` and `from_gui` convert units;
    `bounds` the range its box is given (in the unit shown), None for other inputs."""

    handle: Any
    section: str
    key: str
    to_gui: Callable[[Any], Any] = lambda v: v
    from_gui: Callable[[Any], Any] = lambda v: v
    bounds: tuple[float, float] | None = None


@dataclass
class _History:
    """Decimated telemetry for the plots: a fixed window of columns."""

    columns: list[str]
    size: int
    data: np.ndarray = field(init=False)
    count: int = 0

    def __post_init__(self) -> None:
        self.data = np.full((self.size, len(self.columns)), np.nan)

    def extend(self, rows: list[list[float]]) -> None:
        if not rows:
            return
        block = np.asarray(rows[-self.size :], dtype=float)
        k = len(block)
        self.data = np.roll(self.data, -k, axis=0)
        self.data[-k:] = block
        self.count += k

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


class Dashboard:
    """The viser server with the clinician GUI; start() builds it, stop() ends it."""

    def __init__(
        self,
        clinic: Clinic,
        host: str = "127.0.0.1",
        port: int = 8080,
        policy: TrustPolicy | None = None,
    ) -> None:
        self.clinic = clinic
        self.host = host
        self.port = port
        # who may open the page and its socket (Host, Origin, token): app/dashboard_guard.py
        self.policy = policy or TrustPolicy.for_bind(host)
        self.server: viser.ViserServer | None = None
        self._controls: list[_Control] = []
        # per control: the newest entry not yet applied (its event, when it came)
        # per control: (control, the newest event, its time, and a value typed since the
        # last apply beyond the box's range: the bound it lies beyond and why it was
        # refused, or None)
        self._pending: dict[int, tuple[_Control, Any, float, tuple[float, str] | None]] = {}
        self._pending_lock = threading.Lock()
        self._stamped = self._live_since = time.monotonic()  # viser's loop, last seen
        self._assist: dict[str, Any] = {}
        self._plots: dict[str, dict[str, Any]] = {}
        self._readout: dict[str, Any] = {}
        self._legs3d: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._seq = 0
        self._decimate = 1
        self._history: _History | None = None
        self._last_state_text = ""
        self._session_dirty = threading.Event()
        self._session_lock = threading.RLock()  # GUI callbacks and the update thread
        self._subject_ids: dict[str, int] = {}
        self._chatter: dict[str, LiveChatter] = {}
        self._live_shown: object = None  # the live summary on screen
        self._preset_ids: dict[str, int] = {}
        self.ticks = 0  # update-thread iterations (tests and the bench read it)
        self.busy_s = 0.0  # wall time spent in those iterations

    # ---- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        with guarded_viser(self.policy):
            self.server = viser.ViserServer(host=self.host, port=self.port, verbose=False)
        self.port = self.server.get_port()
        params = self.clinic.params()
        self._history = self._make_history(params)
        # the full-rate command (the frames the dashboard reads are every cycle's)
        self._chatter = {leg: LiveChatter(params.control.rate_hz) for leg in LEGS}
        self._build(params)
        self.clinic.on_change(self._session_dirty.set)
        self.server.on_client_connect(self._greet)
        self.server.get_event_loop().call_soon_threadsafe(self._stamp)
        self._thread = threading.Thread(target=self._run, name="dashboard", daemon=True)
        self._thread.start()

    def _greet(self, client: viser.ClientHandle) -> None:
        """What this start found, told to every browser that connects (until closed)."""
        if self.clinic.after_crash is not None:
            client.add_notification(
                "Restarted after a crash", self.clinic.after_crash + ".", color="yellow"
            )

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self.server is not None:
            self.server.stop()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    # ---- building the GUI: one function per panel -------------------------------------

    def _build(self, params: Params) -> None:
        assert self.server is not None
        gui = self.server.gui
        gui.configure_theme(
            titlebar_content=None, control_width="large", dark_mode=False, show_logo=False
        )
        gui.main_panel.dock_left()
        gui.main_panel.set_width(400)
        self._status_panel(gui)
        # recording right below the stop: at 800 px of height, with a fault banner and
        # "Enable drives" showing, it still is on screen (and so are the gains below it)
        with gui.add_folder("Recording", expand_by_default=True):
            self._recording_panel(gui)
        with gui.add_folder("Control", expand_by_default=True):
            self._controls_panel(gui, params)
        with gui.add_folder("Subject and preset", expand_by_default=True):
            self._session_panel(gui)
        with gui.add_folder("Optimise", expand_by_default=False):
            self._optimise = OptimisePanel(
                self.clinic, gui, lambda: self._subject_ids.get(self._subject.value)
            )
        # one panel, a tab per leg: two side by side covered the 3D view below 1600 px
        panel = gui.add_panel()
        panel.dock_right()
        for leg in LEGS:
            self._plots_panel(panel, gui, leg, params)
        # the session as a whole: a tab of its own, so that a summary never pushes the
        # controls of the left panel off a laptop's screen
        with panel.add_tab("Session", icon=viser.Icon.REPORT):
            self._summary = gui.add_html(
                '<div style="color:#666">No trial yet: start a recording on the left.</div>'
            )
        panel.set_width(PANEL_WIDTH_PX)
        self._scene_panel(self.server.scene)
        # filled once the panels exist: the session refresh also shows the newest trial's
        # summary, in the Session tab
        self._refresh_session()
        # every browser starts with the camera beside the legs: flexion swings across the view
        self.server.initial_camera.position = (0.9, -2.4, 0.0)
        self.server.initial_camera.look_at = (0.0, 0.0, -0.5)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def _status_panel(self, gui: viser.GuiApi) -> None:
        """Health light, fault banner, loop timing, emergency stop (button and Esc), enable."""
        self._status = gui.add_html(
            _health_html("amber", "STARTING", "waiting for the loop", "", "")
        )
        # is the device smooth? per leg, in words, the figure beside them (app/chatter.py)
        self._smooth = gui.add_html(_chatter_html({}))
        estop = gui.add_button(
            "EMERGENCY STOP  (Esc)",
            color="red",
            icon=viser.Icon.HAND_STOP,
            hint="zero torque now, assistance off; Esc anywhere on the dashboard",
        )
        # shown only in fault or estop, the modes it leads out of: next to RUNNING it read
        # as if the drives were off
        self._enable = gui.add_button(
            "Enable drives",
            color="green",
            icon=viser.Icon.PLAYER_PLAY,
            visible=False,
            hint="clear the faults and walk the drives back to running",
        )
        # shown only while the control process is down: a restart is always asked for
        self._restart = gui.add_button(
            "Restart control process", color="orange", icon=viser.Icon.REFRESH, visible=False
        )
        hotkey = gui.add_command("Emergency stop", hotkey="escape", icon=viser.Icon.HAND_STOP)

        estop.on_click(lambda event: self._act(event, lambda: self.clinic.estop(SOURCE)))
        hotkey.on_trigger(lambda event: self._act(event, lambda: self.clinic.estop(SOURCE)))
        self._enable.on_click(lambda event: self._act(event, lambda: self.clinic.enable(SOURCE)))
        self._restart.on_click(lambda event: self._act(event, self._restart_control))

    def _controls_panel(self, gui: viser.GuiApi, params: Params) -> None:
        """Gains in the clinician's units (degrees, ms); advanced gains in a folder."""
        a, t, o = params.assistance, params.transparency, params.oscillator
        transparency = gui.add_checkbox(
            "Transparency on", t.enabled, hint="the device follows the leg (τ_T, gain K_T)"
        )
        self._bind(transparency, "transparency", "enabled")
        for leg in LEGS:
            box = gui.add_checkbox(
                f"Assistance {leg} leg", bool(getattr(a, leg)), hint=f"τ_A on the {leg} hip"
            )
            box.on_update(functools.partial(self._on_assist_box, leg))
            self._assist[leg] = box
        for knob in KNOBS:
            if not knob.advanced:
                self._add_knob(gui, params, knob)
        reset = gui.add_button("Reset oscillators", icon=viser.Icon.REFRESH)
        reset.on_click(
            lambda event: self._act(event, lambda: self.clinic.reset_oscillators(SOURCE))
        )
        with gui.add_folder("Advanced gains", expand_by_default=False):
            for knob in KNOBS:
                if knob.advanced:
                    self._add_knob(gui, params, knob)
            self._bind(
                gui.add_dropdown(
                    "Variant", ("normalised", "robust", "paper"), initial_value=o.variant
                ),
                "oscillator",
                "variant",
            )

    def _session_panel(self, gui: viser.GuiApi) -> None:
        """Subject and preset: pick, add a subject, save the gains as a preset, load one."""
        # Any: viser declares `value`'s setter apart from its getter, which mypy reads as
        # a read-only property
        self._subject: Any = gui.add_dropdown("Subject", (NO_SUBJECT,))
        self._new_subject: Any = gui.add_text("New subject", "", hint="name, then Add subject")
        add_subject = gui.add_button("Add subject", icon=viser.Icon.USER_PLUS)
        self._preset: Any = gui.add_dropdown("Preset", (NO_PRESET,))
        load = gui.add_button("Load preset", icon=viser.Icon.DOWNLOAD)
        self._preset_name: Any = gui.add_text("Preset name", "", hint="name, then Save preset")
        save = gui.add_button("Save preset", icon=viser.Icon.DEVICE_FLOPPY)

        self._subject.on_update(lambda event: self._refresh_presets())
        add_subject.on_click(lambda event: self._act(event, self._add_subject))
        save.on_click(lambda event: self._act(event, self._save_preset))
        load.on_click(lambda event: self._act(event, self._load_preset))

    def _recording_panel(self, gui: viser.GuiApi) -> None:
        """Start/stop a trial (for the selected subject and preset); its summary is in the
        Session tab of the plot panel."""
        self._rec_notes = gui.add_text("Trial notes", "")
        self._rec_button = gui.add_button("Start recording", color="blue", icon=viser.Icon.CIRCLE)
        self._rec_status = gui.add_markdown("Not recording.")
        self._rec_error = gui.add_html("", visible=False)  # the last trial's write error
        self._rec_button.on_click(lambda event: self._act(event, self._toggle_recording))

    def _plots_panel(
        self, panel: viser.PanelHandle, gui: viser.GuiApi, leg: str, params: Params
    ) -> None:
        """One tab per leg: a live readout, then hip angle, hip torque, assistance level,
        cadence and (engineering) the learned gait shape's α coefficients."""
        limit = params.control.torque_limit * hip_torque_factor(params, leg)
        empty = np.zeros(2)
        color = "rgb({},{},{})".format(*LEG_COLOR[leg])

        def chart(title: str, names: list[tuple[str, str]], y_range=None) -> Any:
            lines = [uplot.Series(label=label, stroke=stroke, width=1.5) for label, stroke in names]
            series = (uplot.Series(label="t (s)"), *lines)
            scales = {"x": uplot.Scale(time=False, auto=True)}
            if y_range is not None:
                scales["y"] = uplot.Scale(auto=False, range=y_range)
            return gui.add_uplot(
                data=(empty,) * (len(names) + 1),
                series=series,
                title=title,
                scales=scales,
                height=PLOT_HEIGHT_PX,
                # live=False: names only; the live values showed `--` without a cursor
                legend=uplot.Legend(show=True, live=False),
            )

        n = params.oscillator.n
        alpha_colors = ["#222", "#e8590c", "#2f9e44", "#1971c2", "#9c36b5", "#f08c00", "#0c8599"]
        with panel.add_tab(f"{leg.capitalize()} leg", icon=viser.Icon.CHART_LINE):
            self._readout[leg] = gui.add_markdown("")
            self._plots[leg] = {
                "angles": chart(
                    "Hip angle (deg): measured q / learned q̂ / predicted q_pred",
                    [("measured", color), ("learned", "#555"), ("predicted", "#2f9e44")],
                ),
                "torques": chart(
                    "Device torque at the hip (Nm)",
                    [
                        ("transparency τ_T", "#868e96"),
                        ("assistance τ_A", "#2f9e44"),
                        ("total τ", color),
                        ("+limit", "#000"),
                        ("-limit", "#000"),
                    ],
                    (-1.15 * limit, 1.15 * limit),
                ),
                "weight": chart(
                    "Assistance level w_A (0–1)",
                    [("level w_A", color), ("assistance on", "#2f9e44")],
                    (-0.05, 1.1),
                ),
                "omega": chart("Cadence (steps/min), from ω", [("cadence", color)]),
                "alpha": chart(
                    "Learned gait shape, α coefficients (deg)",
                    [(f"α{i}", alpha_colors[i % len(alpha_colors)]) for i in range(n + 1)],
                ),
            }

    def _scene_panel(self, scene: viser.SceneApi) -> None:
        """Pelvis and two thighs that swing with the measured hip angles."""
        scene.set_up_direction("+z")
        # no shadow pass: in a browser without a GPU (software WebGL) it doubles the cost
        # of every frame, and a shadow under the legs tells the clinician nothing
        scene.configure_default_lights(cast_shadow=False)
        scene.add_grid("/floor", width=2.0, height=2.0, cell_size=0.1, position=(0, 0, -0.9))
        scene.add_box("/pelvis", color=(120, 120, 120), dimensions=(0.16, 0.3, 0.1))
        for leg in LEGS:
            y = -HIP_HALF_WIDTH_M if leg == "right" else HIP_HALF_WIDTH_M
            hip = scene.add_frame(f"/hip_{leg}", show_axes=False, position=(0.0, y, -0.02))
            scene.add_box(
                f"/hip_{leg}/thigh",
                color=LEG_COLOR[leg],
                dimensions=(0.09, 0.09, THIGH_M),
                position=(0.0, 0.0, -THIGH_M / 2),
            )
            scene.add_box(
                f"/hip_{leg}/shank",
                color=(200, 200, 200),
                dimensions=(0.07, 0.07, 0.42),
                position=(0.0, 0.0, -THIGH_M - 0.21),
            )
            # "R"/"L" at the knee: from the camera's side the two legs overlap in colour alone
            scene.add_label(f"/hip_{leg}/label", leg[0].upper(), position=(0.0, 0.0, -THIGH_M))
            self._legs3d[leg] = hip

    # ---- callbacks: short, all through Clinic ----------------------------------------

    def _act(self, event: Any, action: Callable[[], str | None]) -> None:
        """Run a GUI action; tell the browser that clicked what it did or what went wrong."""
        try:
            done = action()
        except (
            ConfigError, NotFound, Conflict, Busy, EnableRefused, TimeoutError, ControlProcessError
        ) as exc:  # fmt: skip
            self._notify(event, "Not applied", str(exc), "red")
            return
        except ValidationError as exc:  # a name or notes the models refuse, as the API does
            self._notify(event, "Not applied", _validation_text(exc), "red")
            return
        if done:
            self._notify(event, done, "", "green")

    @staticmethod
    def _notify(event: Any, title: str, body: str, color: str) -> None:
        client = getattr(event, "client", None)
        if client is not None:
            client.add_notification(title, body, color=color, auto_close_seconds=6.0)

    def _add_knob(self, gui: viser.GuiApi, params: Params, knob: Knob) -> None:
        """A slider or number field for one parameter: its range is the validator's (the
        pydantic field's bounds, in the clinician's unit), so the two cannot disagree."""
        lo, hi = knob.bounds()
        value = knob.show(getattr(getattr(params, knob.section), knob.key))
        hint = knob.field().description
        if knob.kind == "slider":
            handle: Any = gui.add_slider(
                knob.label, min=lo, max=hi, step=knob.step, initial_value=value, hint=hint
            )
        else:
            handle = gui.add_number(
                knob.label, initial_value=value, min=lo, max=hi, step=knob.step, hint=hint
            )
        self._bind(handle, knob.section, knob.key, knob.show, knob.from_gui, (lo, hi))

    def _bind(
        self,
        handle: Any,
        section: str,
        key: str,
        to_gui: Callable[[Any], Any] = lambda v: v,
        from_gui: Callable[[Any], Any] = lambda v: v,
        bounds: tuple[float, float] | None = None,
    ) -> None:
        control = _Control(handle, section, key, to_gui, from_gui, bounds)
        self._controls.append(control)
        handle.on_update(lambda event: self._set_param(event, control))

    def _set_param(self, event: Any, control: _Control) -> None:
        if event.client is None:  # the update thread mirroring a change: nothing to do
            return
        # The browser's box clamps a value typed beyond its range to the bound when it
        # loses focus, and sends the bound: 1999 Nm typed, then Tab, came as 1.0 Nm, the
        # highest allowed, and was applied without a word. A value beyond a bound on the
        # way, then that bound, is that clamp: refused as what was typed.
        beyond = self._beyond(control)
        with self._pending_lock:  # applied by _apply_settled once it has stood SETTLE_S
            prior = self._pending.get(id(control))
            if prior is not None and prior[3] is not None:
                beyond = prior[3]
            self._pending[id(control)] = (control, event, time.monotonic(), beyond)

    def _beyond(self, control: _Control) -> tuple[float, str] | None:
        """(the bound, why refused) if the box holds a value beyond its range now."""
        if control.bounds is None:
            return None
        lo, hi = control.bounds
        shown = control.handle.value
        if not isinstance(shown, int | float) or lo <= shown <= hi:
            return None
        bound = hi if shown > hi else lo
        value = control.from_gui(shown)
        try:
            patch = {control.section: {control.key: value}}
            apply_patch(self.clinic.params(), patch, running=True)
        except ConfigError as exc:
            return bound, str(exc)
        except (TimeoutError, ControlProcessError):
            pass
        return bound, f"{shown} is beyond the range {lo} .. {hi}"

    def _stamp(self) -> None:
        """On viser's event loop, every STAMP_S: a gap is a time it did not run, which
        does not count towards a pending value's SETTLE_S."""
        now = time.monotonic()
        gap = now - self._stamped
        if gap > STALL_S:
            with self._pending_lock:
                for key, (control, event, t, beyond) in self._pending.items():
                    self._pending[key] = (control, event, t + gap - STAMP_S, beyond)
            self._live_since = now
        self._stamped = now
        if not self._stop.is_set() and self.server is not None:
            self.server.get_event_loop().call_later(STAMP_S, self._stamp)

    def _apply_settled(self) -> None:
        """The entries that have stood SETTLE_S, each as it reads now (a bound reached
        from beyond it is the box's clamp of a value refused: refused)."""
        now = time.monotonic()
        if now - self._stamped > STALL_S or now - self._live_since < LIVE_S:
            return  # viser's loop has not run (long enough): keystrokes may be queued
        wall = time.time()  # viser stamps the newest value it took for a control
        with self._pending_lock:
            due = [
                (c, e, b)
                for c, e, t, b in self._pending.values()
                if now - t >= SETTLE_S and wall - c.handle.update_timestamp >= SETTLE_S
            ]
            for c, _, _ in due:
                del self._pending[id(c)]
        for control, event, beyond in due:
            if beyond is not None and control.handle.value == beyond[0]:
                self._refuse(event, control, beyond[1])
            else:
                self._apply(event, control)

    def _apply(self, event: Any, control: _Control) -> None:
        value = control.from_gui(control.handle.value)
        try:
            self.clinic.update_params({control.section: {control.key: value}}, SOURCE)
        except (ConfigError, TimeoutError, ControlProcessError) as exc:
            self._refuse(event, control, str(exc))

    def _refuse(self, event: Any, control: _Control, why: str) -> None:
        """Say why in red; the control goes back to the value in effect."""
        self._notify(event, f"{control.section}.{control.key} not applied", why, "red")
        if self.clinic.control_down is None:
            current = getattr(getattr(self.clinic.params(), control.section), control.key)
            control.handle.value = control.to_gui(current)

    def _on_assist_box(self, leg: str, event: Any) -> None:
        self._set_assist(event, leg)

    def _set_assist(self, event: Any, leg: str) -> None:
        if event.client is None:
            return
        box = self._assist[leg]
        try:
            self.clinic.set_assist(leg, bool(box.value), SOURCE)
        except (ConfigError, NotFound, TimeoutError, ControlProcessError) as exc:
            self._notify(event, "Assistance not changed", str(exc), "red")
            if self.clinic.control_down is None:
                box.value = bool(getattr(self.clinic.params().assistance, leg))

    def _add_subject(self) -> str:
        from app.models import SubjectCreate

        name = self._new_subject.value.strip()
        if not name:
            raise ConfigError("type the subject's name first")
        subject = self.clinic.create_subject(SubjectCreate(name=name))
        self._new_subject.value = ""
        self._refresh_subjects(select=subject.id)
        return f"Subject {subject.name} added"

    def _save_preset(self) -> str:
        sid = self._subject_ids.get(self._subject.value)
        if sid is None:
            raise ConfigError("choose or add a subject first")
        name = self._preset_name.value.strip()
        if not name:
            raise ConfigError("type a name for the preset first")
        body = PresetCreate(name=name)  # the API's rules for a name
        preset = self.clinic.create_preset(sid, body.name, body.notes)
        self._preset_name.value = ""
        self._refresh_presets(select=preset.id)
        return f"Preset {preset.name} saved"

    def _load_preset(self) -> str:
        pid = self._preset_ids.get(self._preset.value)
        if pid is None:
            raise ConfigError("choose a preset first")
        self.clinic.apply_preset(pid, source=f"{SOURCE}:preset:{pid}")
        return f"Preset {self._preset.value} applied"

    def _restart_control(self) -> str:
        self.clinic.restart_control()
        return "Control process restarted: assistance off until switched on"

    def _toggle_recording(self) -> str:
        current = self.clinic.recording
        if current is not None:
            self.clinic.stop_recording(current.id, SOURCE)
            return f"Trial {current.id} recorded"
        body = RecordingStart(
            subject_id=self._subject_ids.get(self._subject.value),
            preset_id=self._preset_ids.get(self._preset.value),
            notes=self._rec_notes.value,
        )
        trial = self.clinic.start_recording(body, SOURCE)
        return f"Recording trial {trial.id}"

    # ---- the update thread -----------------------------------------------------------

    def _make_history(self, params: Params) -> _History:
        self._decimate = max(1, round(params.control.rate_hz / PLOT_HZ))
        n = params.oscillator.n
        cols = ["t"]
        for leg in LEGS:
            cols += [f"{s}_{leg}" for s in ("q", "qhat", "qpred", "tau_t", "tau_a", "tau", "w")]
            cols += [f"omega_{leg}", f"assist_{leg}"]
            cols += [f"alpha{i}_{leg}" for i in range(n + 1)]
        return _History(cols, round(WINDOW_S * PLOT_HZ))

    def _run(self) -> None:
        period = 1.0 / UPDATE_HZ
        next_t = time.monotonic()
        while not self._stop.is_set():
            start = time.perf_counter()
            try:
                self._tick()
            except Exception:
                log.exception("dashboard update")
            self.busy_s += time.perf_counter() - start
            self.ticks += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -1.0:
                next_t = time.monotonic()
            self._stop.wait(max(0.0, delay))

    def _tick(self) -> None:
        assert self.server is not None and self._history is not None
        self._apply_settled()
        down = self.clinic.control_down
        if down is not None:  # shown whether or not anyone watches: a browser may connect
            with self.server.atomic():
                self._show_control_down(down)
                self._update_recording()
            if self._session_dirty.is_set():
                self._session_dirty.clear()
                self._refresh_session()
            return
        if not self.server.get_clients():
            # nobody watching: skip the telemetry, send nothing, spare the loop
            _, self._seq = self.clinic.control.telemetry(1 << 62)
            return
        frames, self._seq = self.clinic.control.telemetry(self._seq)
        for f in frames:
            for leg, live in self._chatter.items():
                live.add(int(f.get("seq", 0)), float(f.get(f"tau_{leg}", math.nan)))
        hist = self._history
        d = self._decimate
        rows = [
            [f.get(c, math.nan) for c in hist.columns] for f in frames if f.get("seq", 0) % d == 0
        ]
        hist.extend(rows)
        params = self.clinic.params()
        state = self.clinic.state()
        with self.server.atomic():
            self._update_status(state)
            self._mirror_params(params)
            if rows and self.ticks % PLOT_EVERY_TICKS == 0:
                self._update_plots(params)
                self._update_scene(frames[-1])
            if self.ticks % CHATTER_EVERY_TICKS == 0:
                text = _chatter_html({leg: c.reading() for leg, c in self._chatter.items()})
                if self._smooth.content != text:
                    self._smooth.content = text
            self._update_recording()
            self._optimise.update()
        if self._session_dirty.is_set():
            self._session_dirty.clear()
            self._refresh_session()

    def _show_control_down(self, reason: str) -> None:
        self._restart.visible = True
        self._enable.visible = False  # nothing to enable until a control process runs
        text = _health_html(
            "red", "CONTROL PROCESS STOPPED", reason, "Press “Restart control process”.", ""
        )
        if text != self._last_state_text:
            self._status.content = text
            self._last_state_text = text

    def _update_status(self, state: dict[str, Any]) -> None:
        self._restart.visible = False
        mode = state.get("mode", "?")
        light, headline, reason, action = health(state)
        text = _health_html(
            light,
            headline,
            reason,
            action,
            f"Mode {mode.upper()} · t = {state.get('t', 0.0):.1f} s · "
            + _timing_html(state.get("loop") or {}),
        )
        if text != self._last_state_text:
            self._status.content = text
            self._last_state_text = text
        self._enable.visible = mode in ("fault", "estop")

    def _mirror_params(self, params: Params) -> None:
        """Make the controls show what is in effect (changed by the API, a preset, ...).

        A control a browser touched in the last TOUCH_GRACE_S is left alone: its change
        may still be on its way to the loop (callbacks run in viser's thread pool).
        """
        now = time.time()
        with self._pending_lock:
            pending = set(self._pending)
        for c in self._controls:
            if id(c) in pending or now - c.handle.update_timestamp < TOUCH_GRACE_S:
                continue
            value = c.to_gui(getattr(getattr(params, c.section), c.key))
            current = c.handle.value
            if isinstance(value, float) and isinstance(current, float):
                if math.isclose(value, current, rel_tol=1e-9, abs_tol=1e-9):
                    continue
            elif value == current:
                continue
            c.handle.value = value
        for leg, box in self._assist.items():
            on = bool(getattr(params.assistance, leg))
            if box.value != on and now - box.update_timestamp >= TOUCH_GRACE_S:
                box.value = on

    def _update_plots(self, params: Params) -> None:
        hist = self._history
        assert hist is not None
        t = hist.col("t")
        ok = np.isfinite(t)
        t = t[ok]
        for leg, plots in self._plots.items():
            hip = hip_torque_factor(params, leg)

            def c(name: str, scale: float = 1.0, leg: str = leg) -> np.ndarray:
                return hist.col(f"{name}_{leg}")[ok] * scale

            lim = np.full_like(t, params.control.torque_limit * hip)
            plots["angles"].data = (t, c("q", DEG), c("qhat", DEG), c("qpred", DEG))
            plots["torques"].data = (t, c("tau_t", hip), c("tau_a", hip), c("tau", hip), lim, -lim)
            plots["weight"].data = (t, c("w"), c("assist"))
            plots["omega"].data = (t, c("omega", CADENCE_PER_OMEGA))
            n = params.oscillator.n
            plots["alpha"].data = (t, *(c(f"alpha{i}", DEG) for i in range(n + 1)))
            text = _readout(hist, leg, hip)
            if self._readout[leg].content != text:
                self._readout[leg].content = text

    def _update_scene(self, frame: dict[str, Any]) -> None:
        for leg, hip in self._legs3d.items():
            q = frame.get(f"q_{leg}", 0.0)
            if not math.isfinite(q):
                continue
            # flexion (q > 0) swings the knee forward (+x): a rotation of -q about +y
            hip.wxyz = (math.cos(-q / 2), 0.0, math.sin(-q / 2), 0.0)

    def _update_recording(self) -> None:
        rec = self.clinic.recording
        color: Literal["red", "blue"]
        if rec is not None:
            label, color = "Stop recording", "red"
            elapsed = time.time() - rec.started_at.timestamp()
            status = (
                f"● **Recording trial {rec.id}** · {elapsed:.0f} s · figures so far: Session tab"
            )
        else:
            label, color = "Start recording", "blue"
            status = "Not recording."
        if self._rec_button.label != label:
            self._rec_button.label = label
            self._rec_button.color = color
        if self._rec_status.content != status:
            self._rec_status.content = status
        live = self.clinic.live_summary() if rec is not None else None
        if rec is not None and live is not None and live is not self._live_shown:
            self._live_shown = live
            self._summary.content = summary_html(f"Trial {rec.id} (recording)", summary_view(live))
        failure = self.clinic.recording_failure
        if failure is None:
            self._rec_error.visible = False
        else:
            html = _red_banner(
                f"Trial {failure[0]} stopped: its recording failed to write.",
                failure[1],
                "What was written is kept. Free disk space, then record again.",
            )
            if self._rec_error.content != html:
                self._rec_error.content = html
            self._rec_error.visible = True

    def _refresh_session(self) -> None:
        """Subjects, presets and the newest trial's summary, from the database."""
        self._refresh_subjects()
        if self.clinic.recording is not None:
            return  # the running trial's summary so far is on screen (_update_recording)
        done = [(t.id, t.summary) for t in self.clinic.store.list_trials() if t.summary]
        if done:
            rec_id, summary = done[0]
            text = summary_html(f"Session summary, trial {rec_id}", summary_view(summary))
            self._summary.content = text

    def _refresh_subjects(self, select: int | None = None) -> None:
        with self._session_lock:
            self._refresh_subjects_locked(select)

    def _refresh_subjects_locked(self, select: int | None) -> None:
        subjects = self.clinic.store.list_subjects()
        self._subject_ids = {f"{s.name} (#{s.id})": s.id for s in subjects}
        options = (NO_SUBJECT, *self._subject_ids)
        current = self._subject.value
        if select is not None:
            current = next(k for k, v in self._subject_ids.items() if v == select)
        if tuple(self._subject.options) != options:
            self._subject.options = options
        self._subject.value = current if current in options else NO_SUBJECT
        self._refresh_presets()

    def _refresh_presets(self, select: int | None = None) -> None:
        with self._session_lock:
            self._refresh_presets_locked(select)

    def _refresh_presets_locked(self, select: int | None) -> None:
        sid = self._subject_ids.get(self._subject.value)
        presets = [] if sid is None else self.clinic.store.list_presets(sid)
        self._preset_ids = {f"{p.name} (#{p.id})": p.id for p in presets}
        options = (NO_PRESET, *self._preset_ids)
        current = self._preset.value
        if select is not None:
            current = next(k for k, v in self._preset_ids.items() if v == select)
        if tuple(self._preset.options) != options:
            self._preset.options = options
        self._preset.value = current if current in options else NO_PRESET


def hip_torque_factor(params: Params, leg: str) -> float:
    """Motor-side torque to torque at the hip: the joint's gear ratio (configured, else
    the unit's 448:3) times its gearhead's efficiency (the datasheet value in
    `hardware.joints`)."""
    joint = hip_joint(params, leg)
    ratio = joint.gear_ratio if joint is not None and joint.gear_ratio else GEAR_RATIO
    return ratio * (joint.gear_efficiency if joint is not None else 1.0)


def _readout(hist: _History, leg: str, hip: float) -> str:
    """The newest values in words, the motor-side torque beside the hip torque."""

    def last(name: str) -> float:
        col = hist.col(f"{name}_{leg}")
        ok = col[np.isfinite(col)]
        return float(ok[-1]) if len(ok) else math.nan

    tau = last("tau")
    return (
        f"**Hip angle** {math.degrees(last('q')):.1f}° · "
        f"**Cadence** {last('omega') * CADENCE_PER_OMEGA:.0f} steps/min  \n"
        f"**Hip torque** {tau * hip:.1f} Nm (motor side τ {tau:.3f} Nm) · "
        f"**Assistance level** {last('w'):.2f}"
    )


def health(state: dict[str, Any]) -> tuple[str, str, str, str]:
    """(light, headline, reason, what to do) for the loop's state: red when no torque can flow
    as asked, amber when it runs but should not be trusted as is, green otherwise."""
    mode = state.get("mode", "?")
    if mode in ("fault", "estop"):
        what = "EMERGENCY STOP" if mode == "estop" else "FAULT"
        faults = [str(f) for f in state.get("faults") or []] or ["no details"]
        # the first faults name the cause; a burst of the same EMCY must not push the
        # controls below off a laptop's screen
        shown = "; ".join(faults[:2]) + (f" and {len(faults) - 2} more" if len(faults) > 2 else "")
        return (
            "red",
            f"{what}: zero torque, assistance off",
            shown,
            "Check the subject and the device, then press “Enable drives”.",
        )
    if mode != "running":
        return "red", f"DRIVES {mode.upper()}", "the loop has ended", "Restart exoassist serve."
    reasons = list(state.get("warnings") or [])
    loop = state.get("loop") or {}
    p99 = (loop.get("period_error_us") or {}).get("p99")
    if p99 is not None and p99 > BAR_P99_US:
        reasons.append(f"loop timing off: p99 period error {p99:.0f} µs (bar {BAR_P99_US:.0f})")
    if _late_fraction(loop) > BAR_LATE_FRACTION:
        reasons.append(f"{_late_fraction(loop):.1%} cycles late (bar {BAR_LATE_FRACTION:.1%})")
    if reasons:
        return (
            "amber",
            "RUNNING WITH WARNINGS",
            "; ".join(reasons),
            (
                "Assistance may be uneven: give the loop real-time priority and close other "
                "programs (docs/dashboard.md)."
            ),
        )
    return "green", "RUNNING", "timing within the bar", "Nothing to do."


def _late_fraction(loop: dict[str, Any]) -> float:
    cycles = loop.get("cycles") or 0
    return (loop.get("late_cycles") or 0) / cycles if cycles else 0.0


def _timing_html(loop: dict[str, Any]) -> str:
    """The loop's figures, each green within the bar and red beyond it."""

    def mark(text: str, ok: bool) -> str:
        colour = HEALTH_COLOR["green" if ok else "red"]
        return f'<span style="color:{colour};font-weight:600">{_escape(text)}</span>'

    p99 = (loop.get("period_error_us") or {}).get("p99")
    late = _late_fraction(loop)
    parts = [f"loop {loop.get('rate_hz', 0):.0f} Hz"]
    if p99 is not None:
        parts.append("p99 |period error| " + mark(f"{p99:.0f} µs", p99 <= BAR_P99_US))
    parts.append(
        "late cycles "
        + mark(f"{loop.get('late_cycles', 0)} ({late:.2%})", late <= BAR_LATE_FRACTION)
    )
    return " · ".join(parts)


def _health_html(light: str, headline: str, reason: str, action: str, timing: str) -> str:
    """The status block: red is a filled banner (it cannot be overlooked), amber and
    green a coloured bar with the light."""
    colour = HEALTH_COLOR[light]
    tail = f'<br><span style="font-size:12px">{timing}</span>' if timing else ""
    if light == "red":
        return _red_banner(headline, reason, action) + tail
    return (
        f'<div style="border-left:10px solid {colour};padding:4px 10px;font-size:13px">'
        f'<span style="color:{colour};font-size:16px;font-weight:700">● {_escape(headline)}'
        f"</span><br>{_escape(reason)}. <i>{_escape(action)}</i>"
        + (f'<br><span style="font-size:12px">{timing}</span>' if timing else "")
        + "</div>"
    )


def _chatter_html(readings: dict[str, Any]) -> str:
    """One line: per leg smooth or vibrating in words (coloured by the bar), the figure
    beside them in small type, the frequency in the tooltip (one line: at 1280x800 the
    controls below must stay on screen with a fault banner showing)."""
    parts, tips = [], []
    for leg in LEGS:
        r = readings.get(leg)
        if r is None or r.rms is None:
            colour, words, figure = "#868e96", "measuring…", ""
        else:
            colour = HEALTH_COLOR["green" if r.rms <= CHATTER_BAR_NM else "amber"]
            words = r.words.removeprefix("device ")
            figure = f"{r.rms:.3f}"
            hz = f" at {r.hz:.0f} Hz" if r.hz is not None else ""
            tips.append(f"{leg} {r.rms:.4f} Nm{hz}")
        parts.append(
            f'<span style="color:{colour};font-weight:700">● {leg.capitalize()} '
            f'{_escape(words)}</span> <span style="color:#666;font-size:11px">{figure}</span>'
        )
    tip = (
        f"vibration: commanded torque above 5 Hz over the last 4 s, RMS (Nm, motor side); "
        f"bar {CHATTER_BAR_NM} Nm" + (": " + ", ".join(tips) if tips else "")
    )
    return (
        f'<div style="padding:0 10px;font-size:14px;white-space:nowrap" title="{tip}">'
        "Device: " + " · ".join(parts) + ' <span style="color:#666;font-size:11px">Nm</span>'
        "</div>"
    )


def _red_banner(title: str, detail: str, action: str) -> str:
    return (
        '<div style="background:#c92a2a;color:#fff;padding:10px 12px;border-radius:6px;'
        f'font-weight:600;font-size:15px">{_escape(title)}<br>'
        f'<span style="font-weight:400">{_escape(detail)}</span><br>'
        f'<span style="font-weight:400">{_escape(action)}</span></div>'
    )


def _validation_text(exc: ValidationError) -> str:
    """What the models refused, field by field, without echoing the input."""
    return "; ".join(
        f"{'.'.join(str(x) for x in e['loc']) or 'value'}: {e['msg']}" for e in exc.errors()
    )


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
