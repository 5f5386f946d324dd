"""Offline replay: recorded hip angles through the estimator and assistance law.

`exoassist replay IN.csv --out OUT.csv [--metrics OUT.json]` (app/commands/replay.py) is
a thin wrapper around `replay_file`. No web, no threads: the same `JointLaw` the control
loop runs, one per leg, fed sample by sample.

Input (checked before anything is written; every problem is a `ReplayInputError`):
- a header line and numbers only; `t` in s, `q_right` and/or `q_left` in rad (a file
  with one of them replays that leg, as a device with one hip: with no other angle to
  compare with it is told the hips alternate, controller/bilateral.py);
  `q_motor_right` / `q_motor_left` (rad, gear output side) are used for transparency
  when present, otherwise q_motor = q and the paper's transparency term (the damped
  one needs a motor), so tau_T is 0 and tau equals the weighted assistance; other
  columns are ignored (a recording of this product is a valid input);
- a last line cut short (no end of line) is dropped, as read_recording drops it after
  a crash, or refused when the input's sidecar says the recording was closed;
- at least two rows, every value finite, `t` strictly increasing and regular: every
  step within ±`JITTER` (25 %) of the median step (a real loop's measured timestamps
  jitter by well under that; a dropped sample makes a step of two periods and is
  refused, because the oscillators would see a phase jump).

The control period is the mean step of `t`. When the corresponding rate is within
`RATE_MATCH` (0.5 %) of the config's `control.rate_hz`, the config's rate is used, so a
recording made by the loop replays with exactly its period; otherwise the data's rate is
used (it must lie within the config's bounds, 50-2000 Hz). Metrics are computed on the
regular time base t0 + k/rate_hz.
"""

from __future__ import annotations

import contextlib
import gc
import math
import multiprocessing as mp
import os
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from operator import attrgetter
from pathlib import Path
from typing import Any

import numpy as np

from controller.bilateral import ALTERNATE, alternation
from controller.config import LEGS, ConfigError, Params, apply_patch
from controller.law import JointLaw
from controller.metrics import leg_metrics
from controller.recording import (
    SIGNALS_HEAD,
    SIGNALS_TAIL,
    RecordingError,
    RecordingWriter,
    json_text,
    load_numeric,
    read_header,
    read_meta,
    sidecar_path,
    write_temp,
)
from controller.recording.files import OutputPathError, check_output_paths
from controller.recording.reader import check_time, cut_partial_last, require_rows

JITTER = 0.25  # allowed deviation of one step of t from the median step (fraction)
RATE_MATCH = 0.005  # data rate within this fraction of control.rate_hz -> use the config's
PARALLEL_MIN_SAMPLES = 20_000  # below this a worker process costs more than it saves


class ReplayInputError(ValueError):
    """The input cannot be replayed; the message names the file and the problem."""


@dataclass
class ReplayInput:
    t: np.ndarray
    q: dict[str, np.ndarray]  # by leg
    q_motor: dict[str, np.ndarray]  # by leg (= q when the file has no q_motor column)
    q_motor_from: dict[str, str]  # by leg: the column used, or "q"

    @property
    def legs(self) -> list[str]:
        return [leg for leg in LEGS if leg in self.q]


def read_input(path: str | Path) -> ReplayInput:
    """Read and check a replay input file (see the module docstring)."""
    path = Path(path)
    complete = _closed(path)
    try:
        header, body = read_header(path, complete=complete)
        # as read_recording does: a cut last line is dropped, or refused when closed
        body = cut_partial_last(path, body, complete=complete)
    except RecordingError as exc:
        raise ReplayInputError(str(exc)) from None
    if "t" not in header:
        raise ReplayInputError(f"{path}: no 't' column (time in s)")
    legs = [leg for leg in LEGS if f"q_{leg}" in header]
    if not legs:
        raise ReplayInputError(f"{path}: needs a q_right and/or a q_left column (rad)")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise ReplayInputError(f"{path}: duplicate columns {', '.join(dup)}")
    use = ["t"]
    for leg in legs:
        use.append(f"q_{leg}")
        if f"q_motor_{leg}" in header:
            use.append(f"q_motor_{leg}")
    try:
        data = load_numeric(path, body, header, use)
    except RecordingError as exc:
        raise ReplayInputError(str(exc)) from None
    t = data["t"]
    try:
        require_rows(path, t)
    except RecordingError as exc:
        raise ReplayInputError(str(exc)) from None
    for name in use:
        bad = np.nonzero(~np.isfinite(data[name]))[0]
        if len(bad):
            raise ReplayInputError(
                f"{path}: line {bad[0] + 2}, column {name}: "
                f"{float(data[name][bad[0]])!r} is not finite"
            )
    try:  # a time read_recording would refuse in the replay's own output
        check_time(path, t)
    except RecordingError as exc:
        raise ReplayInputError(str(exc)) from None
    dt = np.diff(t)
    back = np.nonzero(dt <= 0)[0]
    if len(back):
        k = back[0]
        raise ReplayInputError(
            f"{path}: t is not strictly increasing at line {k + 3} "
            f"({float(t[k])!r} then {float(t[k + 1])!r})"
        )
    step = float(np.median(dt))
    off = np.nonzero(np.abs(dt - step) > JITTER * step)[0]
    if len(off):
        k = off[0]
        raise ReplayInputError(
            f"{path}: irregular sampling at line {k + 3}: step {dt[k] * 1e3:.4g} ms, median step "
            f"{step * 1e3:.4g} ms (allowed ±{JITTER:.0%}); resample the data or cut it there"
        )
    q = {leg: data[f"q_{leg}"] for leg in legs}
    q_motor = {leg: data.get(f"q_motor_{leg}", data[f"q_{leg}"]) for leg in legs}
    src = {leg: f"q_motor_{leg}" if f"q_motor_{leg}" in data else "q" for leg in legs}
    return ReplayInput(t=t, q=q, q_motor=q_motor, q_motor_from=src)


def _closed(path: Path) -> bool:
    """Whether the input's sidecar says it is a recording that was closed cleanly. Any
    CSV replays, with or without a sidecar: one that cannot be read counts as none."""
    try:
        return read_meta(path).get("complete") is True
    except RecordingError:
        return False


def replay_rate(t: np.ndarray, params: Params) -> float:
    """The control rate for a regular time column (see the module docstring)."""
    rate = (len(t) - 1) / (t[-1] - t[0])
    cfg = params.control.rate_hz
    return cfg if abs(rate - cfg) <= RATE_MATCH * cfg else float(rate)


def params_for(inp: ReplayInput, params: Params) -> Params:
    rate = replay_rate(inp.t, params)
    if rate == params.control.rate_hz:
        return params
    try:
        return apply_patch(params, {"control": {"rate_hz": rate}})
    except ConfigError as exc:
        raise ReplayInputError(
            f"the input's sample rate {rate:.6g} Hz is not usable: {exc}"
        ) from None


_HEAD = attrgetter(*SIGNALS_HEAD)
_TAIL = attrgetter(*SIGNALS_TAIL)


@contextlib.contextmanager
def _no_gc():
    """The replay allocates ~10^5 acyclic objects per leg; the cyclic collector would
    rescan the growing list of outputs again and again (about 10 % of the run)."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was:
            gc.enable()


def run_leg(
    law: JointLaw, q: np.ndarray, q_motor: np.ndarray, hips: Sequence[int] | None = None
) -> dict[str, np.ndarray]:
    """Step `law` through a leg's samples; the recording's signals as arrays (no suffix).
    `hips`: whether the hips alternate or move together at each sample
    (controller/bilateral.py; None: there is no other hip)."""
    step = law.step
    n1 = law.params.oscillator.n + 1
    nan_alpha = (math.nan,) * n1
    names = [*SIGNALS_HEAD, *(f"alpha{i}" for i in range(n1)), *SIGNALS_TAIL]
    alt = [ALTERNATE] * len(q) if hips is None else hips
    with _no_gc():
        outs = [
            step(a, b, None, c) for a, b, c in zip(q.tolist(), q_motor.tolist(), alt, strict=True)
        ]
        rows = [_HEAD(o) + (o.alpha if len(o.alpha) == n1 else nan_alpha) + _TAIL(o) for o in outs]
        del outs
        block = np.array(rows, dtype=np.float64).reshape(len(rows), len(names))
        del rows
    return {name: block[:, k] for k, name in enumerate(names)}


@dataclass
class ReplayResult:
    params: Params
    legs: list[str]
    arrays: dict[str, np.ndarray]  # by recording column name
    metrics: dict[str, Any]


def _leg_signals(
    params: Params, leg: str, q: np.ndarray, q_motor: np.ndarray, hips: list[int] | None
) -> dict[str, np.ndarray]:
    """One leg from its initial state (module level so that a worker process can run it)."""
    return run_leg(JointLaw(params, leg, hip=True), q, q_motor, hips)


def _worker_allowed(samples: int, legs: int) -> bool:
    """Replay the second leg in a forked process? Only where that is safe and pays off:
    two legs, enough samples to amortise the fork (~20 ms), two usable cores, no other
    thread in this process (forking a threaded process can deadlock the child), and
    EXOASSIST_REPLAY_WORKERS not set to 0."""
    if legs < 2 or samples < PARALLEL_MIN_SAMPLES:
        return False
    if os.environ.get("EXOASSIST_REPLAY_WORKERS", "1").strip() == "0":
        return False
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return cores >= 2 and threading.active_count() == 1 and "fork" in mp.get_all_start_methods()


def _run_legs(prm: Params, inp: ReplayInput) -> dict[str, dict[str, np.ndarray]]:
    """Every leg's signals. Whether the hips alternate or move together depends on the
    two angles alone (computed first, as the loop's ControlLaw does sample by sample);
    beyond that the legs are independent, so with two usable cores the last leg runs in
    a forked worker while this process runs the others: the same code on the same
    floats, so the result is identical to running them one after the other."""
    legs = inp.legs
    alt = (
        alternation(inp.q["right"], inp.q["left"], 1.0 / prm.control.rate_hz)
        if "right" in legs and "left" in legs
        else None
    )
    # a leg without motor angles has no motor to make transparent: the paper's term,
    # K_T (q - q), is then zero as documented, where the damped one would still shift
    # its set-point and feed friction forward for a motor that is not there
    motorless = apply_patch(prm, {"transparency": {"variant": "paper"}})
    by_leg = {leg: motorless if inp.q_motor_from[leg] == "q" else prm for leg in legs}
    if not _worker_allowed(len(inp.t), len(legs)):
        return {
            leg: _leg_signals(by_leg[leg], leg, inp.q[leg], inp.q_motor[leg], alt) for leg in legs
        }
    *here, there = legs
    try:
        pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("fork"))
    except OSError:
        return {
            leg: _leg_signals(by_leg[leg], leg, inp.q[leg], inp.q_motor[leg], alt) for leg in legs
        }
    with pool:
        future = pool.submit(
            _leg_signals, by_leg[there], there, inp.q[there], inp.q_motor[there], alt
        )
        out = {
            leg: _leg_signals(by_leg[leg], leg, inp.q[leg], inp.q_motor[leg], alt) for leg in here
        }
        try:
            out[there] = future.result()
        except BrokenProcessPool:  # the worker died (out of memory, killed): do it here
            out[there] = _leg_signals(by_leg[there], there, inp.q[there], inp.q_motor[there], alt)
    return {leg: out[leg] for leg in legs}


def replay(inp: ReplayInput, params: Params) -> ReplayResult:
    """Run the law over the input (pure compute, no I/O)."""
    prm = params_for(inp, params)
    arrays: dict[str, np.ndarray] = {"t": inp.t}
    legs_metrics: dict[str, Any] = {}
    n = len(inp.t)
    rate = prm.control.rate_hz
    t_reg = inp.t[0] + np.arange(n) / rate
    signals = _run_legs(prm, inp)
    for leg in inp.legs:
        sig = signals[leg]
        arrays.update({f"{name}_{leg}": v for name, v in sig.items()})
        legs_metrics[leg] = leg_metrics(
            t_reg, sig["q"], sig["qhat"], sig["qpred"], sig["w"], sig["omega"],
            prm.assistance.horizon,
        )  # fmt: skip
    metrics = {
        "legs": legs_metrics,
        "rate_hz": rate,
        "samples": n,
        "duration": float(inp.t[-1] - inp.t[0]),
        "q_motor": dict(inp.q_motor_from),
        "variant": prm.oscillator.variant,
        "n": prm.oscillator.n,
    }
    return ReplayResult(params=prm, legs=inp.legs, arrays=arrays, metrics=metrics)


def write_outputs(
    result: ReplayResult,
    out_path: str | Path,
    metrics_path: str | Path | None,
    meta: Mapping[str, Any] | None = None,
) -> None:
    """OUT.csv (+ OUT.meta.json) and the metrics JSON, all or nothing: everything is
    written under temporary names first and renamed at the end, so on any error the
    files that were there before are untouched and no new file appears."""
    out_path = Path(out_path)
    mpath = Path(metrics_path) if metrics_path is not None else None
    body = {"config": result.params, "source": "replay", **(meta or {})}
    body["metrics"] = result.metrics
    metrics_tmp = None
    try:
        if mpath is not None:
            metrics_tmp = write_temp(mpath, json_text(result.metrics))
        with RecordingWriter(
            out_path, result.params.oscillator.n, result.legs, body, atomic=True
        ) as rec:
            rec.write_block(result.arrays)
        if metrics_tmp is not None and mpath is not None:
            os.replace(metrics_tmp, mpath)
            metrics_tmp = None
    finally:
        if metrics_tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(metrics_tmp)


def check_outputs(in_path: Path, out_path: Path, metrics_path: Path | None) -> None:
    """Refuse output paths that would overwrite the input, its sidecar or each other, or
    that lie in a folder that does not exist (before any computing)."""
    out_sidecar = sidecar_path(out_path)
    if metrics_path is not None and metrics_path.resolve() == out_sidecar.resolve():
        raise ReplayInputError(
            f"the outputs collide: {out_path} writes its sidecar {out_sidecar}; "
            "choose another --metrics path"
        )
    targets = [out_path, out_sidecar] + ([metrics_path] if metrics_path else [])
    try:
        check_output_paths(targets, [in_path])
    except OutputPathError as exc:
        raise ReplayInputError(str(exc)) from None


def replay_file(
    in_path: str | Path,
    out_path: str | Path,
    metrics_path: str | Path | None,
    params: Params,
) -> dict[str, Any]:
    """Read, check, replay and write; returns the metrics. Raises ReplayInputError on bad
    input (nothing written) and OSError if writing fails (nothing left behind)."""
    in_path, out_path = Path(in_path), Path(out_path)
    mpath = Path(metrics_path) if metrics_path is not None else None
    check_outputs(in_path, out_path, mpath)
    inp = read_input(in_path)
    result = replay(inp, params)
    write_outputs(result, out_path, mpath, {"input": str(in_path)})
    return result.metrics
