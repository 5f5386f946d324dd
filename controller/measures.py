"""Objective measures of transparency, assistance and the user's effort.

One module for `run`, `evaluate`, the report and the bench, so that a figure means the
same wherever it is printed. Per leg, from sampled signals at a fixed period dt:

- chatter_rms (Nm motor side): RMS of the commanded torque above CHATTER_HZ (Parseval
  on the FFT of the mean-free signal); chatter_hz: the strongest frequency above it.
  Gait lives below 5 Hz (stride ~1 Hz, four harmonics); the backlash limit cycle of a
  delayed P law sits near sqrt(K_T / (J_m N)) ~ 19 Hz.
- delivered_fraction: how much of the commanded assistance w_A tau_A reaches the link,
  the least-squares gain of the delivered torque on the commanded one,
  <delivered, cmd> / <cmd, cmd>. In the simulator the delivered torque is the gear's
  contact torque on the link referred to the motor side (tau_c / N); from a recording
  of real drives it is the command as sent (tau), which shows the cancellation by the
  transparency term but not the gear's losses.
- assist_power_w: mean power from the device into the user through the cuff (W; < 0
  when the user drags the device along).
- interaction_rms: RMS cuff torque (Nm, output side; simulator).
- the user's effort (simulator, torque-driven hip): moment_rms of the biological hip
  moment and moment_peak, its peak per stride averaged over the complete strides (as
  gait studies report it; the run's single largest sample swung by ±10 % with the
  run's length) (Nm), positive_work_j and negative_work_j per stride (J),
  metabolic_proxy_w = (W+ / 0.25 + |W-| / 1.2) / stride period (muscle efficiencies of
  positive and negative work, Margaria 1968), and exo_timing_s: the lag of the exo's
  torque on the user behind the normative hip moment (cross-correlation peak, s; > 0:
  the exo comes later).
- saturated_share: the share of cycles whose command sat on the torque limit (what the
  limit kept from the leg is missing from delivered_fraction too).
- play_usage: RMS of (q - q_M) over the half-play b (recordings: how much of the play
  the transparency uses; 1 = riding on an edge); tau_actual_rms_error: RMS of the
  drive's reported torque minus the command two cycles earlier (sent before SYNC k + 1,
  applied from it, reported at SYNC k + 2 as the torque of the period before).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

CHATTER_HZ = 5.0
METABOLIC_EFF_POSITIVE = 0.25
METABOLIC_EFF_NEGATIVE = 1.2
REPORT_DELAY_CYCLES = 2  # command of cycle k -> the drive's report at SYNC k + 2


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x * x))) if len(x) else math.nan


def chatter(tau: np.ndarray, dt: float, cutoff_hz: float = CHATTER_HZ) -> tuple[float, float]:
    """(RMS above cutoff_hz, strongest frequency above it) of a torque signal."""
    x = np.asarray(tau, dtype=float)
    if len(x) < 4:
        return math.nan, math.nan
    x = x - x.mean()
    spec = np.fft.rfft(x)
    freqs = np.fft.rfftfreq(len(x), dt)
    power = np.abs(spec) ** 2
    # Parseval for a real signal: the one-sided bins count twice, but DC and Nyquist
    weight = np.full(len(power), 2.0)
    weight[0] = 1.0
    if len(x) % 2 == 0:
        weight[-1] = 1.0
    above = freqs > cutoff_hz
    if not above.any():
        return 0.0, math.nan
    total = float(np.sum(weight[above] * power[above])) / len(x) ** 2
    peak = float(freqs[above][np.argmax(power[above])])
    return math.sqrt(total), peak


def delivered_fraction(commanded: np.ndarray, delivered: np.ndarray) -> float:
    c = np.asarray(commanded, dtype=float)
    d = np.asarray(delivered, dtype=float)
    den = float(np.dot(c, c))
    return float(np.dot(d, c)) / den if den > 1e-12 else math.nan


def strides(phase: np.ndarray) -> float:
    """Completed strides in an unwrapped stride phase (strides)."""
    p = np.asarray(phase, dtype=float)
    return float(p[-1] - p[0]) if len(p) else 0.0


def stride_peak(x: np.ndarray, phase: np.ndarray) -> float:
    """Mean over the complete strides (integer steps of the unwrapped stride phase) of
    max |x| within each; the run's max |x| if not one stride is complete."""
    x, p = np.abs(np.asarray(x, dtype=float)), np.asarray(phase, dtype=float)
    if not len(x):
        return math.nan
    stride = np.floor(p - p[0]).astype(int)
    complete = stride < stride[-1]  # the last, unfinished stride is left out
    if not complete.any():
        return float(np.max(x))
    peaks = np.zeros(stride[-1])
    np.maximum.at(peaks, stride[complete], x[complete])
    return float(np.mean(peaks))


def hip_work(moment: np.ndarray, velocity: np.ndarray, dt: float) -> tuple[float, float]:
    """(positive, negative) work of a joint moment on the joint's motion (J)."""
    power = np.asarray(moment, dtype=float) * np.asarray(velocity, dtype=float)
    return float(np.sum(np.clip(power, 0.0, None)) * dt), float(
        np.sum(np.clip(power, None, 0.0)) * dt
    )


def metabolic_proxy(w_pos: float, w_neg: float, seconds: float) -> float:
    """Mean metabolic power (W) of positive and negative muscle work over `seconds`."""
    if seconds <= 0:
        return math.nan
    return (w_pos / METABOLIC_EFF_POSITIVE + abs(w_neg) / METABOLIC_EFF_NEGATIVE) / seconds


def timing_lag(
    reference: np.ndarray, signal: np.ndarray, dt: float, max_lag_s: float = 0.5
) -> float:
    """Lag (s) of `signal` behind `reference` at their cross-correlation peak."""
    r = np.asarray(reference, dtype=float) - np.mean(reference)
    s = np.asarray(signal, dtype=float) - np.mean(signal)
    n = len(r)
    if n < 4 or not (np.any(r) and np.any(s)):
        return math.nan
    m = min(int(max_lag_s / dt), n - 1)
    lags = np.arange(-m, m + 1)
    corr = [
        float(np.dot(r[: n - k], s[k:])) if k >= 0 else float(np.dot(r[-k:], s[: n + k]))
        for k in lags
    ]
    return float(lags[int(np.argmax(corr))] * dt)


def leg_measures(
    dt: float,
    tau: np.ndarray,
    assist_cmd: np.ndarray,
    *,
    delivered: np.ndarray | None = None,
    cuff: np.ndarray | None = None,
    cuff_power: np.ndarray | None = None,
    effort: dict[str, np.ndarray] | None = None,
    q: np.ndarray | None = None,
    q_motor: np.ndarray | None = None,
    backlash: float | None = None,
    tau_actual: np.ndarray | None = None,
    torque_limit: float | None = None,
) -> dict[str, Any]:
    """The per-leg `measures` object; what the data cannot give is left out.

    tau: commanded torque (Nm motor side); assist_cmd: w_A tau_A as applied (0 where
    assistance is off); delivered: torque reaching the link, motor side (simulator);
    cuff: cuff torque on the link; cuff_power: power from the link into the user;
    effort: "moment", "velocity" (the human hip's), "normative", "phase" (strides),
    "exo_on_user" (the cuff torque on the user's leg)."""
    out: dict[str, Any] = {}
    c_rms, c_hz = chatter(tau, dt)
    out["chatter_rms"] = _f(c_rms)
    out["chatter_hz"] = _f(c_hz)
    source = delivered if delivered is not None else tau
    out["delivered_fraction"] = _f(delivered_fraction(assist_cmd, source))
    out["assist_rms"] = _f(rms(assist_cmd))
    if torque_limit and len(tau):
        at_limit = np.abs(np.asarray(tau, dtype=float)) >= torque_limit * (1.0 - 1e-9)
        out["saturated_share"] = _f(float(np.mean(at_limit)))
    if cuff is not None:
        out["interaction_rms"] = _f(rms(cuff))
    if cuff_power is not None and len(cuff_power):
        out["assist_power_w"] = _f(float(np.mean(cuff_power)))
    if effort is not None and len(effort["moment"]):
        m, v = effort["moment"], effort["velocity"]
        n_strides = strides(effort["phase"])
        w_pos, w_neg = hip_work(m, v, dt)
        seconds = len(m) * dt
        out["moment_rms"] = _f(rms(m))
        out["moment_peak"] = _f(stride_peak(m, effort["phase"]))
        per = n_strides if n_strides > 0 else math.nan
        out["positive_work_j"] = _f(w_pos / per)
        out["negative_work_j"] = _f(w_neg / per)
        out["metabolic_proxy_w"] = _f(metabolic_proxy(w_pos, w_neg, seconds))
        out["exo_timing_s"] = _f(timing_lag(effort["normative"], effort["exo_on_user"], dt))
    if q is not None and q_motor is not None and backlash:
        out["play_usage"] = _f(rms(np.asarray(q) - np.asarray(q_motor)) / backlash)
    if tau_actual is not None and len(tau_actual) > REPORT_DELAY_CYCLES:
        # the row of cycle k holds the command of cycle k and the torque the drive
        # reported at SYNC k: that of the period before it, commanded in cycle k - 2
        d = REPORT_DELAY_CYCLES
        err = np.asarray(tau_actual)[d:] - np.asarray(tau)[:-d]
        err = err[np.isfinite(err)]
        out["tau_actual_rms_error"] = _f(rms(err)) if len(err) else None
    return out


def run_measures(
    params: Any,
    cols: dict[str, np.ndarray],
    sim: dict[str, dict[str, np.ndarray]] | None = None,
    skip_s: float = 2.0,
) -> dict[str, dict[str, Any]]:
    """`measures` by leg from a run's or a recording's columns (the recording's names,
    `t`, `tau_right`, ...) and, from the simulator, SimProbe.columns(). The first
    `skip_s` seconds (standing, the first strides) are left out."""
    t = np.asarray(cols["t"], dtype=float)
    if len(t) < 2:
        return {}
    dt = float(t[1] - t[0])
    start = int(np.searchsorted(t, t[0] + min(skip_s, (t[-1] - t[0]) / 2)))
    backlash = params.transparency.backlash
    out: dict[str, dict[str, Any]] = {}
    for leg in ("right", "left"):
        if f"tau_{leg}" not in cols:
            continue
        c = {k[: -len(leg) - 1]: np.asarray(v)[start:] for k, v in cols.items() if k.endswith(leg)}
        assist = c.get("assist")
        cmd = c["w"] * c["tau_a"] * (assist if assist is not None else 1.0)
        kw: dict[str, Any] = {
            "q": c.get("q"),
            "q_motor": c.get("q_motor"),
            "backlash": backlash,
            "torque_limit": params.control.torque_limit,
        }
        if "tau_actual" in c and np.any(np.isfinite(c["tau_actual"])):
            kw["tau_actual"] = c["tau_actual"]
        s = sim.get(leg) if sim else None
        if s is not None:
            s = {k: v[start : start + len(cmd)] for k, v in s.items()}
            kw.update(delivered=s["contact"], cuff=s["cuff"], cuff_power=s["user_power"])
            if np.any(s["moment"]):
                kw["effort"] = {
                    "moment": s["moment"],
                    "velocity": s["leg_velocity"],
                    "normative": s["normative"],
                    "phase": s["phase"],
                    "exo_on_user": -s["cuff"],
                }
        out[leg] = leg_measures(dt, c["tau"], cmd, **kw)
    return out
