"""A recording drawn like the paper's figures (used by `exoassist report` and the trials page).

One column per leg, four rows sharing the time axis:

1. hip angle in degrees: measured q, estimated qhat, predicted qpred (qhat one horizon
   ahead), with the time where assistance is active (toggle on and w_A > 0.5) shaded;
2. torques in Nm (motor side): transparency tau_T dashed, applied assistance
   w_A·tau_A solid (0 while the toggle is off), the command tau, and ±torque_limit,
   with the measures a recording gives without a cuff sensor (controller/measures.py:
   chatter, play usage, the assistance as sent, tau_actual against tau);
3. ω in rad/s with the stride frequency ω/2π in Hz on the right axis;
4. the α coefficients (offset α0 and amplitudes α1…αN) in degrees.

Matplotlib with the Agg backend: no display needed. The image is written atomically.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from app.summary import params_of
from controller.config import ControlParams
from controller.measures import run_measures
from controller.recording import leg_view, read_recording, temp_prefix
from controller.recording.files import check_output_paths
from controller.recording.reader import require_rows

FIG_SIZE = (14.0, 10.0)  # inches
DPI = 100  # -> 1400 x 1000 px
FORMATS = ("png", "pdf", "svg")
ACTIVE_COLOUR = "#2ca02c"


def _torque_limit(meta: dict[str, Any]) -> tuple[float, bool]:
    """The recording's torque limit from its sidecar, else the default (flagged)."""
    try:
        return float(meta["config"]["control"]["torque_limit"]), True
    except (KeyError, TypeError, ValueError):
        return float(ControlParams().torque_limit), False


def _title(path: Path, meta: dict[str, Any], n_rows: int, t: np.ndarray) -> str:
    parts = [path.name]
    if meta.get("subject"):
        parts.append(f"subject {meta['subject']}")
    if meta.get("start_time"):
        parts.append(str(meta["start_time"]))
    if len(t):
        parts.append(f"{t[-1] - t[0]:.1f} s, {n_rows} cycles")
    if meta.get("complete") is False:
        parts.append("INCOMPLETE (not closed)")
    return " — ".join(parts)


def build_figure(data: dict[str, np.ndarray], meta: dict[str, Any], title: str = "") -> Figure:
    legs = [leg for leg in ("right", "left") if f"q_{leg}" in data]
    fig, axes = plt.subplots(
        4, len(legs), figsize=FIG_SIZE, dpi=DPI, sharex=True, squeeze=False,
        gridspec_kw={"height_ratios": [1.4, 1.1, 0.8, 0.9]},
    )  # fmt: skip
    t = data["t"]
    limit, from_meta = _torque_limit(meta)
    measures = run_measures(params_of(meta), data)  # what needs no cuff sensor
    for col, leg in enumerate(legs):
        s = leg_view(data, leg)
        active = (s["assist"] > 0.5) & (s["w"] > 0.5)
        ax = axes[0, col]
        ax.fill_between(
            t, 0, 1, where=active, transform=ax.get_xaxis_transform(), color=ACTIVE_COLOUR,
            alpha=0.15, linewidth=0, label="assistance active",
        )  # fmt: skip
        ax.plot(t, np.degrees(s["q"]), color="black", lw=1.0, label="q measured")
        ax.plot(t, np.degrees(s["qhat"]), color="tab:blue", lw=1.0, label="q̂ estimated")
        ax.plot(t, np.degrees(s["qpred"]), color="tab:orange", lw=0.9, ls="--", label="q̂ predicted")
        ax.set_title(f"{leg} hip", fontsize=12)
        ax.set_ylabel("angle (deg)")
        ax.legend(loc="upper right", fontsize=8, ncol=2)

        ax = axes[1, col]
        applied = s["w"] * s["tau_a"] * (s["assist"] > 0.5)
        ax.plot(t, s["tau_t"], color="tab:purple", lw=0.9, ls="--", label="τ_T transparency")
        ax.plot(t, applied, color=ACTIVE_COLOUR, lw=1.0, label="w_A·τ_A assistance")
        ax.plot(t, s["tau"], color="black", lw=0.8, alpha=0.8, label="τ command")
        lim_label = "±torque limit" if from_meta else "±torque limit (default)"
        for sign in (1, -1):
            ax.axhline(sign * limit, color="tab:red", lw=0.8, ls=":",
                       label=lim_label if sign > 0 else None)  # fmt: skip
        ax.set_ylim(-1.25 * limit, 1.25 * limit)
        ax.set_ylabel("torque (Nm, motor)")
        ax.text(
            0.01, 0.97, _measures_text(measures.get(leg, {})), transform=ax.transAxes,
            va="top", fontsize=8, bbox={"facecolor": "white", "alpha": 0.7, "lw": 0},
        )  # fmt: skip
        ax.legend(loc="upper right", fontsize=8, ncol=2)

        ax = axes[2, col]
        ax.plot(t, s["omega"], color="tab:blue", lw=1.0, label="ω")
        ax.set_ylabel("ω (rad/s)")
        sec = ax.secondary_yaxis(
            "right", functions=(lambda w: w / (2 * math.pi), lambda f: f * 2 * math.pi)
        )
        sec.set_ylabel("stride freq. (Hz)")

        ax = axes[3, col]
        alpha = s["alpha"]
        for i in range(alpha.shape[1]):
            ax.plot(t, np.degrees(alpha[:, i]), lw=0.9, label=f"α{i}")
        ax.set_ylabel("α (deg)")
        ax.set_xlabel("time (s)")
        ax.legend(loc="upper right", fontsize=8, ncol=min(alpha.shape[1], 5))
        for ax in axes[:, col]:
            ax.grid(True, lw=0.3, alpha=0.6)
    if len(t) > 1:
        axes[0, 0].set_xlim(t[0], t[-1])
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig


def _measures_text(m: dict[str, Any]) -> str:
    """controller/measures.py's figures of a recording, one line."""
    parts = []
    if m.get("chatter_rms") is not None:
        hz = m.get("chatter_hz")  # None where no frequency could be told (too few rows)
        at = f" at {hz:.0f} Hz" if hz is not None else ""
        parts.append(f"chatter {m['chatter_rms']:.4f} Nm{at}")
    if m.get("play_usage") is not None:
        parts.append(f"play usage {m['play_usage']:.2f}")
    if m.get("delivered_fraction") is not None:
        parts.append(f"assist as sent {m['delivered_fraction']:.2f}")
    if m.get("tau_actual_rms_error") is not None:
        parts.append(f"|τ_actual − τ| {m['tau_actual_rms_error']:.4f} Nm")
    return "   ".join(parts)


def draw_report(
    recording_path: str | Path,
    out_path: str | Path,
    start: float | None = None,
    end: float | None = None,
) -> Path:
    """Draw the recording at `recording_path` into `out_path` (.png, .pdf or .svg),
    optionally only the rows with start <= t <= end (the recording's t, s).

    Raises RecordingError for a file that is not a readable recording and ValueError for
    an unusable output path or time window; nothing is written then."""
    recording_path, out_path = Path(recording_path), Path(out_path)
    for name, v in (("start", start), ("end", end)):
        if v is not None and not math.isfinite(v):
            raise ValueError(f"{name} must be a finite time in s")
    if start is not None and end is not None and not start < end:
        raise ValueError(f"the window is empty: start {start:g} s is not before end {end:g} s")
    fmt = out_path.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"{out_path}: the figure must end in .{', .'.join(FORMATS)}")
    check_output_paths([out_path], [recording_path])  # an OutputPathError is a ValueError
    data, meta = read_recording(recording_path)
    require_rows(recording_path, data["t"])
    if start is not None or end is not None:
        t = data["t"]
        keep = (t >= (-math.inf if start is None else start)) & (
            t <= (math.inf if end is None else end)
        )
        if keep.sum() < 2:
            raise ValueError(
                f"{recording_path}: fewer than 2 rows between {start} and {end} s "
                f"(the recording spans {t[0]:g} to {t[-1]:g} s)"
            )
        data = {k: v[keep] for k, v in data.items()}
    fig = build_figure(data, meta, _title(recording_path, meta, len(data["t"]), data["t"]))
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(out_path), suffix=".tmp", dir=out_path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format=fmt, dpi=DPI)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out_path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    finally:
        plt.close(fig)
    return out_path
