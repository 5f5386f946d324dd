"""The HTTP API: routes, the error table and the application.

Routes stay thin: parse the body
into a model from app/models.py, call Clinic, return a model; errors are HTTP statuses
with a message (422 bad values, 404 unknown ids, 409 conflicts: the table ERROR_STATUS).
Who may call at all (Host, Origin, token, body size and type) is app/security.py's
TrustMiddleware, in front of every route, page and socket.

The controller handle and the store are injected (`Depends`), so a test builds the app
around a real ControlLoop on the simulator and a store on a temporary directory.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Query, Request, Response, status
from fastapi import Path as PathParam
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, PlainTextResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from app import models, optimise_routes
from app.clinic import DOWNLOADS, Busy, Clinic, Heartbeat, public_recording
from app.models import Leg, ParamsPatch, patch_dict
from app.security import (
    SESSION_COOKIE,
    Sessions,
    TrustMiddleware,
    TrustPolicy,
    excerpt,
    openapi_with_bearer,
    session_cookie,
    session_cookie_header,
)
from app.storage import Conflict, NotFound, Store
from app.stream import StreamHub, stream
from controller.config import ConfigError, Params
from controller.interface import ControlInterface
from controller.loop_process import (
    HEARTBEAT_PERIOD_S,
    ControlProcessError,
)
from controller.resources import shipped_dir
from controller.safety import AssistanceRefused, EnableRefused

log = logging.getLogger("exoassist.api")
STATIC_DIR = shipped_dir("app", "static")
try:
    from importlib.metadata import version as _pkg_version

    VERSION = _pkg_version("exoassist")
except Exception:  # pragma: no cover - running from a source tree without metadata
    VERSION = "0.0.0"


# ---- dependencies -------------------------------------------------------------------


def get_clinic(request: Request) -> Clinic:
    return request.app.state.clinic


ClinicDep = Annotated[Clinic, Depends(get_clinic)]
# ids beyond SQLite's 64-bit range are refused (422) instead of overflowing in sqlite3
SubjectId = Annotated[int, PathParam(ge=1, le=models.MAX_ID)]
PresetId = Annotated[int, PathParam(ge=1, le=models.MAX_ID)]
RecordingId = Annotated[int, PathParam(ge=1, le=models.MAX_ID)]
SOURCE = "api"


# ---- routes -------------------------------------------------------------------------

control_routes = APIRouter(prefix="/api", tags=["control"])
people_routes = APIRouter(prefix="/api", tags=["subjects and presets"])
trial_routes = APIRouter(prefix="/api", tags=["recordings"])
access_routes = APIRouter(prefix="/api", tags=["access"])


@control_routes.get("/health", response_model=models.Health)
def health(clinic: ClinicDep, request: Request) -> models.Health:
    params = clinic.params()
    return models.Health(
        version=VERSION,
        mode=clinic.state()["mode"],
        hardware=params.hardware.kind,
        rate_hz=params.control.rate_hz,
        gui_url=request.app.state.gui_url,
        auth_required=request.app.state.trust.token is not None,
    )


@control_routes.get("/state", response_model=models.State)
def get_state(clinic: ClinicDep) -> dict[str, Any]:
    return clinic.state()


@control_routes.get("/params", response_model=Params)
def get_params(clinic: ClinicDep) -> Params:
    return clinic.params()


@control_routes.patch("/params", response_model=Params)
def patch_params(clinic: ClinicDep, patch: ParamsPatch) -> Params:
    return clinic.update_params(patch_dict(patch), SOURCE)


@control_routes.put("/legs/{leg}/assist", response_model=models.Ack)
def put_assist(clinic: ClinicDep, leg: Leg, body: models.AssistRequest) -> models.Ack:
    clinic.set_assist(leg, body.enabled, SOURCE)
    return _ack(clinic, f"assistance {leg} {'on' if body.enabled else 'off'}")


@control_routes.post("/oscillators/reset", response_model=models.Ack)
def post_reset(clinic: ClinicDep) -> models.Ack:
    clinic.reset_oscillators(SOURCE)
    return _ack(clinic, "oscillators reset")


@control_routes.post("/estop", response_model=models.Ack)
def post_estop(clinic: ClinicDep) -> models.Ack:
    clinic.estop(SOURCE)
    return _ack(clinic, "emergency stop: zero torque, assistance off")


@control_routes.post("/enable", response_model=models.Ack)
def post_enable(clinic: ClinicDep) -> models.Ack:
    clinic.enable(SOURCE)
    return _ack(clinic, "enabled")


@control_routes.post("/control/restart", response_model=models.Ack)
def post_restart(clinic: ClinicDep) -> models.Ack:
    """Start the control process again after it ended by itself (never automatic)."""
    clinic.restart_control()
    return _ack(clinic, "control process restarted; assistance is off until switched on")


@control_routes.get("/changes", response_model=list[models.ChangeOut])
def get_changes(
    clinic: ClinicDep,
    limit: int = 200,
    recording_id: Annotated[int | None, Query(ge=1, le=models.MAX_ID)] = None,
) -> list[dict[str, Any]]:
    clinic.flush_changes()
    return clinic.store.list_changes(max(1, min(limit, 10000)), recording_id)


def _ack(clinic: Clinic, detail: str) -> models.Ack:
    return models.Ack(mode=clinic.state()["mode"], detail=detail)


@people_routes.get("/subjects", response_model=list[models.Subject])
def list_subjects(clinic: ClinicDep) -> list[models.Subject]:
    return clinic.store.list_subjects()


@people_routes.post("/subjects", response_model=models.Subject, status_code=201)
def create_subject(clinic: ClinicDep, body: models.SubjectCreate) -> models.Subject:
    return clinic.create_subject(body)


@people_routes.get("/subjects/{subject_id}/presets", response_model=list[models.Preset])
def list_presets(clinic: ClinicDep, subject_id: SubjectId) -> list[models.Preset]:
    return clinic.store.list_presets(subject_id)


@people_routes.post("/subjects/{subject_id}/presets", response_model=models.Preset, status_code=201)
def create_preset(
    clinic: ClinicDep, subject_id: SubjectId, body: models.PresetCreate
) -> models.Preset:
    patch = None if body.params is None else patch_dict(body.params)
    return clinic.create_preset(subject_id, body.name, body.notes, patch)


@people_routes.post(
    "/subjects/{subject_id}/presets/import", response_model=models.Preset, status_code=201
)
def import_preset(
    clinic: ClinicDep, subject_id: SubjectId, body: models.PresetImport
) -> models.Preset:
    """A preset from a TOML file as written by GET /api/presets/{id}/preset.toml, sent as
    JSON (`{"toml": "...", "name"?: "..."}`) like every other state-changing body."""
    return clinic.import_preset(subject_id, body.toml, body.name)


@people_routes.get("/presets/{preset_id}", response_model=models.Preset)
def get_preset(clinic: ClinicDep, preset_id: PresetId) -> models.Preset:
    return clinic.store.get_preset(preset_id)


@people_routes.get("/presets/{preset_id}/preset.toml", response_class=PlainTextResponse)
def export_preset(clinic: ClinicDep, preset_id: PresetId) -> PlainTextResponse:
    text = clinic.store.export_preset_toml(preset_id)
    return PlainTextResponse(
        text,
        media_type="application/toml",
        headers={"Content-Disposition": f'attachment; filename="preset-{preset_id}.toml"'},
    )


@people_routes.delete("/presets/{preset_id}", status_code=204)
def delete_preset(clinic: ClinicDep, preset_id: PresetId) -> None:
    clinic.delete_preset(preset_id)


@people_routes.post("/presets/{preset_id}/apply", response_model=Params)
def apply_preset(clinic: ClinicDep, preset_id: PresetId) -> Params:
    return clinic.apply_preset(preset_id)


@trial_routes.post("/recordings", response_model=models.Recording, status_code=201)
def start_recording(
    clinic: ClinicDep, body: models.RecordingStart | None = None
) -> models.Recording:
    trial = clinic.start_recording(body or models.RecordingStart(), SOURCE)
    return public_recording(trial)


@trial_routes.post("/recordings/{rec_id}/stop", response_model=models.Recording)
def stop_recording(clinic: ClinicDep, rec_id: RecordingId) -> models.Recording:
    return public_recording(clinic.stop_recording(rec_id, SOURCE))


@trial_routes.get("/recordings", response_model=list[models.Recording])
def list_recordings(clinic: ClinicDep) -> list[models.Recording]:
    return clinic.list_recordings()


@trial_routes.get("/recordings/{rec_id}", response_model=models.Recording)
def get_recording(clinic: ClinicDep, rec_id: RecordingId) -> models.Recording:
    return clinic.get_recording(rec_id)


def _download(clinic: Clinic, rec_id: int, kind: str) -> FileResponse:
    trial = clinic.store.get_trial(rec_id)
    path = getattr(trial.files, kind)
    name, media = DOWNLOADS[kind]
    if not path or not Path(path).exists():
        pending = kind == "report_png" and trial.status == "done"
        raise NotFound(
            f"recording {rec_id}: the {name} is "
            + ("being drawn, try again shortly" if pending else "not available")
        )
    return FileResponse(path, media_type=media, filename=f"trial-{rec_id:04d}-{name}")


@trial_routes.get("/recordings/{rec_id}/data.csv", response_class=FileResponse)
def download_csv(clinic: ClinicDep, rec_id: RecordingId) -> FileResponse:
    return _download(clinic, rec_id, "csv")


@trial_routes.get("/recordings/{rec_id}/meta.json", response_class=FileResponse)
def download_sidecar(clinic: ClinicDep, rec_id: RecordingId) -> FileResponse:
    return _download(clinic, rec_id, "json_sidecar")


@trial_routes.get("/recordings/{rec_id}/data.mcap", response_class=FileResponse)
def download_mcap(clinic: ClinicDep, rec_id: RecordingId) -> FileResponse:
    return _download(clinic, rec_id, "mcap")


@trial_routes.get("/recordings/{rec_id}/report.png", response_class=FileResponse)
def download_report(clinic: ClinicDep, rec_id: RecordingId) -> FileResponse:
    return _download(clinic, rec_id, "report_png")


@trial_routes.get("/recordings/{rec_id}/trace.blf", response_class=FileResponse)
def download_trace(clinic: ClinicDep, rec_id: RecordingId) -> FileResponse:
    """The trial's CAN trace (hardware.can.trace on): `exoassist replay-can` reads it."""
    return _download(clinic, rec_id, "trace")


# ---- access: the login step of browsers -------------------------------------------


@access_routes.post("/login", status_code=204)
def login(body: models.LoginRequest, request: Request, response: Response) -> None:
    """Check the token once and give the browser a session cookie (HttpOnly: no script
    reads it; SameSite=Strict: no other site's page sends it). Cookies are per host,
    not per port, so the dashboard's port receives it too."""
    policy: TrustPolicy = request.app.state.trust
    if policy.token is None:
        return  # nothing to log in to: this server needs no token
    if not policy.token_matches(body.token):
        log.warning("login with a wrong token from %s", request.client)
        raise Unauthorized("wrong token")
    response.headers.append("set-cookie", session_cookie_header(policy.sessions.new()))


@access_routes.post("/logout", status_code=204)
def logout(request: Request, response: Response) -> None:
    """End this browser's session: the server forgets it (a copy of the cookie elsewhere
    no longer opens anything) and the browser drops it."""
    policy: TrustPolicy = request.app.state.trust
    sid = session_cookie(request.headers.get("cookie", ""))
    if sid is not None:
        policy.sessions.revoke(sid)
    response.delete_cookie(SESSION_COOKIE, httponly=True, samesite="strict", path="/")


# ---- the application ----------------------------------------------------------------


class Unauthorized(PermissionError):
    """A wrong token at the login step."""


MAX_DETAIL = 600  # characters of an error message: a 64 KiB key name is not repeated back

# Every exception a route may raise on purpose, and the status that says what went wrong.
ERROR_STATUS: dict[type[Exception], tuple[int, str]] = {
    ConfigError: (status.HTTP_422_UNPROCESSABLE_CONTENT, ""),
    NotFound: (status.HTTP_404_NOT_FOUND, ""),
    Conflict: (status.HTTP_409_CONFLICT, ""),
    Busy: (status.HTTP_409_CONFLICT, ""),
    EnableRefused: (status.HTTP_409_CONFLICT, ""),  # a fault's cause is still present
    AssistanceRefused: (status.HTTP_409_CONFLICT, ""),  # during an e-stop or a fault
    Unauthorized: (status.HTTP_401_UNAUTHORIZED, ""),
    TimeoutError: (status.HTTP_503_SERVICE_UNAVAILABLE, "the control loop is not responding: "),
    # the control process ended (the exit code or signal) or does not answer
    ControlProcessError: (status.HTTP_503_SERVICE_UNAVAILABLE, ""),
}


def _error(code: int, message: str) -> JSONResponse:
    return JSONResponse({"detail": excerpt(message, MAX_DETAIL)}, status_code=code)


def _mapped_error(_: Request, exc: Exception) -> JSONResponse:
    for kind in type(exc).__mro__:
        if kind in ERROR_STATUS:
            code, prefix = ERROR_STATUS[kind]
            return _error(code, prefix + str(exc))
    raise exc  # not reached: the handler is registered for the table's types only


def _invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
    """422 naming each problem; of the input itself, an excerpt only."""
    parts, errors = [], []
    for err in exc.errors():
        loc = ".".join(excerpt(x, 40) for x in err.get("loc", ()) if x != "body")
        msg = excerpt(err.get("msg", ""))
        parts.append(f"{loc}: {msg}" if loc else msg)
        errors.append(
            {
                "loc": [excerpt(x, 40) if isinstance(x, str) else x for x in err.get("loc", ())],
                "msg": msg,
                "type": err.get("type"),
                "input": excerpt(err.get("input")),
            }
        )
    body = {"detail": excerpt("; ".join(parts), MAX_DETAIL), "errors": errors[:20]}
    return JSONResponse(jsonable_encoder(body), status.HTTP_422_UNPROCESSABLE_CONTENT)


async def _beat_forever(heartbeat: Heartbeat) -> None:
    """Beat from the event loop itself: it stops when this process is stopped, when the
    GIL is held for good, and when the event loop is blocked, which are the cases where
    no API request (an e-stop) can reach the control process. A thread would keep
    beating through the last one."""
    while True:
        heartbeat.beat()
        await asyncio.sleep(HEARTBEAT_PERIOD_S)


def create_app(
    control: ControlInterface,
    store: Store,
    *,
    token: str | None = None,
    gui_url: str | None = None,
    clinic: Clinic | None = None,
    heartbeat: Heartbeat | None = None,
    host: str = "127.0.0.1",
    allowed_hosts: tuple[str, ...] = (),
    sessions: Sessions | None = None,
) -> FastAPI:
    """The FastAPI app around a running controller and a store (both owned by the caller).

    `host` is the address the server is bound to; it, the loopback names and
    `allowed_hosts` are the Host names it answers to (app/security.py). With `heartbeat`
    (a control process) the app beats to it from its event loop while it serves, and
    disarms the watchdog when it shuts down cleanly.
    """

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        if heartbeat is None:
            yield
            return
        task = asyncio.get_running_loop().create_task(_beat_forever(heartbeat))
        try:
            yield
        finally:
            task.cancel()
            heartbeat.disarm()

    # FastAPI's /docs and /redoc load Swagger UI and ReDoc from a CDN; FastAPIOffline
    # serves the same pages from the files it ships, under /static-offline-docs
    app = FastAPIOffline(
        title="exoassist",
        version=VERSION,
        summary="Control and clinician API of the exoassist hip exoskeleton (SI units).",
        lifespan=lifespan,
    )
    policy = TrustPolicy.for_bind(host, allowed_hosts, token, sessions)
    clinic = clinic or Clinic(control, store)
    app.state.clinic = clinic
    app.state.stream_hub = StreamHub(control, lambda: clinic.control_down)
    app.state.trust = policy
    app.state.gui_url = gui_url
    app.include_router(control_routes)
    app.include_router(people_routes)
    app.include_router(trial_routes)
    app.include_router(access_routes)
    optimise_routes.install(app)
    app.add_api_websocket_route("/api/stream", stream)
    for kind in ERROR_STATUS:
        app.add_exception_handler(kind, _mapped_error)
    app.add_exception_handler(RequestValidationError, _invalid_request)  # type: ignore[arg-type]
    app.add_middleware(TrustMiddleware, policy=policy)

    plain_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = openapi_with_bearer(plain_openapi())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.get("/", include_in_schema=False)
    def index() -> RedirectResponse:
        return RedirectResponse("/static/index.html")

    app.mount("/static", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    return app
