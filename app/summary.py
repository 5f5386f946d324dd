"""The session summary of a trial, computed from its recording CSV.

What clinicians get from commercial exoskeleton apps, defined so that each number can be
checked by hand against the recording:

- walking time: samples where either hip moves, i.e. the standard deviation of q over a
  centred window of WINDOW_S exceeds WALKING_SD (standing sway and sensor noise stay far
  below it; walking at 0.5 m/s is about ten times above it), eroded by half a window
  (which the centred window adds at each edge); bouts shorter than a window don't count.
- strides per leg: while walking, upward crossings of q about its moving mean with a
  hysteresis of a quarter of the leg's half range (at least HYSTERESIS_MIN), i.e. one
  per stride at peak flexion. The trial's strides: the mean over the legs, rounded.
- cadence from ω: the median over the walking samples of both legs of ω/2π strides per
  second, times 120 steps per minute (two steps per stride).
- hip range of motion per leg: max - min of q in every complete stride, averaged; peak
  flexion and extension are the averaged per-stride max and min.
- symmetry: the symmetry index 2|R - L| / (R + L) of the ROM in % (Robinson et al. 1987);
  0 is perfect symmetry.
- time with assistance: per leg with the toggle on (`assist` = 1), and active, i.e. on
  and w_A > 0.5 (the weight that fades assistance in); overall: active on any leg.
- faults: from the JSON sidecar (its "faults" list, or fault/e-stop entries among its
  parameter changes).
- objective measures per leg: controller/measures.run_measures on the same columns,
  with the recording's own configuration (its sidecar; the defaults if it has none):
  what a recording gives without a cuff sensor (chatter, play usage, the assistance as
  sent, the drive's torque against the command). The same figures as `run`'s metrics.

A CSV cut short by a kill loses at most its unfinished last line: complete rows are used.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from app.models import LegSummary, Summary
from controller.config import LEGS, Params
from controller.measures import run_measures
from controller.recording import read_recording

WINDOW_S = 1.5
WALKING_SD = math.radians(3.0)
HYSTERESIS_MIN = math.radians(1.0)


def load_recording(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a recording CSV by name, read and checked by the recording module (an
    incomplete last line after a kill is dropped there)."""
    return read_recording(path)[0]


def params_of(meta: dict[str, Any]) -> Params:
    """A recording's configuration (its sidecar), or the defaults if it has none."""
    try:
        return Params.model_validate(meta.get("config") or {})
    except ValueError:  # pydantic's ValidationError: an older or foreign sidecar
        return Params()


def _moving(x: np.ndarray, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Centred moving mean and standard deviation over 2*half+1 samples (edges shrink)."""
    n = len(x)
    c1 = np.concatenate(([0.0], np.cumsum(x)))
    c2 = np.concatenate(([0.0], np.cumsum(x * x)))
    idx = np.arange(n)
    lo = np.clip(idx - half, 0, n)
    hi = np.clip(idx + half + 1, 0, n)
    cnt = hi - lo
    mean = (c1[hi] - c1[lo]) / cnt
    var = np.maximum((c2[hi] - c2[lo]) / cnt - mean * mean, 0.0)
    return mean, np.sqrt(var)


def _erode(mask: np.ndarray, half: int) -> np.ndarray:
    """True where the whole centred window of 2*half+1 samples is True.

    The centred window reports motion up to half a window before it starts and after it
    ends; eroding by the same half window puts the edges back where they belong.
    """
    n = len(mask)
    c = np.concatenate(([0], np.cumsum(~mask)))
    idx = np.arange(n)
    lo = np.clip(idx - half, 0, n)
    hi = np.clip(idx + half + 1, 0, n)
    return (c[hi] - c[lo]) == 0


def _stride_starts(q: np.ndarray, mean: np.ndarray, walking: np.ndarray) -> np.ndarray:
    """Indices of upward crossings (with hysteresis) of q about its moving mean."""
    d = q - mean
    moving = d[walking]
    if len(moving) == 0:
        return np.zeros(0, dtype=np.int64)
    half_range = 0.5 * (np.percentile(moving, 95) - np.percentile(moving, 5))
    h = max(0.25 * half_range, HYSTERESIS_MIN)
    starts = []
    armed = False
    for k in np.nonzero(walking)[0]:
        if d[k] < -h:
            armed = True
        elif armed and d[k] > h:
            starts.append(k)
            armed = False
    return np.asarray(starts, dtype=np.int64)


def _leg_summary(
    cols: dict[str, np.ndarray], leg: str, walking: np.ndarray, dt: float, half: int
) -> tuple[LegSummary, float | None]:
    q = cols[f"q_{leg}"]
    mean, _ = _moving(q, half)
    starts = _stride_starts(q, mean, walking)
    roms, peaks_f, peaks_e = [], [], []
    for a, b in itertools.pairwise(starts):
        if walking[a:b].all():
            seg = q[a:b]
            peaks_f.append(seg.max())
            peaks_e.append(seg.min())
            roms.append(seg.max() - seg.min())
    assist = cols.get(f"assist_{leg}", np.zeros_like(q)) > 0.5
    w = cols.get(f"w_{leg}", np.zeros_like(q))

    def deg(values: list[float]) -> float | None:
        return round(math.degrees(float(np.mean(values))), 2) if values else None

    summary = LegSummary(
        rom_deg=deg(roms),
        peak_flexion_deg=deg(peaks_f),
        peak_extension_deg=deg(peaks_e),
        strides=len(starts),
        assist_enabled_s=round(float(assist.sum() * dt), 3),
        assist_active_s=round(float((assist & (w > 0.5)).sum() * dt), 3),
    )
    return summary, float(np.mean(roms)) if roms else None


def summarize(
    cols: dict[str, np.ndarray],
    faults: list[Any] | None = None,
    params: Params | None = None,
    complete: bool = True,
) -> Summary:
    """The session summary of a recording given as columns (see load_recording), made
    with `params` (the recording's configuration: params_of(its sidecar)); `complete`
    False for a trial still recording."""
    t = cols["t"]
    legs = [leg for leg in LEGS if f"q_{leg}" in cols]
    n = len(t)
    if n < 2 or not legs:
        return Summary(
            duration_s=0.0, walking_time_s=0.0, strides=0, cadence_steps_per_min=None,
            stride_time_s=None, legs={}, rom_symmetry_index_pct=None, assist_active_s=0.0,
            max_abs_tau=0.0, faults=list(faults or []), complete=complete,
        )  # fmt: skip
    dt = float(np.median(np.diff(t)))
    half = max(1, round(0.5 * WINDOW_S / dt))
    moving = np.zeros(n, dtype=bool)
    for leg in legs:
        _, sd = _moving(cols[f"q_{leg}"], half)
        moving |= sd > WALKING_SD
    walking = _erode(moving, half)

    per_leg: dict[str, LegSummary] = {}
    rom: dict[str, float | None] = {}
    for leg in legs:
        per_leg[leg], rom[leg] = _leg_summary(cols, leg, walking, dt, half)
    measures = run_measures(params or Params(), cols)
    for leg, m in measures.items():
        if leg in per_leg:
            per_leg[leg].measures = {k: _rounded(v) for k, v in m.items()}

    omegas = [cols[f"omega_{leg}"][walking] for leg in legs if f"omega_{leg}" in cols]
    omega = np.concatenate(omegas) if omegas else np.zeros(0)
    omega = omega[np.isfinite(omega) & (omega > 0)]
    cadence = float(np.median(omega)) / (2 * math.pi) * 120.0 if len(omega) else None

    r, left = rom.get("right"), rom.get("left")
    symmetry = (
        round(200.0 * abs(r - left) / (r + left), 2) if r is not None and left is not None else None
    )
    active = np.zeros(n, dtype=bool)
    max_tau = 0.0
    for leg in legs:
        if f"assist_{leg}" in cols and f"w_{leg}" in cols:
            active |= (cols[f"assist_{leg}"] > 0.5) & (cols[f"w_{leg}"] > 0.5)
        if f"tau_{leg}" in cols:
            max_tau = max(max_tau, float(np.max(np.abs(cols[f"tau_{leg}"]))))

    return Summary(
        duration_s=round(float(t[-1] - t[0] + dt), 3),
        walking_time_s=round(float(walking.sum() * dt), 3),
        strides=round(float(np.mean([per_leg[leg].strides for leg in legs]))),
        cadence_steps_per_min=None if cadence is None else round(cadence, 1),
        stride_time_s=None if not cadence else round(120.0 / cadence, 3),
        legs=per_leg,
        rom_symmetry_index_pct=symmetry,
        assist_active_s=round(float(active.sum() * dt), 3),
        max_abs_tau=round(max_tau, 4),
        faults=list(faults or []),
        complete=complete,
    )


def _rounded(v: Any) -> float | None:
    """Four significant digits: what a summary shows, not a float's noise."""
    if v is None or not math.isfinite(float(v)):
        return None
    return float(f"{float(v):.4g}")


def faults_from_sidecar(sidecar: dict[str, Any]) -> list[Any]:
    faults = sidecar.get("faults")
    if isinstance(faults, list) and faults:
        return faults
    changes = sidecar.get("changes") or sidecar.get("param_changes") or []
    return [
        c
        for c in changes
        if isinstance(c, dict) and str(c.get("key", "")).split(".")[0] in ("fault", "estop")
    ]


def summarize_file(csv_path: str | Path, sidecar_path: str | Path | None = None) -> Summary:
    sidecar: dict[str, Any] = {}
    if sidecar_path is not None and Path(sidecar_path).exists():
        try:
            sidecar = json.loads(Path(sidecar_path).read_text())
        except (ValueError, OSError):
            sidecar = {}
    faults = faults_from_sidecar(sidecar) if isinstance(sidecar, dict) else []
    params = params_of(sidecar) if isinstance(sidecar, dict) else Params()
    return summarize(load_recording(csv_path), faults, params)
