"""The web side's contract: request and response models of the HTTP API.

Parameters are not redefined here: `ParamsPatch` is derived field by field from
controller/config.py's models (same types, same bounds, every field optional, unknown
keys forbidden, NaN/infinity refused), and the full parameter set is returned as
`controller.config.Params` itself. The final word on a patch stays with
`controller.config.apply_patch`, which the control loop runs for the API and the
dashboard alike; `ParamsPatch` only lets the API refuse malformed bodies early and
document the shape in OpenAPI.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal, Optional

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    create_model,
    model_validator,
)
from pydantic.fields import FieldInfo

from controller.config import (
    RESTART_KEYS,
    TUNABLE_SECTIONS,
    AssistanceParams,
    ControlParams,
    OscillatorParams,
    Params,
    SafetyParams,
    TransparencyParams,
)

Leg = Literal["right", "left"]

MAX_ID = (1 << 63) - 1  # SQLite's integers are 64-bit signed: a larger id is not an id
MAX_NAME = 100
MAX_NOTES = 4000
MAX_TOML = 256 * 1024  # characters of an imported preset file (an export is about 2 kB)


def _storable_text(value: str) -> str:
    """Refuse what SQLite (UTF-8) cannot store: a lone surrogate from a JSON escape
    such as "\\ud800" would otherwise fail deep in the database as a 500."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("not valid Unicode text (a lone surrogate)") from None
    if "\x00" in value:
        raise ValueError("contains a NUL character")
    return value


# The bounds of every name and note, wherever it comes from (JSON, TOML, the dashboard).
Name = Annotated[
    str,
    Field(min_length=1, max_length=MAX_NAME, pattern=r"\S"),
    AfterValidator(_storable_text),
]
Notes = Annotated[str, Field(max_length=MAX_NOTES), AfterValidator(_storable_text)]
Id = Annotated[int, Field(ge=1, le=MAX_ID)]

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class _Body(BaseModel):
    """Request bodies: unknown keys and NaN/infinity are errors."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def _partial(model: type[BaseModel]) -> type[BaseModel]:
    """`model` with every field optional (None = leave unchanged), same constraints.

    Strict: a string is not a number and 1 is not `true` (JSON ints still pass as
    floats), so a typo in a client fails loudly instead of being coerced.
    """
    fields: dict[str, Any] = {}
    for name, info in model.model_fields.items():
        partial = FieldInfo.merge_field_infos(info, default=None)
        fields[name] = (Optional[info.annotation], partial)  # noqa: UP045 (a runtime type)
    return create_model(
        f"{model.__name__}Patch",
        __config__=_STRICT,
        __doc__=f"Partial {model.__name__}: only the keys present are changed.",
        **fields,
    )


_SECTION_MODELS: dict[str, type[BaseModel]] = {
    "control": ControlParams,
    "transparency": TransparencyParams,
    "assistance": AssistanceParams,
    "oscillator": OscillatorParams,
    "safety": SafetyParams,
}
assert tuple(_SECTION_MODELS) == TUNABLE_SECTIONS
FIXED_SECTIONS = ("hardware", "sim")  # in Params, fixed while the controller runs
assert set(Params.model_fields) == {*TUNABLE_SECTIONS, *FIXED_SECTIONS}


def _no_fixed_section(data: Any) -> Any:
    """GET /api/params returns `hardware` and `sim` too: sent back, they are refused
    by name (not as unknown keys) and nothing changes."""
    if isinstance(data, dict):
        for section in FIXED_SECTIONS:
            if section in data:
                raise ValueError(
                    f"{section}: cannot change while the controller runs (set it in the "
                    "config or with --set, then restart)"
                )
    return data


ParamsPatch: type[BaseModel] = create_model(  # type: ignore[call-overload]
    "ParamsPatch",
    __config__=_STRICT,
    __doc__="PATCH /api/params: tunable sections and keys, nested, all optional.",
    __validators__={"_fixed": model_validator(mode="before")(_no_fixed_section)},
    **{name: (_partial(m) | None, None) for name, m in _SECTION_MODELS.items()},
)


def patch_dict(patch: BaseModel) -> dict[str, Any]:
    """The nested dict of what the client actually sent (unset keys dropped)."""
    return patch.model_dump(exclude_unset=True)


def tunable_params(params: Params) -> dict[str, Any]:
    """What a preset stores: every key that may change while the loop runs.

    The restart-only keys (control.rate_hz, oscillator.n, ...) are left out: a preset
    holding them could not be applied to a controller started with other values.
    """
    return without_restart_keys(params.model_dump())


def without_restart_keys(sections: dict[str, Any]) -> dict[str, Any]:
    """The tunable sections of `sections`, minus the keys that need a restart."""
    return {
        section: {
            key: value
            for key, value in sections[section].items()
            if (section, key) not in RESTART_KEYS
        }
        for section in TUNABLE_SECTIONS
        if isinstance(sections.get(section), dict)
    }


# ---- control ------------------------------------------------------------------------


class AssistRequest(_Body):
    enabled: StrictBool


class Ack(BaseModel):
    ok: bool = True
    mode: str
    detail: str = ""


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str
    mode: str
    hardware: str
    rate_hz: float
    gui_url: str | None = None
    auth_required: bool = False


class LoopStats(BaseModel):
    model_config = ConfigDict(extra="allow")

    rate_hz: float | None = None
    cycles: int | None = None
    late_cycles: int | None = None
    period_error_us: dict[str, float | None] | None = None


class State(BaseModel):
    """GET /api/state: legs hold the recording's signals by column name (no suffix)."""

    model_config = ConfigDict(extra="allow")

    t: float
    mode: Literal["running", "stopped", "fault", "estop"]
    faults: list[Any]
    legs: dict[str, dict[str, Any]]
    loop: LoopStats


# ---- subjects and presets -----------------------------------------------------------


class SubjectCreate(_Body):
    model_config = _STRICT

    name: Name
    notes: Notes = ""


class Subject(BaseModel):
    id: int
    name: str
    notes: str
    created_at: datetime


class PresetCreate(_Body):
    model_config = _STRICT

    name: Name
    notes: Notes = ""
    params: ParamsPatch | None = Field(
        None, description="merged onto the parameters in effect; default: those parameters"
    )


class PresetImport(_Body):
    """POST /api/subjects/{id}/presets/import: a file as GET /api/presets/{id}/preset.toml
    writes it, read as strictly as a JSON preset."""

    model_config = _STRICT

    toml: str = Field(max_length=MAX_TOML, description="the TOML text of the preset file")
    name: Name | None = Field(None, description="the preset's name; default: [preset] name")


class PresetFileMeta(_Body):
    model_config = _STRICT

    name: Name | None = None
    notes: Notes = ""
    subject: str | None = Field(None, max_length=MAX_NAME, description="informative only")


PresetFile: type[BaseModel] = create_model(
    "PresetFile",
    __base__=ParamsPatch,
    __doc__="A preset TOML file: a [preset] table and the parameter sections.",
    preset=(PresetFileMeta | None, None),
)


class Preset(BaseModel):
    id: int
    subject_id: int
    name: str
    notes: str
    params: dict[str, dict[str, Any]] = Field(
        description="the tunable sections: every key that may change while the loop runs"
    )
    created_at: datetime
    updated_at: datetime


# ---- recordings ---------------------------------------------------------------------


class RecordingStart(_Body):
    model_config = _STRICT

    subject_id: Id | None = None
    preset_id: Id | None = None
    notes: Notes = ""


class LegSummary(BaseModel):
    rom_deg: float | None = Field(description="hip range of motion per stride, mean, deg")
    peak_flexion_deg: float | None
    peak_extension_deg: float | None
    strides: int
    assist_enabled_s: float = Field(description="time with the leg's assistance switched on")
    assist_active_s: float = Field(description="... and its weight w_A above 0.5")
    measures: dict[str, float | None] = Field(
        default_factory=dict,
        description="objective measures of the leg (controller/measures.py, as in the "
        "metrics' `measures`): chatter_rms, chatter_hz, play_usage, ...",
    )


class Summary(BaseModel):
    """The session summary of one trial (app/summary.py)."""

    duration_s: float
    walking_time_s: float
    strides: int
    cadence_steps_per_min: float | None = Field(description="from ω while walking")
    stride_time_s: float | None
    legs: dict[str, LegSummary]
    rom_symmetry_index_pct: float | None = Field(
        description="2|R-L|/(R+L) of the hip ROM, %: 0 is perfect symmetry"
    )
    assist_active_s: float = Field(description="time with assistance active on any leg")
    max_abs_tau: float
    faults: list[Any]
    complete: bool = Field(
        True, description="false while the trial is still recording (a live summary)"
    )


class SummaryRow(BaseModel):
    """A figure of the session as a whole, in words and units (app/summary_view.py)."""

    label: str
    value: str
    hint: str = ""


class LegRow(BaseModel):
    """A per-leg figure: the right and the left column."""

    label: str
    right: str
    left: str
    hint: str = ""


class SummaryView(BaseModel):
    """A session summary as the clinician reads it."""

    live: bool = Field(description="the trial is still recording: figures so far")
    session: list[SummaryRow] = Field(description="figures of the session as a whole")
    legs: list[LegRow] = Field(description="per-leg figures: right and left")


class RecordingFiles(BaseModel):
    """Where a trial's files are: absolute paths in the store, file names in the API."""

    csv: str | None = None
    json_sidecar: str | None = None
    mcap: str | None = None
    report_png: str | None = None
    trace: str | None = None  # REC.blf: the trial's CAN trace, when the master traces


class Recording(BaseModel):
    id: int
    subject_id: int | None
    preset_id: int | None
    notes: str
    status: Literal["recording", "done", "interrupted", "error"]
    reason: str | None = Field(
        None, description="why it did not end 'done' (a write error, the control process died)"
    )
    started_at: datetime
    stopped_at: datetime | None
    files: RecordingFiles
    summary: Summary | None
    summary_view: SummaryView | None = Field(
        None, description="the summary in the clinician's words and units, as the pages show it"
    )
    urls: dict[str, str] = Field(default_factory=dict, description="downloads of this trial")


class LoginRequest(_Body):
    model_config = _STRICT

    token: str = Field(max_length=1024)


class ChangeOut(BaseModel):
    t: float
    wall: float
    key: str
    old: Any
    new: Any
    source: str
    recording_id: int | None = None
