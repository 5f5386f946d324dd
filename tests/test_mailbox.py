"""The loop's mailbox: a command whose caller gave up (TimeoutError) never runs later."""

from __future__ import annotations

import threading
import time

import pytest

from controller import mailbox
from controller.mailbox import Command, Mailbox


def _stalled_loop() -> tuple[Mailbox, list[str], threading.Event, threading.Thread]:
    """A mailbox whose cycling thread exists but does not drain until told to."""
    ran: list[str] = []

    def execute(cmd: Command) -> bool:
        ran.append(cmd.kind)
        cmd.arg = f"{cmd.kind} done"
        return False

    box = Mailbox(execute)
    go = threading.Event()

    def loop() -> None:
        go.wait(10)
        box.drain()

    thread = threading.Thread(target=loop)
    box.cycling_thread = thread
    thread.start()
    return box, ran, go, thread


def test_a_command_that_timed_out_is_not_run_when_the_loop_catches_up(monkeypatch) -> None:
    monkeypatch.setattr(mailbox, "APPLY_TIMEOUT_S", 0.05)
    box, ran, go, thread = _stalled_loop()
    # a "record" whose caller then closes the files it opened for it
    with pytest.raises(TimeoutError, match="did not take the record command"):
        box.submit("record", None, "api")
    go.set()  # the loop catches up and drains what was queued
    thread.join(10)
    assert ran == []  # not attached after the caller was told it failed


def test_a_command_the_loop_took_at_the_timeout_gives_its_outcome(monkeypatch) -> None:
    monkeypatch.setattr(mailbox, "APPLY_TIMEOUT_S", 0.05)
    release = threading.Event()

    def execute(cmd: Command) -> bool:
        release.wait(10)  # runs past the caller's timeout (an enable's SDO traffic)
        cmd.arg = "enabled"
        return True

    box = Mailbox(execute)
    taken = threading.Event()

    def loop() -> None:
        while box._queue.empty():
            time.sleep(0.001)
        taken.set()
        box.drain()

    thread = threading.Thread(target=loop)
    box.cycling_thread = thread
    thread.start()
    timer = threading.Timer(0.3, release.set)
    timer.start()
    try:
        # the loop claimed it before the caller gave up: the caller waits for its outcome
        assert box.submit("enable", None, "api").arg == "enabled"
    finally:
        timer.cancel()
        release.set()
        thread.join(10)
    assert taken.is_set()


def test_outside_a_cycling_thread_a_command_runs_at_once() -> None:
    ran: list[str] = []
    box = Mailbox(lambda cmd: bool(ran.append(cmd.kind)))
    box.submit("params", None, "api")
    assert ran == ["params"]
    box.cycling_thread = threading.current_thread()  # the loop itself: at once too
    box.submit("reset", None, "api")
    assert ran == ["params", "reset"]
