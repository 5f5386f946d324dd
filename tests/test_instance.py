"""The data folder's lock: one server per folder, and whether the last one stopped cleanly."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.instance import LOCK_FILE, DataDirInUse, InstanceLock


def test_a_new_folder_is_a_first_start_and_a_clean_stop_says_so(tmp_path: Path) -> None:
    lock = InstanceLock(tmp_path / "data")
    lock.acquire()
    assert not lock.crashed
    assert (tmp_path / "data" / LOCK_FILE).read_text().startswith("running pid ")
    with pytest.raises(DataDirInUse, match="in use by another exoassist serve"):
        InstanceLock(tmp_path / "data").acquire()
    lock.release()
    # the shorter word over the longer text, cut to its length
    assert (tmp_path / "data" / LOCK_FILE).read_text() == "stopped\n"
    again = InstanceLock(tmp_path / "data")
    again.acquire()
    assert not again.crashed
    again.release()


@pytest.mark.parametrize("left", ["", "running pid 4242\n", "runn", "\x00\x00\x00"])
def test_anything_but_a_clean_stop_is_a_crash(tmp_path: Path, left: str) -> None:
    # "": a server killed between the truncation of the file and its write (or a power
    # cut then) left it empty, which read as a first start: assistance came up on
    (tmp_path / LOCK_FILE).write_text(left)
    lock = InstanceLock(tmp_path)
    lock.acquire()
    assert lock.crashed
    lock.release()
