"""The clinic service: the one validated path from a clinician's action to the controller
and the database.

The API routes (app/api.py) and the viser dashboard's callbacks (app/dashboard.py) both
call `Clinic`, with their own `source` ("api", "gui") for the audit log: controller
commands, subjects, presets, trials (recordings) and the audit log, the trial's
lifecycle (summary, exports, a recording that fails or is cut short by a dead control
process) and the restart of the control process.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

from app import models
from app.exports import export, export_current, export_targets
from app.models import tunable_params, without_restart_keys
from app.session import LiveSession
from app.storage import NotFound, Store
from app.summary import summarize_file
from app.summary_view import summary_view
from controller.config import LEGS, ConfigError, Params, apply_patch
from controller.interface import ControlInterface
from controller.loop_process import (
    ControlProcess,
    ControlProcessError,
)
from controller.recording import remove_stale_temps, sidecar_path, trace_path

log = logging.getLogger("exoassist.clinic")

ESTOP_CONFIRM_S = 0.5  # how long an e-stop call waits to see the loop take it


class Heartbeat(Protocol):
    """A control process that watches the web side (controller/loop_process.py)."""

    def beat(self) -> None: ...
    def disarm(self) -> None: ...


class _Closed(Exception):
    """The clinic was closed while a background worker ran: it stops there."""


class Busy(RuntimeError):
    """The action conflicts with what is going on (a recording already runs, ...)."""


def finite(obj: Any) -> Any:
    """The same structure with NaN/infinity as None: JSON has no NaN."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite(v) for v in obj]
    return obj


class Clinic:
    """Controller commands, subjects, presets, recordings and the audit log."""

    def __init__(
        self, control: ControlInterface, store: Store, after_crash: str | None = None
    ) -> None:
        self.control = control
        self.store = store
        # what this start found: the last server on its data folder did not stop cleanly
        # (the clinician is told on every page and the dashboard, not only on stderr)
        self.after_crash = after_crash
        self._lock = threading.RLock()
        self._recording: models.Recording | None = None
        self._live: LiveSession | None = None  # the running trial's summary so far
        self._changes_seen = 0
        self._changes_epoch = 0  # control processes started again (each numbers from 0)
        self._flush_lock = threading.Lock()  # one audit flush at a time (flush_changes)
        self._audit_failing = False  # the last flush failed (logged once: _log_changes)
        self._listeners: list[Callable[[], None]] = []
        self._stop = threading.Event()
        self._pump: threading.Thread | None = None
        self._workers: list[threading.Thread] = []
        self._trial_files: dict[str, int] = {}  # trial ids by recording file name
        # the background workers' store access against close(): the store is closed by
        # the caller after it, and an export can outlast close()'s wait for it
        self._store_lock = threading.Lock()
        self._closed = False
        # the last recording that failed to write: (trial id, reason), until the next one
        self.recording_failure: tuple[int, str] | None = None
        if isinstance(control, ControlProcess):
            control.on_exit(self._control_died)

    # ---- lifecycle -------------------------------------------------------------------

    def start(self) -> None:
        """Start copying the controller's change log into the database (every 0.2 s),
        and finish the trials a kill cut short (summary, MCAP, figure) in the background."""
        if self._pump is None:
            # temporary files of atomic writes (sidecars, exports) that a kill left behind
            for folder in (self.store.data_dir, self.store.recordings_dir):
                for tmp in remove_stale_temps(folder):
                    log.info("removed %s, left by a killed writer", tmp.name)
            self._pump = threading.Thread(target=self._pump_loop, name="audit", daemon=True)
            self._pump.start()
            self._in_background(self._recover)

    def _recover(self) -> None:
        """Finish what a kill or a quick shutdown left undone: the summary of a trial cut
        short, and MCAP/figure exports that were never recorded."""
        with self._open_store() as store:
            trials = store.list_trials()
        for trial in trials:
            if trial.status == "recording" or not trial.files.csv:
                continue
            csv_path = Path(trial.files.csv)
            if not csv_path.exists():
                # killed as the recording started, before its first line: nothing to
                # list (it names its files from before the recorder starts)
                log.warning("recording %s: its file was never written", trial.id)
                with self._open_store() as store:
                    store.set_trial_files(trial.id, models.RecordingFiles())
                continue
            # a kill between the recorder's start (which writes the sidecar and the trace)
            # and the trial's second naming of its files left them unnamed
            found = _files(csv_path)
            named = trial.files.model_copy(update={
                "json_sidecar": trial.files.json_sidecar or found.json_sidecar,
                "trace": trial.files.trace or found.trace,
            })  # fmt: skip
            if named != trial.files:
                with self._open_store() as store:
                    trial = store.set_trial_files(trial.id, named)
            if trial.summary is None:
                try:
                    summary = summarize_file(csv_path, _sidecar(csv_path))
                except (OSError, ValueError) as exc:
                    log.warning("summary of recording %s: %s", trial.id, exc)
                    continue
                with self._open_store() as store:
                    store.set_trial_summary(trial.id, summary)
            if trial.files.mcap is None or trial.files.report_png is None:
                self._export(trial.id, csv_path)

    def close(self) -> None:
        self._stop.set()
        if self._pump is not None:
            self._pump.join(timeout=2)
            self._pump = None
        if self.recording is not None:
            try:
                self.stop_recording(source="shutdown")
            except Exception as exc:  # the controller may already be gone, or hung
                log.exception("stopping the recording at shutdown")
                # the trial is over either way: left 'recording', the next start took
                # this clean stop for a kill or a crash
                self._control_died(f"not stopped at shutdown: {exc}")
        for w in self._workers:  # exports still running finish in their own processes;
            w.join(timeout=2.0)  # what they leave unrecorded, the next start picks up
        with self._store_lock:
            self._closed = True
        try:
            self.flush_changes()
        except Exception:  # a signal to the process group may have stopped the loop first
            log.warning(
                "audit log: the controller was gone at shutdown; changes of its "
                "last 0.2 s may be missing (a recording's sidecar still has them)"
            )

    def _pump_loop(self) -> None:
        while not self._stop.wait(0.2):
            if self.control_down is not None:
                continue  # nothing to read until a restart
            self._log_changes()
            try:
                self._check_recording()
            except Exception:
                log.exception("recording check")

    def _check_recording(self) -> None:
        """A recording whose writes fail (disk full, ...) is stopped here, within one
        pump period of the recorder's failed flush: what it wrote stays, the trial ends
        in 'error' with the reason, the loop goes on."""
        rec = self._recording
        if rec is None:
            return
        error = self.control.snapshot().get("recording_error")
        if not error:
            return
        with self._lock:
            if self._recording is None or self._recording.id != rec.id:
                return  # stopped meanwhile
            self._recording = None
            self._set_live(None)
            self.recording_failure = (rec.id, str(error))
            try:
                self.control.stop_recording()
            except OSError as exc:  # the last rows do not fit either: the file keeps the rest
                log.warning("recording %s: closing after the write error: %s", rec.id, exc)
        log.error("recording %s stopped: %s", rec.id, error)
        files, summary = _closed_files(Path(rec.files.csv or ""))
        self.store.finish_trial(rec.id, files, summary, "error", str(error))
        self._notify()

    def flush_changes(self) -> int:
        """Store the changes the controller logged since the last flush. One flush at a
        time, and only stored changes count as seen: a request's flush that comes while
        the pump commits waits for that commit, so that its answer never goes out before
        the change it made is stored (a kill meanwhile lost it)."""
        with self._flush_lock:
            with self._lock:
                seen, epoch = self._changes_seen, self._changes_epoch
                new = self.control.changes(seen)
            if new and new[0].seq > seen:
                log.warning(
                    "audit log: changes %d..%d left the controller's memory before they "
                    "were stored", seen, new[0].seq - 1,
                )  # fmt: skip
            # each with the trial whose recording ran as the loop logged it, as its
            # sidecar has it (tagged with the one running at the flush, a change just
            # before a start or just before a stop went to the wrong trial)
            stored = self.store.add_changes(new, self._trial_files)
            if new:
                with self._lock:
                    if self._changes_epoch == epoch:  # no restart's new numbering meanwhile
                        self._changes_seen = new[-1].seq + 1
            return stored

    def _log_changes(self) -> None:
        """The audit log of a change the caller is about to acknowledge, now: the pump
        stores it only within 0.2 s, and a control process that died meanwhile took it
        along. Never raises: the change is in effect, whatever the log's fate (logged
        once while the store keeps failing; the changes not stored are tried again)."""
        try:
            self.flush_changes()
        except Exception:
            if not self._audit_failing:
                log.exception("audit log: not stored (tried again every 0.2 s)")
            self._audit_failing = True
        else:
            if self._audit_failing:
                log.warning("audit log: stored again")
            self._audit_failing = False

    def on_change(self, listener: Callable[[], None]) -> None:
        """Call `listener` after subjects, presets or recordings changed (the GUI)."""
        self._listeners.append(listener)

    def _notify(self) -> None:
        for listener in self._listeners:
            try:
                listener()
            except Exception:
                log.exception("listener")

    # ---- the control process's life --------------------------------------------------

    @property
    def control_down(self) -> str | None:
        """Why the control process ended by itself, None while it runs (or for a loop
        thread, which lives and dies with this process)."""
        control = self.control
        return control.down_reason if isinstance(control, ControlProcess) else None

    def _control_died(self, reason: str) -> None:
        """The control process ended by itself (or did not answer at shutdown): the
        trial it recorded is over. Its CSV keeps every row up to the recorder's last
        flush; summary and exports follow in the background."""
        with self._lock:
            rec, self._recording = self._recording, None
            self._set_live(None)
        if rec is not None:
            csv_path = Path(rec.files.csv or "")
            files = _files(csv_path)  # the trace too: readable up to its last container
            self.store.finish_trial(rec.id, files, None, "interrupted", reason)
            log.error("recording %s interrupted: %s", rec.id, reason)
            self._in_background(self._finish_cut_short, rec.id, csv_path)
        self._notify()

    def _finish_cut_short(self, rec_id: int, csv_path: Path) -> None:
        try:
            summary = summarize_file(csv_path, _sidecar(csv_path))
        except (OSError, ValueError) as exc:
            log.warning("summary of recording %s: %s", rec_id, exc)
        else:
            with self._open_store() as store:
                store.set_trial_summary(rec_id, summary)
        self._export(rec_id, csv_path)
        self._notify()

    def _in_background(self, target: Callable[..., None], *args: Any) -> None:
        def work() -> None:
            try:
                target(*args)
            except _Closed:
                log.info("%s: shut down before it ended; the next start finishes it",
                         target.__name__)  # fmt: skip

        worker = threading.Thread(target=work, name=target.__name__, daemon=True)
        self._workers.append(worker)
        worker.start()

    @contextlib.contextmanager
    def _open_store(self) -> Iterator[Store]:
        """The store for a background worker, held open while it is used; _Closed once
        close() has returned (what the worker would have recorded, the next start's
        recovery records)."""
        with self._store_lock:
            if self._closed:
                raise _Closed
            yield self.store

    def restart_control(self) -> None:
        """Start the control process again after it ended by itself (explicit only)."""
        control = self.control
        if not isinstance(control, ControlProcess):
            raise Busy("the control loop runs in this process: restart the server")
        if control.down_reason is None:
            raise Busy("the control process is running")
        with self._lock:
            control.restart()
            self._changes_seen = 0  # the new process numbers its changes from 0
            self._changes_epoch += 1
        log.warning("control process restarted (assistance off until switched on)")
        self._notify()

    # ---- control ---------------------------------------------------------------------

    def params(self) -> Params:
        return self.control.params()

    def update_params(self, patch: dict[str, Any], source: str) -> Params:
        params = self.control.update_params(patch, source)
        self._log_changes()
        return params

    def set_assist(self, leg: str, enabled: bool, source: str) -> None:
        if leg not in LEGS:
            raise NotFound(f"leg {leg!r} not found (legs: {', '.join(LEGS)})")
        self.control.set_assist(leg, enabled, source)  # refused during an e-stop or a fault
        self._log_changes()

    def reset_oscillators(self, source: str) -> None:
        self.control.reset_oscillators(source)
        self._log_changes()

    def estop(self, source: str) -> None:
        """E-stop, and return once the loop has taken it (its next cycle)."""
        self.control.estop(source)
        deadline = time.monotonic() + ESTOP_CONFIRM_S
        while self.control.snapshot()["mode"] != "estop":
            if time.monotonic() >= deadline:
                # never "zero torque" unless it was seen: the caller must know (503)
                raise TimeoutError(
                    f"the emergency stop was sent but not seen taken within {ESTOP_CONFIRM_S} s"
                )
            time.sleep(0.0005)
        self._log_changes()

    def enable(self, source: str) -> None:
        self.control.enable(source)
        self._log_changes()

    def state(self) -> dict[str, Any]:
        state = finite(self.control.snapshot())
        # the controller names the running recording's file by its path: clients get the
        # file name (the server's folders are not theirs to know)
        path = state.get("recording")
        if isinstance(path, str):
            state["recording"] = Path(path).name
            error = state.get("recording_error")
            if isinstance(error, str):
                state["recording_error"] = error.replace(str(Path(path).parent) + "/", "")
        if not state.get("recording_error") and self.recording_failure is not None:
            # the loop forgets a failed recorder once it is stopped; the clinic does not
            state["recording_error"] = self.recording_failure[1]
        warnings = []
        loop = state.get("loop") or {}
        scheduling = str(loop.get("scheduling", ""))
        if loop.get("paced") and not scheduling.startswith("fifo"):
            warnings.append(
                f"no real-time priority for the control loop ({scheduling}): "
                "it may starve under load"
            )
        state["warnings"] = warnings
        state["after_crash"] = self.after_crash
        return state

    # ---- subjects and presets --------------------------------------------------------

    def create_subject(self, body: models.SubjectCreate) -> models.Subject:
        subject = self.store.create_subject(body.name, body.notes)
        self._notify()
        return subject

    def create_preset(
        self, subject_id: int, name: str, notes: str = "", patch: dict[str, Any] | None = None
    ) -> models.Preset:
        """A preset of the parameters in effect, with `patch` merged in if given (a
        restart-only key that differs from the running value is refused: such a preset
        could never be applied)."""
        base = self.control.params()
        params = apply_patch(base, patch, running=True) if patch else base
        preset = self.store.create_preset(
            subject_id, name, tunable_params(params), notes, in_effect=base
        )
        self._notify()
        return preset

    def import_preset(self, subject_id: int, text: str, name: str | None) -> models.Preset:
        in_effect = self.control.params()
        preset = self.store.import_preset_toml(subject_id, text, name, in_effect=in_effect)
        self._notify()
        return preset

    def delete_preset(self, preset_id: int) -> None:
        self.store.delete_preset(preset_id)
        self._notify()

    def apply_preset(self, preset_id: int, source: str | None = None) -> Params:
        preset = self.store.get_preset(preset_id)
        # presets saved by older versions also hold the restart-only keys: not theirs to set
        patch = without_restart_keys(preset.params)
        return self.update_params(patch, source or f"preset:{preset_id}")

    # ---- recordings ------------------------------------------------------------------

    @property
    def recording(self) -> models.Recording | None:
        return self._recording

    def start_recording(self, body: models.RecordingStart, source: str) -> models.Recording:
        with self._lock:
            if self._recording is not None:
                raise Busy(f"recording {self._recording.id} is running: stop it first")
            subject = None if body.subject_id is None else self.store.get_subject(body.subject_id)
            preset = None if body.preset_id is None else self.store.get_preset(body.preset_id)
            if preset is not None and subject is not None and preset.subject_id != subject.id:
                raise ConfigError(f"preset {preset.id} belongs to subject {preset.subject_id}")
            trial = self.store.create_trial(body.subject_id, body.preset_id, body.notes)
            self.recording_failure = None
            csv_path = self.store.recordings_dir / f"trial-{trial.id:04d}.csv"
            meta = {
                "recording_id": trial.id,
                "subject": None if subject is None else subject.model_dump(mode="json"),
                "preset": None if preset is None else preset.model_dump(mode="json"),
                "notes": body.notes,
                "source": source,
            }
            # the files are the trial's before the recorder writes them: a kill from here
            # on leaves a trial that names its files (recovered as "interrupted")
            trial = self.store.set_trial_files(trial.id, _files(csv_path))
            self._trial_files[csv_path.name] = trial.id
            try:
                self.control.start_recording(csv_path, meta)
            except Exception as exc:
                del self._trial_files[csv_path.name]
                self.store.delete_trial_row(trial.id)
                if isinstance(exc, ControlProcessError):
                    raise  # 503 with the reason, like every control route
                raise Busy(f"the recorder refused to start: {exc}") from exc
            trial = self.store.set_trial_files(trial.id, _files(csv_path))  # the trace too
            self._recording = trial
            self._set_live(LiveSession(csv_path).start())
        self._notify()
        return trial

    def _set_live(self, live: LiveSession | None) -> None:
        old, self._live = self._live, live
        if old is not None:
            old.stop()

    def live_summary(self) -> models.Summary | None:
        """The running trial's summary of the rows written so far (app/session.py),
        refreshed every few seconds; None without a running trial or before the first."""
        live = self._live
        return None if live is None or self._recording is None else live.summary

    def stop_recording(self, rec_id: int | None = None, source: str = "api") -> models.Recording:
        with self._lock:
            current = self._recording
            if current is None or (rec_id is not None and rec_id != current.id):
                if rec_id is not None:
                    self.store.get_trial(rec_id)  # 404 for an unknown id
                raise Busy("no such recording is running")
            path = self.control.stop_recording()
            self._recording = None
            live = self._live
            self._set_live(None)
        csv_path = Path(path) if path is not None else Path(current.files.csv or "")
        files, summary = _closed_files(csv_path, live)
        trial = self.store.finish_trial(current.id, files, summary)
        self.flush_changes()
        if summary is not None:
            self._in_background(self._export, trial.id, csv_path)
        else:  # fewer than two rows, or unreadable (logged): nothing a figure could show
            log.warning("recording %s: no summary, so no MCAP export or report", trial.id)
        self._notify()
        return trial

    def _export(self, rec_id: int, csv_path: Path) -> None:
        """MCAP export and the report figure, in the background; the trials page polls.

        Each runs in a child process at low priority (app/exports.py)."""
        for kind, out in export_targets(csv_path).items():
            if not export_current(out, csv_path):
                made = export(kind, csv_path, out)
                if made is None:
                    continue
            # written now, or (atomically) by an export this process did not see finish
            with self._open_store() as store:
                trial = store.get_trial(rec_id)
                store.set_trial_files(rec_id, trial.files.model_copy(update={kind: str(out)}))
            self._notify()

    def get_recording(self, rec_id: int) -> models.Recording:
        return self._with_live(public_recording(self.store.get_trial(rec_id)))

    def list_recordings(self) -> list[models.Recording]:
        return [self._with_live(public_recording(t)) for t in self.store.list_trials()]

    def _with_live(self, trial: models.Recording) -> models.Recording:
        """The running trial with its summary so far (`complete` false)."""
        rec = self._recording
        if trial.status != "recording" or rec is None or rec.id != trial.id:
            return trial
        live = self.live_summary()
        view = None if live is None else summary_view(live)
        return trial.model_copy(update={"summary": live, "summary_view": view})


def _sidecar(csv_path: Path) -> str | None:
    side = sidecar_path(csv_path)
    return str(side) if side.exists() else None


def _files(csv_path: Path) -> models.RecordingFiles:
    """A recording's CSV, sidecar and CAN trace (REC.blf, written beside it by a
    tracing master: controller/canopen/trace.py), those that exist."""
    trace = trace_path(csv_path)
    return models.RecordingFiles(
        csv=str(csv_path),
        json_sidecar=_sidecar(csv_path),
        trace=str(trace) if trace.exists() else None,
    )


def _closed_files(
    csv_path: Path, live: LiveSession | None = None
) -> tuple[models.RecordingFiles, models.Summary | None]:
    """A closed recording's files and its summary (None, logged, if it cannot be read):
    from the live summary's reader if it followed the trial (it reads only the last
    rows), else from the file."""
    files = _files(csv_path)
    try:
        if live is not None:
            return files, live.final()
        return files, summarize_file(csv_path, files.json_sidecar)
    except (OSError, ValueError) as exc:
        log.warning("summary of %s: %s", csv_path, exc)
        return files, None


DOWNLOADS = {
    "csv": ("data.csv", "text/csv"),
    "json_sidecar": ("meta.json", "application/json"),
    "mcap": ("data.mcap", "application/octet-stream"),
    "report_png": ("report.png", "image/png"),
    "trace": ("trace.blf", "application/octet-stream"),
}


def public_recording(trial: models.Recording) -> models.Recording:
    """A trial as clients see it: file names (never the server's paths) and download URLs."""
    present = {kind: path for kind, path in trial.files.model_dump().items() if path}
    urls = {kind: f"/api/recordings/{trial.id}/{DOWNLOADS[kind][0]}" for kind in present}
    names = models.RecordingFiles(**{kind: Path(path).name for kind, path in present.items()})
    view = None if trial.summary is None else summary_view(trial.summary)
    return trial.model_copy(update={"files": names, "urls": urls, "summary_view": view})
