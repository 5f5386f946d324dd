"""Who may reach the web side and what it accepts: the trust rules, in one place.

The device applies torque to a person, and the clinic's browser also visits other sites.
`TrustPolicy` holds the rules; `TrustMiddleware` applies them to every route, page and
the telemetry socket of the HTTP server, and app/dashboard_guard.py applies the same
policy to the viser dashboard's page and socket.

- Host (DNS rebinding): a foreign page whose name the attacker points at 127.0.0.1 is,
  to the browser, same-origin with this server. Only the bound address, `localhost`,
  127.0.0.1, ::1 and the names given with `serve --allowed-host` are served (421).
- Origin (cross-site requests): a page on another origin can send POSTs with a
  text/plain or form body, or none, without any preflight. A state-changing request
  (POST, PUT, PATCH, DELETE) whose Origin (or Referer, or Sec-Fetch-Site) says it comes
  from another origin is refused (403); so is a socket opened from another origin.
  Requests that carry none of these headers do not come from a browser (curl, scripts)
  and pass this check.
- Bodies: state-changing bodies are JSON only (415: a page cannot send JSON across
  origins without a preflight, which this server never grants), at most MAX_BODY bytes
  (413, counted before the app reads anything), nested at most MAX_JSON_DEPTH deep (422).
- Framing (clickjacking): a hostile page can load a page of this server, invisible, in
  a frame under its own button, so that the user's click lands on Enable; the frame's
  requests are same-origin and pass every check above. Every answer says it must not be
  framed (FRAME_HEADERS: X-Frame-Options, CSP frame-ancestors), here and on the dashboard.
- Token: bound beyond loopback, `serve` needs a token (`--token-file`, EXOASSIST_TOKEN,
  or `--token`), and then everything but `GET /api/health` and the login page needs it:
  `Authorization: Bearer <token>`, or the session cookie that `POST /api/login` sets for
  browsers (HttpOnly, SameSite=Strict), or on a socket `?token=`. A session is a random
  id the server keeps (`Sessions`): it lasts SESSION_S, a logout revokes it, a restart
  of serve ends them all. Browsers send a host's cookies to every port of that host, so
  whatever else serves on it receives the cookie too (docs/security.md).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import ipaddress
import logging
import os
import re
import secrets
import threading
import time
from collections.abc import Awaitable, Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, quote, urlsplit

from starlette.responses import JSONResponse, RedirectResponse, Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("exoassist.security")

TOKEN_ENV = "EXOASSIST_TOKEN"
MIN_TOKEN_LENGTH = 16
# bytes: presets and patches are a few kB, a note at most 4000 characters. Bounded this
# low, the hostile body that costs most (a maximal `[[],[],...]`, bracket-counted and
# parsed on the event loop) takes a few ms: at 1 MiB it took 0.2 s, 2-3 s on a loaded
# machine, and stalled the web side's heartbeat past the control side's watchdog
MAX_BODY = 64 << 10
MAX_JSON_DEPTH = (
    32  # a parameter patch is 3 deep; anything near Python's recursion limit is hostile
)
EXCERPT_CHARS = 120  # the most of a client's input an error message repeats
SESSION_COOKIE = "exoassist_session"
SESSION_ENDED = "the session ended (logged out)"  # why its sockets are closed (1008)
SESSION_S = 12 * 3600  # a clinic day; then the browser logs in again
MAX_SESSIONS = 64  # the oldest goes first: a login loop cannot grow the table
LOGIN_PAGE = "/static/login.html"
STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
# Reachable without the token: the health check (monitoring) and the way to log in.
# And the emergency stop: it only takes torque away, and a page whose session ended (a
# logout in another tab, 12 hours, a restart of serve) must still stop the device (the
# Origin rule still holds: no other site's page presses it).
OPEN_ROUTES = frozenset(
    {("GET", "/api/health"), ("POST", "/api/login"), ("GET", LOGIN_PAGE), ("POST", "/api/estop")}
)
# On every answer of both servers: no page is framed by another (not even by this
# server's own pages: none frames another) and no answer is sniffed into another type
FRAME_HEADERS = {
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": "frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
}
_FRAME_HEADER_ITEMS = [(k.lower().encode(), v.encode()) for k, v in FRAME_HEADERS.items()]
_HOST_NAME = re.compile(r"[a-z0-9]([a-z0-9-]*[a-z0-9])?(\.[a-z0-9]([a-z0-9-]*[a-z0-9])?)*")


def excerpt(value: Any, limit: int = EXCERPT_CHARS) -> str:
    """At most `limit` characters of `value` for an error message, encodable as UTF-8
    (a lone surrogate from a JSON escape would make the response itself fail)."""
    text = value if isinstance(value, str) else repr(value)
    if len(text) > limit:
        text = text[:limit] + f"… ({len(text)} characters)"
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


# ---- names and origins --------------------------------------------------------------


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def _normal_name(name: str) -> str | None:
    """A host name or IP literal in one spelling (lower case, IPv6 compressed, no
    brackets), or None if it is neither."""
    name = name.lower()
    try:
        return ipaddress.ip_address(name).compressed
    except ValueError:
        pass
    return name if _HOST_NAME.fullmatch(name) else None


def ipaddress_unspecified(name: str) -> bool:
    try:
        return ipaddress.ip_address(name).is_unspecified
    except ValueError:
        return False


def split_host(value: str) -> tuple[str, int | None] | None:
    """`Host` header -> (normalised name, port or None); None if malformed.

    IPv6 literals come in brackets ("[::1]:8000"); a bare "::1" is not a Host header.
    """
    value = value.strip()
    if value.startswith("["):
        close = value.find("]")
        if close < 0:
            return None
        name, rest = value[1:close], value[close + 1 :]
        try:
            if ipaddress.ip_address(name).version != 6:
                return None
        except ValueError:
            return None
        if rest and not rest.startswith(":"):
            return None
        port_text = rest[1:] if rest else None
    else:
        name, sep, port_text = value.partition(":")
        if not sep:
            port_text = None
        if ":" in (port_text or ""):
            return None
    port = None
    if port_text is not None:
        if not port_text.isdigit() or not 0 < int(port_text) < 65536:
            return None
        port = int(port_text)
    normal = _normal_name(name)
    return None if normal is None else (normal, port)


def _origin_of(url: str) -> tuple[str, str, int] | None:
    """(scheme, normalised name, port) of an Origin or Referer; None for "null" or junk."""
    try:
        parts = urlsplit(url.strip())
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return None
    name = _normal_name(parts.hostname)
    if name is None:
        return None
    return parts.scheme, name, port or (443 if parts.scheme == "https" else 80)


def _same_origin(url: str, host: tuple[str, int | None]) -> bool:
    origin = _origin_of(url)
    if origin is None:
        return False
    scheme, name, port = origin
    # behind a TLS proxy the Host has no port and the origin is https: default ports
    own_port = host[1] or (443 if scheme == "https" else 80)
    return (name, port) == (host[0], own_port)


# ---- the policy ---------------------------------------------------------------------


@dataclass(frozen=True)
class Refusal:
    """Why a request is refused: the HTTP status, a message and any extra headers."""

    status: int
    message: str
    headers: dict[str, str] = field(default_factory=dict)


class Sessions:
    """The browsers' sessions: a random id per login, valid for SESSION_S, revoked by a
    logout, all gone when serve restarts. Shared by the API and the dashboard (the
    browser sends the cookie to both ports). Kept as hashes: a lookup's timing says
    nothing of the ids. The sockets a session opened (the dashboard's, the stream)
    are told when it ends (`on_end`): a logout closes them."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._expiry: dict[bytes, float] = {}
        self._ends: dict[bytes, list[Callable[[], None]]] = {}
        self._lock = threading.Lock()  # the API's and the dashboard's threads

    @staticmethod
    def _key(sid: str) -> bytes:
        return hashlib.sha256(sid.encode("utf-8", "replace")).digest()

    def new(self) -> str:
        sid = secrets.token_urlsafe(32)
        now = self._clock()
        with self._lock:
            # the expired, then the oldest of the rest until the new one fits
            by_age = sorted(self._expiry, key=self._expiry.__getitem__)
            expired = sum(1 for k in by_age if self._expiry[k] <= now)
            ended = self._drop(by_age[: max(expired, len(by_age) - MAX_SESSIONS + 1)])
            self._expiry[self._key(sid)] = now + SESSION_S
        _call(ended)
        return sid

    def valid(self, sid: str) -> bool:
        with self._lock:
            until = self._expiry.get(self._key(sid))
        return until is not None and until > self._clock()

    def revoke(self, sid: str) -> None:
        with self._lock:
            ended = self._drop([self._key(sid)])
        _call(ended)

    def on_end(self, sid: str, callback: Callable[[], None]) -> Callable[[], None]:
        """Call `callback` (from whichever thread ends it) when session `sid` ends by
        a logout or makes room for newer ones; returns the function that forgets it (a
        socket that closed by itself)."""
        key = self._key(sid)
        with self._lock:
            self._ends.setdefault(key, []).append(callback)

        def forget() -> None:
            with self._lock:
                callbacks = self._ends.get(key, [])
                if callback in callbacks:
                    callbacks.remove(callback)
                if not callbacks:
                    self._ends.pop(key, None)

        return forget

    def _drop(self, keys: list[bytes]) -> list[Callable[[], None]]:
        """Forget the sessions `keys` (under the lock); their end callbacks."""
        ended: list[Callable[[], None]] = []
        for key in keys:
            self._expiry.pop(key, None)
            ended += self._ends.pop(key, [])
        return ended


def _call(callbacks: list[Callable[[], None]]) -> None:
    for callback in callbacks:
        try:
            callback()
        except Exception:  # one socket's trouble ends no other
            log.exception("closing a socket of an ended session")


def session_cookie_header(sid: str) -> str:
    """The Set-Cookie value of a session (the API's login, the dashboard's ?token=)."""
    return f"{SESSION_COOKIE}={sid}; HttpOnly; SameSite=Strict; Path=/; Max-Age={SESSION_S}"


@dataclass(frozen=True)
class TrustPolicy:
    """The trust rules for one server (the API's, or the dashboard's)."""

    hosts: frozenset[str] = frozenset(LOOPBACK_NAMES)
    token: str | None = None
    max_body: int = MAX_BODY
    # the port whose server has the login page, where it is another's (the dashboard's
    # refusal names it in full: on its own port the page's path is nowhere)
    login_port: int | None = None
    sessions: Sessions = field(default_factory=Sessions, compare=False)

    @classmethod
    def for_bind(
        cls,
        bound_host: str,
        allowed_hosts: Iterable[str] = (),
        token: str | None = None,
        sessions: Sessions | None = None,
    ) -> TrustPolicy:
        """Loopback names, the bound address (unless it is 0.0.0.0 or ::) and `allowed_hosts`.

        Raises ValueError for an allowed host that is not a host name or IP address.
        """
        names = set(LOOPBACK_NAMES)
        bound = _normal_name(bound_host.strip("[]"))
        # bound to every interface (0.0.0.0, ::): the names to answer to are the allowed ones
        if bound is not None and not ipaddress_unspecified(bound):
            names.add(bound)
        for raw in allowed_hosts:
            name = _normal_name(raw.strip().strip("[]"))
            if name is None:
                raise ValueError(f"--allowed-host {raw!r} is not a host name or IP address")
            names.add(name)
        return cls(hosts=frozenset(names), token=token, sessions=sessions or Sessions())

    def token_matches(self, presented: str | None) -> bool:
        return (
            self.token is not None and presented is not None and self._same(self.token, presented)
        )

    @staticmethod
    def _same(expected: str, presented: str) -> bool:
        # constant time, and a presented value that is not UTF-8 simply does not match
        return hmac.compare_digest(expected.encode(), presented.encode("utf-8", "replace"))

    def check(
        self,
        method: str,
        path: str,
        headers: Mapping[str, str],
        query_token: str | None = None,
        socket: bool = False,
    ) -> Refusal | None:
        """The Host, Origin and token rules for one request (`headers` in lower case).

        `query_token` is `?token=`; callers pass it for sockets and the dashboard's
        page only (the API's URLs end up in logs and browser history).
        """
        host = split_host(headers.get("host", ""))
        if host is None or host[0] not in self.hosts:
            presented = excerpt(headers.get("host", ""), 60)
            return Refusal(
                421,
                f"this server does not answer to the host {presented!r}: open it as "
                f"{' or '.join(sorted(self.hosts))}, or start serve with --allowed-host NAME",
            )
        if socket or method in STATE_CHANGING:
            foreign = _foreign_origin(headers, host, socket)
            if foreign is not None:
                return Refusal(403, f"refused a request from another site ({foreign})")
        needs_token = self.token is not None and (method, path) not in OPEN_ROUTES
        if needs_token and not self._authorized(headers, query_token):
            login = LOGIN_PAGE
            if self.login_port is not None:
                name = f"[{host[0]}]" if ":" in host[0] else host[0]
                login = f"http://{name}:{self.login_port}{LOGIN_PAGE} (then open this page again)"
            return Refusal(
                401,
                "this server is bound beyond loopback: send Authorization: Bearer "
                f"<token>, or log in at {login}",
                {"WWW-Authenticate": "Bearer"},
            )
        return None

    def _authorized(self, headers: Mapping[str, str], query_token: str | None) -> bool:
        scheme, _, value = headers.get("authorization", "").partition(" ")
        if scheme.lower() == "bearer" and self.token_matches(value.strip()):
            return True
        if self.session_of(headers) is not None:
            return True
        return self.token_matches(query_token)

    def session_of(self, headers: Mapping[str, str]) -> str | None:
        """The valid session id the request's cookie holds (None: no token configured,
        no cookie, or one that is not, or no longer, a session)."""
        if self.token is None:
            return None
        sid = session_cookie(headers.get("cookie", ""))
        return sid if sid is not None and self.sessions.valid(sid) else None

    def close_when_session_ends(
        self, headers: Mapping[str, str], close: Callable[[], Awaitable[object]]
    ) -> Callable[[], None] | None:
        """A socket let in by a session is closed (`close()`, on the event loop this is
        called from) when that session ends: a logout in any thread. Returns the
        function that forgets it (a socket that closed by itself); None for a socket
        let in otherwise (bearer, ?token=, no token), which is not watched."""
        sid = self.session_of(headers)
        if sid is None:
            return None
        loop = asyncio.get_running_loop()

        async def closing() -> None:
            with contextlib.suppress(Exception):  # it may be closing by itself
                await close()

        def ended() -> None:  # in the thread that ended the session
            asyncio.run_coroutine_threadsafe(closing(), loop)

        return self.sessions.on_end(sid, ended)


def _foreign_origin(
    headers: Mapping[str, str], host: tuple[str, int | None], socket: bool
) -> str | None:
    """What says the request comes from another origin, or None if nothing does."""
    origin = headers.get("origin")
    if origin is not None:
        return None if _same_origin(origin, host) else f"Origin {excerpt(origin, 80)}"
    if socket:  # browsers always send Origin on a socket: without one, not a browser
        return None
    referer = headers.get("referer")
    if referer:
        return None if _same_origin(referer, host) else f"Referer {excerpt(referer, 80)}"
    site = headers.get("sec-fetch-site")
    if site is not None and site not in ("same-origin", "none"):
        return f"Sec-Fetch-Site {excerpt(site, 20)}"
    return None


def session_cookie(header: str) -> str | None:
    """The session id in a Cookie header (the last one named so). Read pair by pair:
    another application's cookie on this host that is not RFC-clean (a space, a quote,
    a non-ASCII letter) made the whole header unreadable to http.cookies, and the login
    went round in circles."""
    if SESSION_COOKIE not in header:
        return None
    found = None
    for pair in header.split(";"):
        name, sep, value = pair.strip().partition("=")
        if sep and name == SESSION_COOKIE:
            found = value.strip().strip('"')
    return found


def header_map(pairs: Iterable[tuple[str, str]]) -> dict[str, str]:
    """Headers by lower-case name; a repeated header's values joined with ", " (so a
    second Host or Origin makes the value malformed rather than silently picked)."""
    out: dict[str, str] = {}
    for name, value in pairs:
        key = name.lower()
        out[key] = f"{out[key]}, {value}" if key in out else value
    return out


# ---- the token ----------------------------------------------------------------------


def resolve_token(
    hosts: str | Iterable[str], flag: str | None = None, token_file: str | Path | None = None
) -> str | None:
    """The token the web side will require, or None on loopback without one.

    From `--token-file` (first line), else `--token`, else EXOASSIST_TOKEN. Raises
    ValueError when a server bound beyond loopback has no token, or the token is too
    short to be worth anything, or the file cannot be read.
    """
    token: str | None = None
    if token_file is not None:
        try:
            lines = Path(token_file).read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"--token-file {token_file}: {exc}") from None
        token = lines[0].strip() if lines else ""
        if not token:
            raise ValueError(f"--token-file {token_file}: the file is empty")
    token = token or flag or os.environ.get(TOKEN_ENV) or None
    if token is not None and len(token) < MIN_TOKEN_LENGTH:
        raise ValueError(f"the API token must be at least {MIN_TOKEN_LENGTH} characters")
    open_hosts = [h for h in ([hosts] if isinstance(hosts, str) else hosts) if not is_loopback(h)]
    if token is None and open_hosts:
        raise ValueError(
            f"binding to {', '.join(open_hosts)} needs a token: pass --token-file PATH or set "
            f"{TOKEN_ENV} (for example: {secrets.token_urlsafe(24)})"
        )
    return token


# ---- the middleware -----------------------------------------------------------------


# the loggers of the servers that name a request's target: uvicorn logs each socket it
# accepts or refuses with its path and query ('"WebSocket /api/stream?token=..."'), at
# info, which `serve -v` shows; viser's websockets server names rejected requests
REQUEST_LOGGERS = ("uvicorn.error", "uvicorn.access", "websockets.server", "websockets")
_QUERY = re.compile(r"\?[^\s\"'=?]*=[^\s\"']*")  # "?key=value&...", up to a space or quote


class QueryRedaction(logging.Filter):
    """Drops every query from a log record's message and arguments: a socket's
    `?token=` must not land in a log (a log file is read by more people than the token
    is given to)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = _QUERY.sub("?…", record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(
                _QUERY.sub("?…", a) if isinstance(a, str) else a for a in record.args
            )
        return True


def redact_queries_in_logs() -> None:
    """Installs QueryRedaction on the servers' loggers (once: after uvicorn configured
    its logging, which does not remove it)."""
    for name in REQUEST_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, QueryRedaction) for f in logger.filters):
            logger.addFilter(QueryRedaction())


def _query_token(scope: Scope) -> str | None:
    values = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token")
    return values[0] if values else None


def _json_depth_exceeds(body: bytes, limit: int) -> bool:
    # Counting brackets is a bound on the depth that costs next to nothing; only a body
    # with many of them is parsed here, so that Python's parser cannot hit its
    # recursion limit later (a RecursionError is a 500).
    if body.count(b"[") + body.count(b"{") <= limit:
        return False
    depth = deepest = 0
    in_string = escaped = False
    for byte in body:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # quote
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):
            depth += 1
            deepest = max(deepest, depth)
            if deepest > limit:
                return True
        elif byte in (0x5D, 0x7D):
            depth -= 1
    return False


class TrustMiddleware:
    """ASGI middleware: the policy's rules, then the body rules, before the app sees
    anything. A refused request never reaches a route."""

    def __init__(self, app: ASGIApp, policy: TrustPolicy) -> None:
        self.app = app
        self.policy = policy

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        socket = scope["type"] == "websocket"
        if not socket:
            send = _unframeable(send)
        headers = header_map(
            (k.decode("latin-1"), v.decode("latin-1")) for k, v in scope["headers"]
        )
        method = "GET" if socket else scope["method"]
        refusal = self.policy.check(
            method, scope["path"], headers, _query_token(scope) if socket else None, socket
        )
        if refusal is None and not socket:
            refusal, body = await self._read_body(method, headers, receive)
            if refusal is None:
                await self.app(scope, _replay(body, receive), send)
                return
        if refusal is None:
            await self.app(scope, receive, send)
            return
        log.warning(
            "refused %s %s: %d %s", method, excerpt(scope["path"], 80), refusal.status,
            refusal.message,
        )  # fmt: skip
        if socket:
            # closing before accepting: the server answers the upgrade with HTTP 403
            await send({"type": "websocket.close", "code": 1008, "reason": refusal.message[:120]})
            return
        await _refusal_response(refusal, method, scope, headers)(scope, receive, send)

    async def _read_body(
        self, method: str, headers: Mapping[str, str], receive: Receive
    ) -> tuple[Refusal | None, bytes]:
        limit = self.policy.max_body
        too_big = Refusal(413, f"the request body is larger than {limit} bytes")
        length = headers.get("content-length")
        if length is not None:
            if not length.strip().isdigit():
                return Refusal(400, "malformed Content-Length"), b""
            if int(length) > limit:
                return too_big, b""
        media = headers.get("content-type", "").partition(";")[0].strip().lower()
        changing = method in STATE_CHANGING
        if changing and media and media != "application/json":
            return Refusal(415, f"send JSON (Content-Type: application/json), not {media}"), b""
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:  # a chunked body has no Content-Length: count it
                return too_big, b""
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if changing and body and not media:
            return Refusal(415, "send JSON (Content-Type: application/json)"), b""
        if body and media == "application/json" and _json_depth_exceeds(body, MAX_JSON_DEPTH):
            return Refusal(422, f"the JSON is nested more than {MAX_JSON_DEPTH} deep"), b""
        return None, body


def _unframeable(send: Send) -> Send:
    """`send` with FRAME_HEADERS added to the response's headers (the app's answers and
    the refusals alike)."""

    async def secured(message: Message) -> None:
        if message["type"] == "http.response.start":
            headers = list(message.get("headers", []))
            present = {k.lower() for k, _ in headers}
            headers += [(k, v) for k, v in _FRAME_HEADER_ITEMS if k not in present]
            message = {**message, "headers": headers}
        await send(message)

    return secured


def _replay(body: bytes, receive: Receive) -> Receive:
    """The body read by the middleware, then whatever the server sends next (disconnect)."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


def _refusal_response(
    refusal: Refusal, method: str, scope: Scope, headers: Mapping[str, str]
) -> Response:
    wants_page = method == "GET" and "text/html" in headers.get("accept", "")
    if refusal.status == 401 and wants_page and not scope["path"].startswith("/api/"):
        # a browser opening a page: to the login page, and back here afterwards
        query = scope.get("query_string", b"").decode("latin-1")
        target = scope["path"] + (f"?{query}" if query else "")
        return RedirectResponse(f"{LOGIN_PAGE}?next={quote(target, safe='')}", status_code=303)
    return JSONResponse({"detail": refusal.message}, refusal.status, headers=refusal.headers)


def openapi_with_bearer(schema: dict[str, Any]) -> dict[str, Any]:
    """`schema` with the bearer scheme declared for every operation but the open ones,
    so that /docs offers "Authorize"."""
    schema.setdefault("components", {}).setdefault("securitySchemes", {})["bearer"] = {
        "type": "http",
        "scheme": "bearer",
        "description": "the token of `serve --token-file` (needed beyond loopback)",
    }
    for path, operations in schema.get("paths", {}).items():
        for method, operation in operations.items():
            if (method.upper(), path) in OPEN_ROUTES:
                operation["security"] = []
            else:
                operation["security"] = [{"bearer": []}]
    return schema
