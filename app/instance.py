"""One `exoassist serve` per data folder, and whether the last one ended cleanly.

Two servers on one folder would both own its trials: the second marked the first's
running trial "interrupted" while it was still recording, and started a second control
loop (on real drives, a second master on the same bus) before it failed on the port.
`InstanceLock` takes an exclusive lock on a file in the folder before anything else
opens it; the operating system releases the lock when the process ends, however it
ends (a kill included), so a stale lock never blocks a start.

The file also says whether the server that held it last stopped cleanly: it reads
"running" while one runs and "stopped" after a clean stop. Found "running" (the last
server was killed, or the machine lost power), the next start is a restart after a
crash, and comes up with assistance off, as `POST /api/control/restart` does.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import IO

log = logging.getLogger("exoassist.serve")

LOCK_FILE = "serve.lock"
# A data folder holds subjects' names and notes and their trials: this account only
PRIVATE_DIR = 0o700
PRIVATE_FILE = 0o600


def private_folder(path: Path) -> None:
    """Create `path` (and its parents) for this account only; an existing folder is
    left as its owner set it, with a warning if other accounts may read it."""
    try:
        path.mkdir(parents=True, mode=PRIVATE_DIR)
    except FileExistsError:
        mode = path.stat().st_mode & 0o777
        if mode & 0o077:
            log.warning(
                "%s can be read by other accounts of this machine (mode %03o): it holds "
                "subjects' names, notes and trials; chmod 700 it unless they need them",
                path, mode,
            )  # fmt: skip


RUNNING = "running"
STOPPED = "stopped"

try:
    import fcntl
except ImportError:  # not POSIX: no lock (the folder is the operator's to keep apart)
    fcntl = None  # type: ignore[assignment]


class DataDirInUse(RuntimeError):
    """Another server holds the folder."""


class InstanceLock:
    """The lock on `folder`, held from acquire() to release()."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / LOCK_FILE
        self._file: IO[str] | None = None
        self.crashed = False  # the last server on this folder did not stop cleanly
        self._found = ""  # what the file said when it was taken

    def acquire(self) -> None:
        """Take the folder, or raise DataDirInUse naming the process that has it."""
        private_folder(self.path.parent)
        try:  # a first start is a file created now, never one found empty
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, PRIVATE_FILE)
            created = True
        except FileExistsError:
            fd = os.open(self.path, os.O_RDWR)
            created = False
        f = os.fdopen(fd, "r+", encoding="utf-8")  # held until release()
        if fcntl is not None:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                f.seek(0)
                holder = f.read().strip()
                f.close()
                raise DataDirInUse(
                    f"the data folder {self.path.parent} is in use by another exoassist "
                    f"serve ({holder or 'starting'}); stop it first, or give --data-dir"
                ) from None
        f.seek(0)
        self._found = f.read().strip() or "(empty)"
        last = self._found.split(" ", 1)[0]
        # anything but a clean stop's word (a kill, a write cut short, an empty file) is
        # a crash; only a file this start created is a first start
        self.crashed = not created and last != STOPPED
        self._file = f
        self._write(f"{RUNNING} pid {os.getpid()}")

    @property
    def found(self) -> str:
        """What the lock file said when this start took it (`running pid N`, ...)."""
        return self._found

    def release(self) -> None:
        """After a clean stop: say so, and let the folder go."""
        self._let_go(STOPPED)

    def abandon(self) -> None:
        """After a start that failed before the server ran: let the folder go as it was
        found. A crash before it is still one for the next start (this one changed
        nothing, and may have been meant to come up with assistance off)."""
        self._let_go(self._found if self.crashed else STOPPED)

    def _let_go(self, text: str) -> None:
        if self._file is None:
            return
        self._write(text)
        self._file.close()  # the lock goes with the descriptor
        self._file = None

    def _write(self, text: str) -> None:
        """Over the old text, then cut to length: the file is never empty (a kill between
        a truncation and the write left a file that read as a first start)."""
        f = self._file
        assert f is not None
        f.seek(0)
        f.write(text + "\n")
        f.flush()
        f.truncate()
        os.fsync(f.fileno())
