"""WS /api/stream: telemetry for every browser, read from the controller once per tick.

`StreamHub` takes the cycles since its last tick and the state once, formats one message
per decimation and sends it to every subscriber, so the control side's cost does not grow
with the number of clients; a dead control process becomes an event, not a closed socket.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from typing import Any

from fastapi import WebSocket
from starlette.websockets import WebSocketDisconnect

from app.clinic import finite
from app.security import SESSION_ENDED
from controller.interface import ControlInterface
from controller.loop_process import (
    ControlProcessError,
)

log = logging.getLogger("exoassist.stream")

STREAM_HZ = 50.0
SEND_TIMEOUT_S = 1.0  # a client that takes longer to take a message is dropped
MAX_CLIENTS = 32  # far beyond a clinic's browsers; each costs the server a send per tick


class StreamHub:
    """One reader of the telemetry for all stream clients.

    Every 1/STREAM_HZ s it takes the cycles since the last tick and the mode once,
    formats one message per distinct `every` and sends it to each subscriber: the
    cost for the control loop's process does not grow with the number of clients.

    If the control process has ended, each subscriber gets one message
    `{"event": "control_down", "reason": ...}` (and a new one gets it on arrival), then
    `{"event": "control_up"}` and telemetry again after a restart.
    """

    def __init__(
        self, control: ControlInterface, down: Callable[[], str | None] = lambda: None
    ) -> None:
        self.control = control
        self._down = down  # why the control process ended, None while it runs
        self.subscribers: dict[WebSocket, int] = {}
        self._told_down: set[WebSocket] = set()
        self._task: asyncio.Task[None] | None = None
        # each subscriber's message in flight: a client slow to take one (a stalled
        # browser tab, a script that stopped reading) misses the ticks meanwhile, the
        # others do not wait for it (sent in turn, ten such clients held every browser's
        # telemetry up for ten seconds a tick)
        self._sending: dict[WebSocket, asyncio.Task[None]] = {}

    def subscribe(self, ws: WebSocket, every: int) -> None:
        self.subscribers[ws] = every
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run())

    def unsubscribe(self, ws: WebSocket) -> None:
        self.subscribers.pop(ws, None)
        self._told_down.discard(ws)
        self._sending.pop(ws, None)

    def _post(self, ws: WebSocket, text: str) -> None:
        """Send `text` to `ws` unless it is still taking the last message (then this one
        is dropped for it alone)."""
        task = self._sending.get(ws)
        if task is None or task.done():
            self._sending[ws] = asyncio.get_running_loop().create_task(self._send(ws, text))

    def _read(self, seq: int) -> tuple[list[dict[str, Any]], int, dict[str, Any]]:
        frames, seq = self.control.telemetry(seq)
        return frames, seq, self.control.snapshot()

    async def _send(self, ws: WebSocket, text: str) -> None:
        try:
            await asyncio.wait_for(ws.send_text(text), SEND_TIMEOUT_S)
        except (TimeoutError, WebSocketDisconnect, RuntimeError, ConnectionError):
            self.unsubscribe(ws)

    async def _tell(self, clients: list[WebSocket], text: str) -> None:
        """An event every client must get: sent to all at once, waited for (at most
        SEND_TIMEOUT_S, behind any message still in flight to one)."""
        await asyncio.gather(*(self._after_last(ws, text) for ws in clients))

    async def _after_last(self, ws: WebSocket, text: str) -> None:
        task = self._sending.get(ws)
        if task is not None:
            await asyncio.wait([task])
        if ws in self.subscribers:
            await self._send(ws, text)

    async def _tell_down(self, reason: str) -> None:
        text = json.dumps({"event": "control_down", "reason": reason, "wall": time.time()})
        new = [ws for ws in self.subscribers if ws not in self._told_down]
        self._told_down.update(new)
        await self._tell(new, text)

    async def _run(self) -> None:
        period = 1.0 / STREAM_HZ
        _, seq = self.control.telemetry(1 << 62)  # start from now
        next_t = time.monotonic()
        while self.subscribers:
            reason = self._down()
            if reason is None and self._told_down:
                text = json.dumps({"event": "control_up", "wall": time.time()})
                told, self._told_down = list(self._told_down), set()
                await self._tell(told, text)
            try:
                if reason is not None:
                    raise ControlProcessError(reason)
                # in a worker thread: a status call waits for the control process
                # (behind an enable, seconds), and the event loop must keep beating
                frames, seq, snap = await asyncio.to_thread(self._read, seq)
            except ControlProcessError as exc:
                await self._tell_down(reason or str(exc))
                frames, snap = [], {}
            if snap:
                head = {"seq": seq, "wall": time.time(), "mode": snap.get("mode")}
                head["faults"] = snap.get("faults", [])
                texts: dict[int, str] = {}
                for ws, every in list(self.subscribers.items()):
                    if every not in texts:
                        picked = frames[-1::-every][::-1] if frames else []
                        texts[every] = json.dumps(
                            finite({**head, "frames": picked}), separators=(",", ":")
                        )
                    self._post(ws, texts[every])
            next_t += period
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))
            if time.monotonic() - next_t > 1.0:  # fell far behind: don't try to catch up
                next_t = time.monotonic()


async def stream(ws: WebSocket, every: int = 10) -> None:
    """Telemetry at STREAM_HZ: each message carries the cycles since the last one
    (every `every`-th of them, and always the newest), the mode and the faults.
    (Origin, Host and token were checked by TrustMiddleware before this runs.)"""
    await ws.accept()
    hub: StreamHub = ws.app.state.stream_hub
    if len(hub.subscribers) >= MAX_CLIENTS:
        await ws.close(code=1013, reason=f"the stream has {MAX_CLIENTS} clients already")
        return
    # the telemetry of subjects is not for a browser that logged out
    forget = ws.app.state.trust.close_when_session_ends(  # (its headers: case-blind)
        ws.headers, lambda: ws.close(code=1008, reason=SESSION_ENDED)
    )
    hub.subscribe(ws, max(1, min(every, 1000)))
    try:
        while True:  # nothing to read; this notices the client going away
            if (await ws.receive())["type"] == "websocket.disconnect":
                break
    except (WebSocketDisconnect, RuntimeError, ConnectionError):
        pass
    finally:
        hub.unsubscribe(ws)
        if forget is not None:
            forget()
