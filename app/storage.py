"""Subjects, presets, trials and the audit log in one SQLite file (stdlib sqlite3).

Durability: WAL journal with synchronous=FULL, every write in its own transaction, so a
committed preset survives a kill (or a power cut) at any moment and a half-done write
leaves nothing behind. The schema is versioned with PRAGMA user_version; MIGRATIONS[k]
takes a database from version k to k + 1 and runs inside one transaction.

Presets store every key of the tunable sections (controller.config.TUNABLE_SECTIONS) that
may change while the loop runs, validated through controller.config on the way in, and
import/export as TOML, read as strictly as the API's JSON (app/models.py's models).
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import threading
import tomllib
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import tomli_w
from pydantic import ValidationError

from app.instance import PRIVATE_DIR, PRIVATE_FILE, private_folder
from app.models import (
    Preset,
    PresetFile,
    Recording,
    RecordingFiles,
    Subject,
    Summary,
    without_restart_keys,
)
from controller.config import (
    RESTART_KEYS,
    TUNABLE_SECTIONS,
    ConfigError,
    Params,
    apply_patch,
    format_validation_error,
)
from controller.interface import ParamChange

DB_NAME = "exoassist.sqlite3"
TrialEnd = Literal["done", "interrupted", "error"]

MIGRATIONS: list[str] = [
    # 0 -> 1
    """
    CREATE TABLE subjects (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        name TEXT NOT NULL,
        notes TEXT NOT NULL DEFAULT '',
        created_at TEXT NOT NULL
    );
    CREATE TABLE presets (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        subject_id INTEGER NOT NULL REFERENCES subjects(id) ON DELETE CASCADE,
        name TEXT NOT NULL,
        notes TEXT NOT NULL DEFAULT '',
        params TEXT NOT NULL,
        created_at TEXT NOT NULL,
        updated_at TEXT NOT NULL,
        UNIQUE (subject_id, name)
    );
    CREATE TABLE trials (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        subject_id INTEGER REFERENCES subjects(id) ON DELETE SET NULL,
        preset_id INTEGER REFERENCES presets(id) ON DELETE SET NULL,
        notes TEXT NOT NULL DEFAULT '',
        status TEXT NOT NULL CHECK (status IN ('recording', 'done', 'interrupted')),
        started_at TEXT NOT NULL,
        stopped_at TEXT,
        files TEXT NOT NULL DEFAULT '{}',
        summary TEXT
    );
    CREATE TABLE audit (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        t REAL NOT NULL,
        wall REAL NOT NULL,
        key TEXT NOT NULL,
        old TEXT,
        new TEXT,
        source TEXT NOT NULL,
        trial_id INTEGER REFERENCES trials(id) ON DELETE SET NULL
    );
    CREATE INDEX audit_trial ON audit (trial_id);
    """,
    # 1 -> 2: a trial may end in 'error' (its recording failed to write), and every
    # trial that did not end 'done' says why. SQLite cannot change a CHECK in place: the
    # table is rebuilt (with foreign keys off, so that the audit's references stay).
    """
    CREATE TABLE trials_new (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        subject_id INTEGER REFERENCES subjects(id) ON DELETE SET NULL,
        preset_id INTEGER REFERENCES presets(id) ON DELETE SET NULL,
        notes TEXT NOT NULL DEFAULT '',
        status TEXT NOT NULL CHECK (status IN ('recording', 'done', 'interrupted', 'error')),
        started_at TEXT NOT NULL,
        stopped_at TEXT,
        files TEXT NOT NULL DEFAULT '{}',
        summary TEXT,
        reason TEXT
    );
    INSERT INTO trials_new (id, subject_id, preset_id, notes, status, started_at, stopped_at,
                            files, summary)
        SELECT id, subject_id, preset_id, notes, status, started_at, stopped_at, files, summary
        FROM trials;
    DROP TABLE trials;
    ALTER TABLE trials_new RENAME TO trials;
    """,
]
KILLED = "cut short: the server was killed or crashed while it recorded"
SCHEMA_VERSION = len(MIGRATIONS)


class NotFound(LookupError):
    """No row with that id; the message names what was looked up."""


class Conflict(ValueError):
    """The write would break a uniqueness rule (a preset name per subject)."""


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _json(value: Any) -> str:
    return json.dumps(value, allow_nan=False, separators=(",", ":"))


class Store:
    """One SQLite database under `data_dir`; safe to share between threads."""

    def __init__(self, data_dir: str | Path) -> None:
        self.data_dir = Path(data_dir)
        if not self.data_dir.is_dir():  # serve's lock took it first and warned already
            private_folder(self.data_dir)
        self.recordings_dir = self.data_dir / "recordings"
        self.recordings_dir.mkdir(mode=PRIVATE_DIR, exist_ok=True)
        self.path = self.data_dir / DB_NAME
        with contextlib.suppress(FileExistsError):  # SQLite gives its -wal and -shm its mode
            os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, PRIVATE_FILE))
        self._lock = threading.RLock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.execute("PRAGMA busy_timeout=5000")
        self._migrate()
        # A trial still marked 'recording' was cut short by a crash or a kill: its CSV
        # holds everything up to that moment.
        with self._tx() as db:
            db.execute(
                "UPDATE trials SET status='interrupted', reason=? WHERE status='recording'",
                (KILLED,),
            )

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _migrate(self) -> None:
        version = self._db.execute("PRAGMA user_version").fetchone()[0]
        if version > SCHEMA_VERSION:
            raise RuntimeError(
                f"{self.path}: schema version {version} is newer than this software "
                f"({SCHEMA_VERSION}); upgrade exoassist"
            )
        if version == SCHEMA_VERSION:
            return
        # off outside the transactions (SQLite ignores it inside one): a migration that
        # rebuilds a table must not cascade its DROP into the rows that refer to it
        self._db.execute("PRAGMA foreign_keys=OFF")
        try:
            for k in range(version, SCHEMA_VERSION):
                with self._tx() as db:
                    for statement in MIGRATIONS[k].split(";"):
                        if statement.strip():
                            db.execute(statement)
                    broken = db.execute("PRAGMA foreign_key_check").fetchall()
                    if broken:
                        raise RuntimeError(f"{self.path}: migration {k + 1}: broken references")
                    db.execute(f"PRAGMA user_version = {k + 1}")
        finally:
            self._db.execute("PRAGMA foreign_keys=ON")

    @property
    def schema_version(self) -> int:
        with self._lock:
            return int(self._db.execute("PRAGMA user_version").fetchone()[0])

    def _one(self, sql: str, args: Iterable[Any], what: str) -> sqlite3.Row:
        with self._lock:
            row = self._db.execute(sql, tuple(args)).fetchone()
        if row is None:
            raise NotFound(f"{what} not found")
        return row

    # ---- subjects --------------------------------------------------------------------

    def create_subject(self, name: str, notes: str = "") -> Subject:
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO subjects (name, notes, created_at) VALUES (?, ?, ?)",
                (name.strip(), notes, _now()),
            )
            sid = int(cur.lastrowid or 0)
        return self.get_subject(sid)

    def get_subject(self, subject_id: int) -> Subject:
        row = self._one("SELECT * FROM subjects WHERE id=?", (subject_id,), f"subject {subject_id}")
        return Subject(**dict(row))

    def list_subjects(self) -> list[Subject]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM subjects ORDER BY name, id").fetchall()
        return [Subject(**dict(r)) for r in rows]

    # ---- presets ---------------------------------------------------------------------

    @staticmethod
    def validate_preset_params(
        params: dict[str, Any], in_effect: Params | None = None
    ) -> dict[str, dict[str, Any]]:
        """Complete, validated tunable keys from a (partial) nested dict; keys not given
        take their defaults.

        A restart-only key (control.rate_hz, ...) is accepted only with the value the
        controller runs with (`in_effect`, default: the defaults), and is not stored: a
        preset that could never be applied is refused now rather than when applied.
        Raises ConfigError (nothing stored) for unknown sections/keys or bad values.
        """
        extra = set(params) - set(TUNABLE_SECTIONS)
        if extra:
            raise ConfigError(
                f"{', '.join(sorted(extra))}: not part of a preset "
                f"(presets hold {', '.join(TUNABLE_SECTIONS)})"
            )
        running = in_effect or Params()
        pinned: dict[str, dict[str, Any]] = {}
        for section, key in sorted(RESTART_KEYS):
            value = getattr(getattr(running, section), key)
            body = params.get(section)
            if isinstance(body, dict) and key in body and body[key] != value:
                raise ConfigError(
                    f"{section}.{key}: a preset cannot hold it (it changes only at a restart "
                    f"of the controller, which runs with {value!r})"
                )
            pinned.setdefault(section, {})[key] = value
        # the defaults, with the restart-only keys of the running controller, then params
        base = apply_patch(Params(), pinned)
        return without_restart_keys(apply_patch(base, params).model_dump())

    def create_preset(
        self,
        subject_id: int,
        name: str,
        params: dict[str, Any],
        notes: str = "",
        in_effect: Params | None = None,
    ) -> Preset:
        clean = self.validate_preset_params(params, in_effect)
        self.get_subject(subject_id)
        now = _now()
        try:
            with self._tx() as db:
                cur = db.execute(
                    "INSERT INTO presets (subject_id, name, notes, params, created_at,"
                    " updated_at) VALUES (?, ?, ?, ?, ?, ?)",
                    (subject_id, name.strip(), notes, _json(clean), now, now),
                )
                pid = int(cur.lastrowid or 0)
        except sqlite3.IntegrityError:
            raise Conflict(
                f"subject {subject_id} already has a preset named {name.strip()!r}"
            ) from None
        return self.get_preset(pid)

    @staticmethod
    def _preset(row: sqlite3.Row) -> Preset:
        data = dict(row)
        data["params"] = json.loads(data["params"])
        return Preset(**data)

    def get_preset(self, preset_id: int) -> Preset:
        row = self._one("SELECT * FROM presets WHERE id=?", (preset_id,), f"preset {preset_id}")
        return self._preset(row)

    def list_presets(self, subject_id: int) -> list[Preset]:
        self.get_subject(subject_id)
        with self._lock:
            rows = self._db.execute(
                "SELECT * FROM presets WHERE subject_id=? ORDER BY name, id", (subject_id,)
            ).fetchall()
        return [self._preset(r) for r in rows]

    def delete_preset(self, preset_id: int) -> None:
        with self._tx() as db:
            cur = db.execute("DELETE FROM presets WHERE id=?", (preset_id,))
            if cur.rowcount == 0:
                raise NotFound(f"preset {preset_id} not found")

    def export_preset_toml(self, preset_id: int) -> str:
        """A TOML file: a [preset] table (name, notes, subject) and the parameter sections.

        Without its [preset] table the file is also a valid `--config`.
        """
        preset = self.get_preset(preset_id)
        subject = self.get_subject(preset.subject_id)
        doc: dict[str, Any] = {
            "preset": {"name": preset.name, "notes": preset.notes, "subject": subject.name},
            **preset.params,
        }
        return tomli_w.dumps(doc)

    def import_preset_toml(
        self,
        subject_id: int,
        text: str,
        name: str | None = None,
        in_effect: Params | None = None,
    ) -> Preset:
        """A preset from a TOML file, validated by the same strict models as the API's
        JSON: a string is not a number, unknown keys and over-long notes are errors."""
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"invalid TOML: {exc}") from None
        except RecursionError:  # tomllib recurses once per level of nesting
            raise ConfigError("invalid TOML: nested too deeply") from None
        try:
            preset_file = PresetFile.model_validate(doc)
        except ValidationError as exc:
            raise ConfigError(format_validation_error(exc)) from None
        meta = preset_file.preset  # type: ignore[attr-defined]
        preset_name = name or (None if meta is None else meta.name)
        if not preset_name:
            raise ConfigError('the preset needs a name ([preset] name = ... or "name")')
        params = preset_file.model_dump(exclude_unset=True, exclude={"preset"})
        notes = "" if meta is None else meta.notes
        return self.create_preset(subject_id, preset_name, params, notes, in_effect)

    # ---- trials ----------------------------------------------------------------------

    def create_trial(
        self, subject_id: int | None, preset_id: int | None, notes: str = ""
    ) -> Recording:
        if subject_id is not None:
            self.get_subject(subject_id)
        if preset_id is not None:
            self.get_preset(preset_id)
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO trials (subject_id, preset_id, notes, status, started_at)"
                " VALUES (?, ?, ?, 'recording', ?)",
                (subject_id, preset_id, notes, _now()),
            )
            tid = int(cur.lastrowid or 0)
        return self.get_trial(tid)

    def set_trial_files(self, trial_id: int, files: RecordingFiles) -> Recording:
        with self._tx() as db:
            cur = db.execute(
                "UPDATE trials SET files=? WHERE id=?",
                (_json(files.model_dump(exclude_none=True)), trial_id),
            )
            if cur.rowcount == 0:
                raise NotFound(f"recording {trial_id} not found")
        return self.get_trial(trial_id)

    def finish_trial(
        self,
        trial_id: int,
        files: RecordingFiles,
        summary: Summary | None,
        status: TrialEnd = "done",
        reason: str | None = None,
    ) -> Recording:
        """Close a trial: 'done', or 'error' / 'interrupted' with the reason."""
        with self._tx() as db:
            cur = db.execute(
                "UPDATE trials SET status=?, reason=?, stopped_at=?, files=?, summary=? WHERE id=?",
                (
                    status,
                    reason,
                    _now(),
                    _json(files.model_dump(exclude_none=True)),
                    None if summary is None else summary.model_dump_json(),
                    trial_id,
                ),
            )
            if cur.rowcount == 0:
                raise NotFound(f"recording {trial_id} not found")
        return self.get_trial(trial_id)

    def set_trial_summary(self, trial_id: int, summary: Summary) -> Recording:
        """The summary of a trial that has none yet (one cut short by a kill)."""
        with self._tx() as db:
            cur = db.execute(
                "UPDATE trials SET summary=? WHERE id=?", (summary.model_dump_json(), trial_id)
            )
            if cur.rowcount == 0:
                raise NotFound(f"recording {trial_id} not found")
        return self.get_trial(trial_id)

    def delete_trial_row(self, trial_id: int) -> None:
        """Undo create_trial when the recorder refused to start (nothing was written)."""
        with self._tx() as db:
            db.execute("DELETE FROM trials WHERE id=? AND status='recording'", (trial_id,))

    @staticmethod
    def _trial(row: sqlite3.Row) -> Recording:
        data = dict(row)
        data["files"] = RecordingFiles(**json.loads(data["files"] or "{}"))
        data["summary"] = None if data["summary"] is None else json.loads(data["summary"])
        return Recording(**data)

    def get_trial(self, trial_id: int) -> Recording:
        row = self._one("SELECT * FROM trials WHERE id=?", (trial_id,), f"recording {trial_id}")
        return self._trial(row)

    def list_trials(self, subject_id: int | None = None) -> list[Recording]:
        with self._lock:
            if subject_id is None:
                rows = self._db.execute("SELECT * FROM trials ORDER BY id DESC").fetchall()
            else:
                rows = self._db.execute(
                    "SELECT * FROM trials WHERE subject_id=? ORDER BY id DESC", (subject_id,)
                ).fetchall()
        return [self._trial(r) for r in rows]

    # ---- audit log -------------------------------------------------------------------

    def add_changes(
        self, changes: Iterable[ParamChange], trials: Mapping[str, int] | None = None
    ) -> int:
        """Store changes; `trials`: trial ids by recording file name (ParamChange.recording)."""
        by_file = trials or {}
        rows = [
            (c.t, c.wall, c.key, _json_safe(c.old), _json_safe(c.new), c.source,
             by_file.get(c.recording) if c.recording is not None else None)
            for c in changes
        ]  # fmt: skip
        if not rows:
            return 0
        with self._tx() as db:
            db.executemany(
                "INSERT INTO audit (t, wall, key, old, new, source, trial_id)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
        return len(rows)

    def list_changes(self, limit: int = 200, trial_id: int | None = None) -> list[dict[str, Any]]:
        with self._lock:
            if trial_id is None:
                rows = self._db.execute(
                    "SELECT * FROM audit ORDER BY id DESC LIMIT ?", (limit,)
                ).fetchall()
            else:
                rows = self._db.execute(
                    "SELECT * FROM audit WHERE trial_id=? ORDER BY id DESC LIMIT ?",
                    (trial_id, limit),
                ).fetchall()
        out = []
        for r in rows:
            d = dict(r)
            d["old"] = json.loads(d["old"]) if d["old"] is not None else None
            d["new"] = json.loads(d["new"]) if d["new"] is not None else None
            d["recording_id"] = d.pop("trial_id")
            out.append(d)
        return out


def _json_safe(value: Any) -> str:
    """JSON text of an audit value; anything JSON cannot hold becomes its repr."""
    try:
        return _json(value)
    except (TypeError, ValueError):
        return _json(repr(value))
