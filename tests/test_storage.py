"""app/storage.py: subjects, presets, trials and the audit log in SQLite."""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
import tomllib
from pathlib import Path

import pytest

from app.models import RecordingFiles
from app.storage import DB_NAME, SCHEMA_VERSION, Conflict, NotFound, Store
from controller.config import RESTART_KEYS, TUNABLE_SECTIONS, ConfigError, Params, load_params
from controller.interface import ParamChange

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def store(tmp_path: Path) -> Store:
    s = Store(tmp_path)
    yield s
    s.close()


def test_schema_is_versioned_and_durable(store: Store) -> None:
    assert store.schema_version == SCHEMA_VERSION >= 1
    db = sqlite3.connect(store.path)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    assert {"subjects", "presets", "trials", "audit"} <= tables
    db.close()


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    Store(tmp_path).close()
    db = sqlite3.connect(tmp_path / DB_NAME)
    db.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    db.commit()
    db.close()
    with pytest.raises(RuntimeError, match="newer"):
        Store(tmp_path)


def test_subjects_and_presets_survive_reopening(tmp_path: Path) -> None:
    s = Store(tmp_path)
    alice = s.create_subject("  Alice ", "left hemiparesis")
    preset = s.create_preset(alice.id, "slow", {"assistance": {"k_a": 1.25}}, notes="first")
    s.close()

    s = Store(tmp_path)
    assert [x.name for x in s.list_subjects()] == ["Alice"]
    got = s.get_preset(preset.id)
    assert got.name == "slow" and got.notes == "first" and got.subject_id == alice.id
    # the stored parameters are every tunable key: the patch on top of defaults, without
    # the keys that change only at a restart (a preset holding them could not be applied)
    assert set(got.params) == set(TUNABLE_SECTIONS)
    assert got.params["assistance"]["k_a"] == 1.25
    assert got.params["assistance"]["horizon"] == Params().assistance.horizon
    oscillator = Params().oscillator.model_dump()
    for section, key in RESTART_KEYS:
        if section == "oscillator":
            del oscillator[key]  # n
    assert got.params["oscillator"] == oscillator
    assert "rate_hz" not in got.params["control"]
    s.close()


@pytest.mark.parametrize(
    "bad",
    [
        {"assistance": {"k_a": math.nan}},
        {"assistance": {"k_a": -1.0}},
        {"assistance": {"unknown": 1}},
        {"hardware": {"kind": "can"}},
        {"oscillator": {"omega_min": 9.0, "omega_max": 2.0}},
    ],
)
def test_bad_preset_params_store_nothing(store: Store, bad: dict) -> None:
    sid = store.create_subject("Bob").id
    with pytest.raises(ConfigError):
        store.create_preset(sid, "bad", bad)
    assert store.list_presets(sid) == []


def test_preset_names_unique_per_subject_and_unknown_ids(store: Store) -> None:
    a = store.create_subject("A").id
    b = store.create_subject("B").id
    store.create_preset(a, "walk", {})
    store.create_preset(b, "walk", {})  # another subject may reuse the name
    with pytest.raises(Conflict):
        store.create_preset(a, "walk", {"assistance": {"k_a": 2.0}})
    assert len(store.list_presets(a)) == 1
    with pytest.raises(NotFound):
        store.create_preset(999, "x", {})
    with pytest.raises(NotFound):
        store.get_preset(999)
    with pytest.raises(NotFound):
        store.delete_preset(999)
    with pytest.raises(NotFound):
        store.list_presets(999)


def test_delete_preset(store: Store) -> None:
    sid = store.create_subject("C").id
    p = store.create_preset(sid, "x", {})
    store.delete_preset(p.id)
    with pytest.raises(NotFound):
        store.get_preset(p.id)


def test_toml_export_import_round_trip(store: Store, tmp_path: Path) -> None:
    sid = store.create_subject("Dana").id
    p = store.create_preset(sid, "fast", {"assistance": {"k_a": 2.5, "horizon": 0.15}}, "n")
    text = store.export_preset_toml(p.id)
    doc = tomllib.loads(text)
    assert doc["preset"] == {"name": "fast", "notes": "n", "subject": "Dana"}
    # without its [preset] table the export is a valid config file
    del doc["preset"]
    cfg = tmp_path / "as_config.toml"
    import tomli_w

    cfg.write_text(tomli_w.dumps(doc))
    assert load_params(cfg).assistance.k_a == 2.5

    other = store.create_subject("Eve").id
    q = store.import_preset_toml(other, text)
    assert q.params == p.params and q.name == "fast" and q.subject_id == other
    with pytest.raises(ConfigError):
        store.import_preset_toml(other, "[assistance]\nk_a = nan\n", name="bad")
    with pytest.raises(ConfigError):
        store.import_preset_toml(other, "not = [toml", name="bad")
    with pytest.raises(ConfigError):
        store.import_preset_toml(other, "[assistance]\nk_a = 1.0\n")  # no name
    assert [x.name for x in store.list_presets(other)] == ["fast"]


def test_trials_lifecycle_and_interrupted_on_reopen(tmp_path: Path) -> None:
    s = Store(tmp_path)
    sid = s.create_subject("F").id
    t1 = s.create_trial(sid, None, "baseline")
    assert t1.status == "recording" and t1.stopped_at is None
    files = RecordingFiles(csv=str(tmp_path / "a.csv"))
    done = s.finish_trial(t1.id, files, None)
    assert done.status == "done" and done.stopped_at is not None
    assert done.files.csv == files.csv
    t2 = s.create_trial(None, None)
    s.close()
    s = Store(tmp_path)  # as after a kill during trial 2
    assert s.get_trial(t2.id).status == "interrupted"
    assert s.get_trial(t1.id).status == "done"
    assert [t.id for t in s.list_trials()] == [t2.id, t1.id]
    assert [t.id for t in s.list_trials(sid)] == [t1.id]
    with pytest.raises(NotFound):
        s.create_trial(12345, None)
    s.close()


def test_audit_log(store: Store) -> None:
    changes = [
        ParamChange(1.0, 100.0, "assistance.k_a", 0.7, 0.9, "api"),
        ParamChange(2.0, 101.0, "assistance.left", True, False, "gui"),
        ParamChange(3.0, 102.0, "estop", None, None, "gui"),
    ]
    assert store.add_changes(changes) == 3
    got = store.list_changes()
    assert [c["key"] for c in got] == ["estop", "assistance.left", "assistance.k_a"]
    assert got[2]["old"] == 0.7 and got[2]["new"] == 0.9 and got[2]["source"] == "api"
    assert got[1]["new"] is False


_WRITER = textwrap.dedent(
    """
    import sys
    from app.storage import Store
    s = Store(sys.argv[1])
    sid = s.create_subject("K").id
    k = 0
    while True:
        s.create_preset(sid, f"p{k}", {"assistance": {"k_a": (k % 100) / 10.0}})
        print(k, flush=True)
        k += 1
    """
)


def test_committed_presets_survive_sigkill(tmp_path: Path) -> None:
    """A writer saves presets as fast as it can; SIGKILL it mid-stream."""
    proc = subprocess.Popen(
        [sys.executable, "-c", _WRITER, str(tmp_path)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.stdout is not None
    acknowledged = -1
    deadline = time.monotonic() + 60
    while acknowledged < 30 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        acknowledged = int(line)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert acknowledged >= 30, "the writer did not get going"

    db = sqlite3.connect(tmp_path / DB_NAME)
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    db.close()
    s = Store(tmp_path)
    names = {p.name for p in s.list_presets(s.list_subjects()[0].id)}
    # every preset acknowledged before the kill is there, complete and valid
    assert {f"p{k}" for k in range(acknowledged + 1)} <= names
    for p in s.list_presets(s.list_subjects()[0].id):
        assert set(p.params) == set(TUNABLE_SECTIONS)
    s.close()


def test_a_version_1_database_migrates_with_its_trials_and_audit(tmp_path: Path) -> None:
    from app.storage import MIGRATIONS

    # a database as the first release wrote it: a trial, and audit rows that refer to it
    db = sqlite3.connect(tmp_path / DB_NAME)
    db.executescript(MIGRATIONS[0] + "; PRAGMA user_version = 1;")
    db.execute(
        "INSERT INTO trials (id, notes, status, started_at)"
        " VALUES (7, 'day 1', 'done', '2024-05-02T09:00:00+00:00')"
    )
    db.execute(
        "INSERT INTO audit (t, wall, key, old, new, source, trial_id)"
        " VALUES (1.0, 2.0, 'assistance.k_a', '1', '2', 'api', 7)"
    )
    db.commit()
    db.close()
    store = Store(tmp_path)
    try:
        assert store.schema_version == SCHEMA_VERSION == 2
        trial = store.get_trial(7)
        assert trial.status == "done" and trial.notes == "day 1" and trial.reason is None
        assert [c["recording_id"] for c in store.list_changes(10)] == [7]
        files = RecordingFiles(csv="x.csv")
        failed = store.finish_trial(7, files, None, "error", "recording x.csv: disk full")
        assert failed.status == "error" and failed.reason == "recording x.csv: disk full"
    finally:
        store.close()


def test_a_new_data_folder_is_this_accounts_only(tmp_path, caplog) -> None:
    # subjects' names, notes and trials: no other account of the machine reads them
    import stat

    from app.instance import InstanceLock

    folder = tmp_path / "new" / "data"
    lock = InstanceLock(folder)
    lock.acquire()
    try:
        store = Store(folder)
        store.create_subject("Ada", notes="left knee")
        mode = lambda p: stat.S_IMODE(p.stat().st_mode)  # noqa: E731
        assert mode(folder) == 0o700 and mode(folder / "recordings") == 0o700
        assert mode(store.path) == 0o600 and mode(lock.path) == 0o600
        for extra in ("-wal", "-shm"):
            side = store.path.with_name(store.path.name + extra)
            if side.exists():
                assert mode(side) == 0o600, extra
        store.close()
    finally:
        lock.release()
    # a folder someone made readable is left as it is, and said so
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    shared.chmod(0o755)
    taken = InstanceLock(shared)
    with caplog.at_level("WARNING"):
        taken.acquire()
    taken.release()
    assert stat.S_IMODE(shared.stat().st_mode) == 0o755
    assert any("can be read by other accounts" in r.getMessage() for r in caplog.records)
