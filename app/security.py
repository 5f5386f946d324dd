"""Who may change what: loopback by default, a bearer token for anything else.

- `exoassist serve` binds the HTTP API and the dashboard to 127.0.0.1 unless told
  otherwise. Bound to any other address, the API refuses to start without a token
  (`--token` or the EXOASSIST_TOKEN environment variable) and every state-changing
  call (POST, PUT, PATCH, DELETE, and the telemetry stream) must carry
  `Authorization: Bearer <token>` (the stream, which browsers cannot give headers,
  accepts `?token=`).
- viser has no authentication of its own: its port stays on loopback unless the
  operator opens it explicitly with `--gui-host` (see docs/dashboard.md).
"""

from __future__ import annotations

import hmac
import ipaddress
import os
import secrets

from fastapi import HTTPException, Request, WebSocket, status

TOKEN_ENV = "EXOASSIST_TOKEN"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def resolve_token(host: str, flag: str | None) -> str | None:
    """The token the API will require, or None on loopback without one.

    Raises ValueError when a non-loopback bind has no token, or the token is too short
    to be worth anything.
    """
    token = flag or os.environ.get(TOKEN_ENV) or None
    if token is not None and len(token) < 16:
        raise ValueError("the API token must be at least 16 characters")
    if token is None and not is_loopback(host):
        raise ValueError(
            f"binding the API to {host} needs a token: pass --token or set {TOKEN_ENV} "
            f"(for example: export {TOKEN_ENV}={secrets.token_urlsafe(24)})"
        )
    return token


def _matches(expected: str, presented: str | None) -> bool:
    return presented is not None and hmac.compare_digest(expected.encode(), presented.encode())


def _bearer(header: str | None) -> str | None:
    if not header:
        return None
    scheme, _, value = header.partition(" ")
    return value.strip() if scheme.lower() == "bearer" else None


def require_token(request: Request) -> None:
    """FastAPI dependency: state-changing requests need the bearer token, if one is set."""
    expected: str | None = request.app.state.token
    if expected is None or request.method in SAFE_METHODS:
        return
    if not _matches(expected, _bearer(request.headers.get("authorization"))):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this server is bound beyond loopback: send Authorization: Bearer <token>",
            headers={"WWW-Authenticate": "Bearer"},
        )


def websocket_allowed(ws: WebSocket) -> bool:
    expected: str | None = ws.app.state.token
    if expected is None:
        return True
    presented = _bearer(ws.headers.get("authorization")) or ws.query_params.get("token")
    return _matches(expected, presented)
