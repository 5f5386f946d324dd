"""The trust rules of app/security.py at the door of the viser dashboard.

viser serves its page and its WebSocket from one `websockets` server and checks neither
Host nor Origin: any page the clinic's browser opens could connect to the dashboard on
localhost and press "Enable drives". viser offers no hook for this, but it hands
`websockets.asyncio.server.serve` a `process_request` callback that sees every request
(page and socket upgrade) before anything is served or accepted. `guarded_viser` wraps
that callback while the ViserServer starts, and only then, so that no private attribute
of viser is touched and no other server in the process is affected.

The rules: a foreign Host is refused on every request (421); a socket from another
Origin is refused (403); with a token, every request needs the session cookie that the
API's login sets (cookies are per host, not per port), a bearer header or `?token=`. A
page opened with a good `?token=` gets the cookie and a redirect to itself without the
query, so that its socket, which viser's client opens without the query, carries the
cookie and the token leaves the address bar (history, bookmarks, a screen's photo).
No log line carries a query's values: the token would be in the journal.

viser's client also takes orders from its page's URL: `?websocket=` names the server it
connects to, `?playbackPath=` a recording it fetches. A hostile page that opened the
dashboard with either would connect it to a server of its own, whose panels viser
renders as HTML, scripts included, in the dashboard's origin; from there a script
reaches the real dashboard's controls. The page takes no parameter but `token`: any
other is dropped by a redirect, and the page may connect to its own server only (CSP
connect-src 'self'). No answer may be framed (app/security.py's FRAME_HEADERS).

Every answer but a socket upgrade says `Connection: close`: the `websockets` server
closes the connection after it, and a client not told so sends its next request on that
connection and, if the request leaves before the close arrives, gets no answer at all.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import threading
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import parse_qs, urlencode, urlsplit

import websockets.asyncio.server
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

from app.security import (
    FRAME_HEADERS,
    SESSION_ENDED,
    TrustPolicy,
    excerpt,
    header_map,
    session_cookie_header,
)

log = logging.getLogger("exoassist.dashboard")

ProcessRequest = Callable[[Any, Request], Any]
MAX_MESSAGE = 256 << 10  # bytes: the largest message a dashboard client may send
PAGE_PARAMETERS = frozenset({"token"})  # the only query parameter the page is served with
# on every answer but a socket upgrade
HEADERS = {
    **FRAME_HEADERS,
    # data: for viser's own fetches of inlined assets (a wasm module, the 3D view's HDR
    # environment): a data: URL reaches no server
    "Content-Security-Policy": "frame-ancestors 'none'; connect-src 'self' data:",
}
_install_lock = threading.Lock()  # one dashboard starts at a time under the wrapper


def guard(policy: TrustPolicy, inner: ProcessRequest | None) -> ProcessRequest:
    """A `process_request` hook: the policy's answer, else `inner`'s (viser's files)."""

    async def process_request(connection: Any, request: Request) -> Response | None:
        headers = header_map(request.headers.raw_items())
        socket = headers.get("upgrade", "").lower() == "websocket"
        url = urlsplit(request.path)
        parameters = parse_qs(url.query, keep_blank_values=True)
        query = parameters.get("token", [None])[0]
        shown = excerpt(url.path, 80)  # never the query: it may hold the token
        if not socket and parameters.keys() - PAGE_PARAMETERS:
            # ?websocket=, ?playbackPath=, or anything else viser may read: not served
            names = ", ".join(sorted(parameters.keys() - PAGE_PARAMETERS))
            log.warning("dashboard: dropped the parameters %s of %s", excerpt(names, 80), shown)
            clean = _own_path(url.path)
            clean += f"?{urlencode({'token': query})}" if query is not None else ""
            return _closing(
                Response(303, "See Other", Headers({"Location": clean, "Content-Length": "0"}))
            )
        refusal = policy.check("GET", "/dashboard", headers, query, socket=socket)
        if refusal is not None:
            log.warning(
                "dashboard refused %s: %d %s",
                "a socket" if socket else shown,
                refusal.status,
                refusal.message,
            )
            return _closing(
                Response(
                    refusal.status,
                    http.HTTPStatus(refusal.status).phrase,
                    Headers({"Content-Type": "text/plain; charset=utf-8", **refusal.headers}),
                    refusal.message.encode(),
                )
            )
        if not socket and policy.token_matches(query):
            # (a good ?token= only: with a session cookie any value passed the check)
            # the token served its purpose: the cookie from now on, and a URL without it
            cookie = session_cookie_header(policy.sessions.new())
            return _closing(
                Response(303, "See Other", Headers({
                    "Location": _own_path(url.path), "Content-Length": "0", "Set-Cookie": cookie,
                }))
            )  # fmt: skip
        if socket:
            _close_at_logout(policy, headers, connection)
        response = None
        if inner is not None:
            response = inner(connection, request)
            if hasattr(response, "__await__"):
                response = await response
        if response is None:
            return None  # a socket upgrade: websockets answers (101, or a refusal of its own)
        return _closing(response)

    return process_request


_WATCHES: set[asyncio.Task[None]] = set()  # the sockets watched for their session's end


def _close_at_logout(policy: TrustPolicy, headers: dict[str, str], connection: Any) -> None:
    """A socket let in by a session is closed when the session ends (a logout): an open
    dashboard kept every control of the device after its browser logged out."""
    forget = policy.close_when_session_ends(headers, lambda: connection.close(1008, SESSION_ENDED))
    if forget is None:
        return

    async def forget_when_closed() -> None:
        with contextlib.suppress(Exception):
            await connection.wait_closed()
        forget()

    task = asyncio.get_running_loop().create_task(forget_when_closed())
    _WATCHES.add(task)  # a task only the loop refers to may be collected mid-way
    task.add_done_callback(_WATCHES.discard)


def _own_path(path: str) -> str:
    """`path` as a redirect's Location on this server: `//host` and `/\\host` name
    another one (a browser reads a backslash as a slash)."""
    return "/" if not path.startswith("/") or path[1:2] in ("/", "\\") else path


def _closing(response: Response) -> Response:
    """`response` saying what the server does after it (close the connection) and what
    a browser may do with it (HEADERS)."""
    if "Connection" not in response.headers:
        response.headers["Connection"] = "close"
    for name, value in HEADERS.items():
        if name in response.headers:
            del response.headers[name]
        response.headers[name] = value
    return response


@contextlib.contextmanager
def guarded_viser(policy: TrustPolicy) -> Iterator[None]:
    """While this block runs, every `websockets.asyncio.server.serve` call (viser's, as a
    ViserServer is constructed: it returns once its server listens) gets the guard."""
    original = websockets.asyncio.server.serve

    def serve(*args: Any, **kwargs: Any) -> Any:
        kwargs["process_request"] = guard(policy, kwargs.get("process_request"))
        # viser takes messages up to 50 MiB; one of 5 MB (empty arrays) held the web
        # side's interpreter past the control side's watchdog. A GUI update is a few
        # hundred bytes
        kwargs["max_size"] = min(kwargs.get("max_size") or MAX_MESSAGE, MAX_MESSAGE)
        return original(*args, **kwargs)

    with _install_lock:
        websockets.asyncio.server.serve = serve  # type: ignore[assignment,misc]
        try:
            yield
        finally:
            websockets.asyncio.server.serve = original  # type: ignore[misc]
