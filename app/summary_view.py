"""A session summary as the clinician reads it: labelled rows with units, one table.

The one place where a summary's figures get their words, units and rounding, for the
dashboard's recording panel, the trials page and the session view (the pages receive
it as `summary_view` of a trial from the API). Figures of the session as a whole
(walking time, strides, cadence, symmetry, ...) are rows of their own; the per-leg
figures (range of motion, assistance, the objective measures) have a right and a left
column.
"""

from __future__ import annotations

from typing import Any

from app.chatter import CHATTER_BAR_NM, smoothness
from app.models import LegRow, LegSummary, Summary, SummaryRow, SummaryView


def _num(x: float | None, fmt: str = "{:.1f}", unit: str = "") -> str:
    return "–" if x is None else fmt.format(x) + unit


def _clock(seconds: float) -> str:
    """Minutes and seconds, as a clinician times a walk."""
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


def _fault_text(f: Any) -> str:
    if isinstance(f, dict):
        return str(f.get("message") or f.get("reason") or f.get("key") or f)
    return str(f)


def _chatter(m: dict[str, float | None]) -> str:
    rms, hz = m.get("chatter_rms"), m.get("chatter_hz")
    if rms is None:
        return "–"
    at = f" at {hz:.0f} Hz" if hz is not None and rms > CHATTER_BAR_NM else ""
    return f"{rms:.3f} Nm{at}"


# the objective measures shown per leg: (key, label, how, hint)
_MEASURES: tuple[tuple[str, str, Any, str], ...] = (
    ("chatter_rms", "Vibration", lambda v: smoothness(v), "smooth: chatter within the bar"),
    (
        "chatter_rms", "Chatter", None,
        f"commanded torque above 5 Hz, RMS, motor side (bar {CHATTER_BAR_NM} Nm)",
    ),
    (
        "delivered_fraction", "Assistance delivered",
        lambda v: f"{100 * v:.0f} %",
        "share of the commanded assistance in the torque sent",
    ),
    (
        "play_usage", "Backlash used", lambda v: f"{100 * v:.0f} %",
        "RMS of q − q_M over the half play: 100 % rides on an edge",
    ),
    (
        "tau_actual_rms_error", "Drive torque error", lambda v: f"{v:.3f} Nm",
        "the drive's reported torque against the command, RMS (motor side)",
    ),
    ("interaction_rms", "Cuff torque", lambda v: f"{v:.2f} Nm", "RMS, at the hip (simulator)"),
    ("assist_power_w", "Assistance power", lambda v: f"{v:.1f} W", "into the user (simulator)"),
    (
        "positive_work_j", "Hip work per stride", lambda v: f"{v:.1f} J",
        "the user's positive hip work (simulator)",
    ),
)  # fmt: skip


def summary_view(s: Summary) -> SummaryView:
    legs: dict[str, LegSummary | None] = {leg: s.legs.get(leg) for leg in ("right", "left")}
    faults = [_fault_text(f) for f in s.faults]
    session = [
        SummaryRow(
            label="Walking time", value=f"{_clock(s.walking_time_s)} of {_clock(s.duration_s)}"
        ),
        SummaryRow(label="Strides", value=str(s.strides)),
        SummaryRow(
            label="Cadence", value=_num(s.cadence_steps_per_min, "{:.0f}", " steps/min"),
            hint=f"from ω; stride {_num(s.stride_time_s, '{:.2f}', ' s')}",
        ),
        SummaryRow(
            label="Symmetry (hip range of motion)",
            value=_num(s.rom_symmetry_index_pct, "{:.0f}", " %"),
            hint="symmetry index 2|R − L|/(R + L): 0 % is symmetric",
        ),
        SummaryRow(label="Assistance active, either leg", value=_clock(s.assist_active_s)),
        SummaryRow(label="Peak torque", value=f"{s.max_abs_tau:.3f} Nm", hint="motor side"),
        SummaryRow(
            label="Faults", value=str(len(faults)), hint="; ".join(faults[:3])
            + (f" and {len(faults) - 3} more" if len(faults) > 3 else ""),
        ),
    ]  # fmt: skip

    def per_leg(label: str, get: Any, hint: str = "") -> LegRow:
        cells = [get(leg) if leg is not None else "–" for leg in legs.values()]
        return LegRow(label=label, right=cells[0], left=cells[1], hint=hint)

    rows = [
        per_leg("Hip range of motion", lambda g: _num(g.rom_deg, unit="°")),
        per_leg(
            "Peak flexion / extension",
            lambda g: (
                f"{_num(g.peak_flexion_deg, unit='°')} / {_num(g.peak_extension_deg, unit='°')}"
            ),
        ),
        per_leg("Strides", lambda g: str(g.strides)),
        per_leg("Assistance on", lambda g: _clock(g.assist_enabled_s)),
        per_leg("Assistance active", lambda g: _clock(g.assist_active_s), "on and w_A > 0.5"),
    ]
    for key, label, how, hint in _MEASURES:
        if not any(g is not None and g.measures.get(key) is not None for g in legs.values()):
            continue

        def cell(g: LegSummary, key: str = key, how: Any = how) -> str:
            if how is None:
                return _chatter(g.measures)
            v = g.measures.get(key)
            return "–" if v is None else how(v)

        rows.append(per_leg(label, cell, hint))
    return SummaryView(live=not s.complete, session=session, legs=rows)


def summary_html(title: str, view: SummaryView) -> str:
    """The view as an HTML block for the dashboard: the figures in large bold type, the
    labels small, the per-leg figures in a right and a left column."""

    def esc(text: str) -> str:
        return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")

    td = 'style="padding:2px 6px;vertical-align:top"'
    big = 'style="padding:2px 6px;font-size:17px;font-weight:700;vertical-align:top"'
    head = esc(title) + (' <span style="color:#e67700">· so far</span>' if view.live else "")
    rows = [f'<div style="font-size:15px;font-weight:700;margin:4px 0">{head}</div>']
    rows.append('<table style="border-collapse:collapse;font-size:12px;width:100%">')
    for r in view.session:
        rows.append(
            f'<tr title="{esc(r.hint)}"><td {td}>{esc(r.label)}</td>'
            f"<td colspan=2 {big}>{esc(r.value)}</td></tr>"
        )
    rows.append(f"<tr><td {td}></td><td {td}><b>Right</b></td><td {td}><b>Left</b></td></tr>")
    for leg in view.legs:
        rows.append(
            f'<tr title="{esc(leg.hint)}"><td {td}>{esc(leg.label)}</td>'
            f"<td {big}>{esc(leg.right)}</td><td {big}>{esc(leg.left)}</td></tr>"
        )
    rows.append("</table>")
    return "".join(rows)
