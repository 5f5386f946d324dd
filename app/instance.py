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

    def acquire(self) -> None:
        """Take the folder, or raise DataDirInUse naming the process that has it."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held until release()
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
        last = f.read().strip().split(" ", 1)[0]
        # anything but a clean stop's word (a kill, a write cut short) is a crash; a new
        # file is a first start
        self.crashed = last not in ("", STOPPED)
        self._file = f
        self._write(f"{RUNNING} pid {os.getpid()}")

    def release(self) -> None:
        """After a clean stop: say so, and let the folder go."""
        if self._file is None:
            return
        self._write(STOPPED)
        self._file.close()  # the lock goes with the descriptor
        self._file = None

    def _write(self, text: str) -> None:
        f = self._file
        assert f is not None
        f.seek(0)
        f.truncate()
        f.write(text + "\n")
        f.flush()
        os.fsync(f.fileno())
