"""The loop's command mailbox and its change log.

Other threads hand the control loop their requests through a `Mailbox`: a command
waits in a queue until the cycling thread takes it between two cycles (so a patch lands
whole, never mid-cycle) and its caller waits for the outcome. Called from the cycling
thread itself, or while nothing cycles, a command runs at once. Every change the loop
makes is appended to the `ChangeLog` with its source; readers take what is new with a
cursor (`since`), so a read costs what changed, not the log's size, and the memory it
holds is bounded (the database's audit table is the record).
"""

from __future__ import annotations

import collections
import itertools
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from controller.interface import ParamChange

CHANGE_LOG_MAX = 4096  # changes kept in memory for since(); the audit table keeps all
APPLY_TIMEOUT_S = 2.0  # how long a caller waits for the loop to take its command


class Command:
    """One request to the loop: `kind`, its argument, who asked; `arg` carries the
    result back, `error` what went wrong."""

    __slots__ = ("_claim", "arg", "done", "error", "kind", "source")

    def __init__(self, kind: str, arg: Any, source: str) -> None:
        self.kind = kind
        self.arg = arg
        self.source = source
        self.done = threading.Event()
        self.error: BaseException | None = None
        # taken by the loop (to run it) or by a caller that gave up (so that it never
        # runs), whichever comes first: a recording whose files the caller closed
        # again, or an enable it reported as failed, must not start afterwards
        self._claim = threading.Lock()

    def claim(self) -> bool:
        """True for the one party (loop or caller) that gets this command."""
        return self._claim.acquire(blocking=False)


class Mailbox:
    """Commands from any thread, executed by `execute` in the cycling thread."""

    def __init__(self, execute: Callable[[Command], bool]) -> None:
        # runs one command, setting cmd.arg / cmd.error; True if it blocked (SDO traffic)
        self._execute = execute
        self._queue: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.cycling_thread: threading.Thread | None = None  # None: nothing cycles

    def submit(self, kind: str, arg: Any, source: str) -> Command:
        """Run a command between two cycles (or now, if nothing cycles or the caller is
        the cycling thread); raise what it raised. TimeoutError if the loop stalls: the
        command then never runs (not later, when the loop catches up)."""
        cmd = Command(kind, arg, source)
        cycling = self.cycling_thread
        if cycling is not None and threading.current_thread() is not cycling:
            self._queue.put(cmd)
            if not cmd.done.wait(APPLY_TIMEOUT_S):
                if cmd.claim():  # it stays in the queue; drain() skips it
                    raise TimeoutError(f"the control loop did not take the {kind} command")
                cmd.done.wait()  # the loop took it meanwhile and is running it: its outcome
        else:
            cmd.claim()
            self.run(cmd)
        if cmd.error is not None:
            raise cmd.error
        return cmd

    def run(self, cmd: Command) -> bool:
        try:
            return self._execute(cmd)
        finally:
            cmd.done.set()

    def drain(self) -> bool:
        """Run every queued command (the cycling thread, at the top of a cycle, and once
        more when cycling ends); True if one of them blocked."""
        blocked = False
        q = self._queue
        while not q.empty():  # the cycling thread alone takes from the queue
            try:
                cmd = q.get_nowait()
            except queue.Empty:
                break
            if cmd.claim():  # else its caller timed out and was told it did not run
                blocked |= self.run(cmd)
        return blocked


class ChangeLog:
    """Every control change with its source, numbered; the newest CHANGE_LOG_MAX kept."""

    def __init__(self) -> None:
        self._log: collections.deque[ParamChange] = collections.deque(maxlen=CHANGE_LOG_MAX)
        self._seq = 0

    def append(
        self, t: float, key: str, old: Any, new: Any, source: str, recording: str | None = None
    ) -> ParamChange:
        change = ParamChange(t, time.time(), key, old, new, source, self._seq, recording)
        self._seq += 1
        self._log.append(change)
        return change

    def since(self, seq: int = 0) -> list[ParamChange]:
        """The changes numbered `seq` and later that are still in memory, oldest first."""
        log = self._log
        if not log or log[-1].seq < seq:
            return []
        skip = max(0, seq - log[0].seq)  # the numbers in the deque are consecutive
        return list(itertools.islice(log, skip, None))
