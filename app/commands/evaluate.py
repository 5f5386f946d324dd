"""`exoassist evaluate`: the objective measures of passive, transparent and assisted
walking side by side, and the paper's pendulum check.

    exoassist evaluate [--scenario NAME] [--duration S] [--json OUT.json]
                       [--figure FIG.png] [--recording REC.csv ...]
                       [--grid KEY=V1,V2,... ...]

On the simulator (the default) it runs the scenario three times through the real loop
and the simulated drives: drive passive (zero torque, backdriven), transparent, and
transparent + assistance on both legs; then the pendulum released 20° from its
equilibrium, passive and transparent (the paper's Fig. 1b). With --recording it takes
recordings instead (from real drives: what needs no cuff sensor). The measures are
controller/measures.py's; one table on stdout, the same figures as JSON with --json,
and a figure with --figure. With --grid (repeatable, e.g. `--grid transparency.k_t=10,20,40
--grid assistance.k_a=0.3,0.5`) it runs transparent and assisted walking for every
combination of the values (passive once per plant) and prints one row per combination with the
targets' figures. Exit 1 if a run faulted.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from app.commands import CommandError
from controller.config import ConfigError, Params, apply_patch, deep_merge, parse_override
from controller.measures import run_measures
from controller.sim.exoskeleton import PENDULUM_DEFLECTION, SCENARIOS, drive_mode_patch

MODES = ("passive", "transparent", "assist")
FIGURE_FORMATS = ("png", "pdf", "svg")  # as `exoassist report` draws
PENDULUM_S = 6.0
# the table's rows: (key, label, format)
ROWS = (
    ("interaction_rms", "cuff torque RMS (Nm)", "{:.3f}"),
    ("chatter_rms", "chatter >5 Hz (Nm motor)", "{:.4f}"),
    ("chatter_hz", "chatter frequency (Hz)", "{:.1f}"),
    ("delivered_fraction", "delivered fraction", "{:.3f}"),
    ("assist_power_w", "power into user (W)", "{:.2f}"),
    ("moment_rms", "hip moment RMS (Nm)", "{:.2f}"),
    ("moment_peak", "hip moment peak (Nm)", "{:.2f}"),
    ("positive_work_j", "positive work / stride (J)", "{:.2f}"),
    ("negative_work_j", "negative work / stride (J)", "{:.2f}"),
    ("metabolic_proxy_w", "metabolic proxy (W)", "{:.2f}"),
    ("exo_timing_s", "exo vs normative lag (s)", "{:.3f}"),
    ("play_usage", "play usage (RMS/b)", "{:.2f}"),
    ("saturated_share", "at the torque limit", "{:.1%}"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=SCENARIOS, default="walk")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per mode")
    parser.add_argument("--json", type=Path, default=None, metavar="OUT.json")
    parser.add_argument("--figure", type=Path, default=None, metavar="FIG.png")
    parser.add_argument(
        "--recording", type=Path, action="append", default=[], metavar="REC.csv",
        help="evaluate recordings instead of simulating (repeatable)",
    )  # fmt: skip
    parser.add_argument(
        "--grid", action="append", default=[], metavar="KEY=V1,V2,...",
        help="simulate every combination of these config values (repeatable)",
    )  # fmt: skip


# the grid's columns: (summary key or measure, label, format)
GRID_COLUMNS = (
    ("chatter_transparent", "chatter T (Nm)", "{:.4f}"),
    ("chatter_assist", "chatter A (Nm)", "{:.4f}"),
    ("cuff_transparent_over_passive", "cuff T/P", "{:.3f}"),
    ("delivered_fraction", "delivered", "{:.3f}"),
    ("positive_work_change", "pos. work", "{:+.1%}"),
    ("peak_moment_change", "peak moment", "{:+.1%}"),
    ("metabolic_assist_w", "metab. A (W)", "{:.1f}"),
)


def parse_grid(specs: list[str], params: Params) -> list[dict[str, Any]]:
    """`KEY=V1,V2,...` options -> every combination as a list of --set patches, each
    checked against the config's validation before anything runs."""
    import itertools

    axes: list[list[tuple[str, dict[str, Any]]]] = []
    for spec in specs:
        key, sep, values = spec.partition("=")
        if not sep or not key.strip() or not values.strip():
            raise ConfigError(f"--grid {spec}: expected KEY=V1,V2,...")
        axis = []
        for v in values.split(","):
            text = f"{key.strip()}={v.strip()}"
            try:
                patch = parse_override(text)
                apply_patch(params, patch)
            except ConfigError as exc:
                raise ConfigError(f"--grid {text}: {exc}") from None
            axis.append((text, patch))
        axes.append(axis)
    combos = []
    for choice in itertools.product(*axes):
        merged: dict[str, Any] = {}
        for _text, p in choice:
            merged = deep_merge(merged, p)
        combos.append({"set": [text for text, _ in choice], "patch": merged})
    return combos


def simulate(params: Params, scenario: str, duration: float, mode: str) -> dict[str, Any]:
    """One run through the loop and the simulated drives: measures, series, faults."""
    from app.commands.run import RunCollector
    from controller.hardware import build_controller

    p = apply_patch(params, drive_mode_patch(mode))
    loop, hw = build_controller(p, scenario=scenario, duration=duration, drive_mode=mode)
    collector = RunCollector(loop)
    probe = hw.sim.probe()

    def on_cycle(k: int) -> None:
        collector.on_cycle(k)
        probe.sample(k)

    try:
        loop.run_for(duration, on_cycle=on_cycle)
        collector.drain()
    finally:
        loop.close()
    cols, sim = collector.columns(), probe.columns()
    return {
        "measures": run_measures(p, cols, sim),
        "faults": [f["reason"] for f in loop.faults],
        "late_syncs": hw.sim.bus.clock.late_syncs if hw.sim.bus.clock is not None else 0,
        "series": {"cols": cols, "sim": sim},
    }


def pendulum(params: Params, mode: str, duration: float = PENDULUM_S) -> dict[str, Any]:
    """The link released 20° beyond its equilibrium (the paper's Fig. 1b): where it comes
    to rest, how far it swings through the equilibrium."""
    from app.commands.run import RunCollector
    from controller.hardware import build_controller
    from controller.sim.exoskeleton import PENDULUM_RELEASE_S
    from controller.sim.plant import eccentric_equilibrium

    p = apply_patch(params, drive_mode_patch(mode))
    loop, _hw = build_controller(p, scenario="pendulum", duration=duration, drive_mode=mode)
    collector = RunCollector(loop)
    try:
        loop.run_for(duration, on_cycle=collector.on_cycle)
        collector.drain()
    finally:
        loop.close()
    cols = collector.columns()
    t, q = cols["t"], cols["q_right"]
    q_eq = eccentric_equilibrium(p.sim)
    after = t >= PENDULUM_RELEASE_S
    return {
        "rest_error_deg": float(math.degrees(np.mean(q[-500:]) - q_eq)),
        "overshoot_deg": float(math.degrees(q_eq - np.min(q[after]))),
        "release_deg": math.degrees(PENDULUM_DEFLECTION),
        "faults": [f["reason"] for f in loop.faults],
        "series": {"t": t, "q": q},
    }


def _mean_legs(measures: dict[str, dict[str, Any]], key: str) -> float | None:
    vals = [float(v) for m in measures.values() if (v := m.get(key)) is not None]
    return float(np.mean(vals)) if vals else None


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a is not None and b not in (None, 0.0) else None


def summary(runs: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The comparisons the targets are stated in (the transparency and assistance targets)."""
    m = {mode: r["measures"] for mode, r in runs.items()}

    def g(mode: str, key: str) -> float | None:
        return _mean_legs(m[mode], key) if mode in m else None

    out: dict[str, Any] = {
        "cuff_transparent_over_passive": _ratio(
            g("transparent", "interaction_rms"), g("passive", "interaction_rms")
        ),
        "chatter_transparent": g("transparent", "chatter_rms"),
        "chatter_assist": g("assist", "chatter_rms"),
        "delivered_fraction": g("assist", "delivered_fraction"),
    }
    work = _ratio(g("assist", "positive_work_j"), g("transparent", "positive_work_j"))
    out["positive_work_change"] = None if work is None else work - 1.0
    peak = _ratio(g("assist", "moment_peak"), g("transparent", "moment_peak"))
    out["peak_moment_change"] = None if peak is None else peak - 1.0
    return out


def _table(columns: dict[str, dict[str, dict[str, Any]]]) -> str:
    names = list(columns)
    width = max(12, *(len(n) for n in names))
    lines = ["measure (mean of legs)".ljust(30) + "".join(n.rjust(width + 2) for n in names)]
    for key, label, fmt in ROWS:
        cells = []
        for n in names:
            v = _mean_legs(columns[n], key)
            cells.append((fmt.format(v) if v is not None else "-").rjust(width + 2))
        if any(c.strip() != "-" for c in cells):
            lines.append(label.ljust(30) + "".join(cells))
    return "\n".join(lines)


def _jsonable(result: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in result.items() if k != "series"}


def check_outputs(args: argparse.Namespace) -> None:
    """Refuse --json and --figure paths that cannot be written or would replace an input
    (a --recording, its sidecar or trace) or each other, before any work: a bad path
    must not cost a simulation, nor leave the JSON written and the figure not."""
    from controller.recording.files import OutputPathError, check_output_paths

    if args.json is not None and args.json.suffix.lower() != ".json":
        raise CommandError(f"{args.json}: --json must name a .json file")
    if args.figure is not None and args.figure.suffix.lower().lstrip(".") not in FIGURE_FORMATS:
        raise CommandError(f"{args.figure}: --figure must end in .{', .'.join(FIGURE_FORMATS)}")
    outputs = [p for p in (args.json, args.figure) if p is not None]
    try:
        check_output_paths(outputs, args.recording)
    except OutputPathError as exc:
        raise CommandError(str(exc)) from None


def evaluate_recordings(paths: list[Path], params: Params) -> dict[str, dict[str, Any]]:
    """The measures of each recording, by file name; a CommandError (exit 2) naming
    the file for one that cannot be read or has fewer than two rows."""
    from controller.recording import RecordingError, read_recording
    from controller.recording.reader import require_rows

    recs: dict[str, dict[str, Any]] = {}
    for path in paths:
        try:
            data, _meta = read_recording(path)
            require_rows(path, data["t"])
        except RecordingError as exc:
            raise CommandError(str(exc)) from None
        recs[path.name] = {"measures": run_measures(params, data), "faults": []}
    return recs


def run(args: argparse.Namespace, params: Params) -> int:
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError("--duration must be a positive number of seconds")
    check_outputs(args)
    out: dict[str, Any] = {"scenario": args.scenario, "duration_s": args.duration}
    results: dict[str, dict[str, Any]]
    pend: dict[str, dict[str, Any]] | None = None  # simulated runs only
    if args.recording:
        recs = evaluate_recordings(args.recording, params)
        out["recordings"] = {k: _jsonable(v) for k, v in recs.items()}
        print(_table({k: v["measures"] for k, v in recs.items()}))
        results = recs
    elif args.grid:
        if params.hardware.kind != "sim":
            raise ConfigError("evaluate simulates: --hardware sim, or give --recording")
        results = _run_grid(args, params, out)
    else:
        if params.hardware.kind != "sim":
            raise ConfigError("evaluate simulates: --hardware sim, or give --recording")
        # the runs' own summaries are not wanted on stdout, only the table
        with contextlib.redirect_stdout(io.StringIO()):
            results = {m: simulate(params, args.scenario, args.duration, m) for m in MODES}
            pend = {m: pendulum(params, m) for m in ("passive", "transparent")}
        out["modes"] = {m: _jsonable(r) for m, r in results.items()}
        out["summary"] = summary(results)
        out["pendulum"] = {m: _jsonable(r) for m, r in pend.items()}
        print(_table({m: r["measures"] for m, r in results.items()}))
        print()
        print(json.dumps({"summary": out["summary"], "pendulum": out["pendulum"]}, indent=1))
    try:
        _write_outputs(args, out, results, pend, params)
    except OSError as exc:
        raise CommandError(f"cannot write: {exc}", code=1) from None
    faults = [f for r in results.values() for f in r["faults"]]
    return 1 if faults else 0


def _write_outputs(
    args: argparse.Namespace,
    out: dict[str, Any],
    results: dict[str, dict[str, Any]],
    pend: dict[str, dict[str, Any]] | None,
    params: Params,
) -> None:
    """The JSON and the figure, each written atomically (temporary file, rename)."""
    from controller.recording import write_json_atomic

    if args.json is not None:
        write_json_atomic(args.json, out)
    if args.figure is not None and not args.grid:
        _figure(args.figure, results, pend, params)
        print(f"wrote {args.figure}")


def _run_grid(args: argparse.Namespace, params: Params, out: dict[str, Any]) -> dict[str, Any]:
    """Every combination, transparent and assisted, one row each; passive once per
    plant (a zero-torque drive runs no law: only the simulator's settings and the
    rate change it, so a grid over gains shares one passive run)."""
    from app.progress import progress_bar

    combos = parse_grid(args.grid, params)
    rows: list[dict[str, Any]] = []
    results: dict[str, dict[str, Any]] = {}
    patched = [apply_patch(params, c["patch"]) for c in combos]
    keys = [_plant_key(p) for p in patched]
    passives: dict[str, dict[str, Any]] = {}
    with progress_bar("evaluate", total=len(set(keys)) + 2 * len(combos)) as bar:
        for c, p, key in zip(combos, patched, keys, strict=True):
            if key not in passives:
                with contextlib.redirect_stdout(io.StringIO()):
                    passives[key] = simulate(p, args.scenario, args.duration, "passive")
                bar.advance(1)
            passive = passives[key]
            results.setdefault("passive", passive)
            runs = {"passive": passive}
            for mode in ("transparent", "assist"):
                with contextlib.redirect_stdout(io.StringIO()):
                    runs[mode] = simulate(p, args.scenario, args.duration, mode)
                bar.advance(1)
            figures = summary(runs)
            figures["metabolic_assist_w"] = _mean_legs(
                runs["assist"]["measures"], "metabolic_proxy_w"
            )
            label = " ".join(c["set"])
            results[label] = {"faults": runs["transparent"]["faults"] + runs["assist"]["faults"]}
            rows.append({"set": c["set"], "summary": figures, "faults": results[label]["faults"]})
    out["grid"] = rows
    width = max(len(" ".join(r["set"])) for r in rows)
    print("".ljust(width) + "".join(f"{label:>15}" for _, label, _ in GRID_COLUMNS))
    for r in rows:
        cells = []
        for key, _, fmt in GRID_COLUMNS:
            v = r["summary"].get(key)
            cells.append(f"{fmt.format(v) if v is not None else '-':>15}")
        flag = "  FAULT" if r["faults"] else ""
        print(" ".join(r["set"]).ljust(width) + "".join(cells) + flag)
    print("lower is better but for delivered (higher); targets: chatter T <= 0.01, A <= 0.02,")
    print("cuff T/P <= 0.25, delivered >= 0.8, pos. work <= -15 %, peak moment <= 0")
    return results


def _plant_key(p: Params) -> str:
    """What a passive run depends on: the simulated plant and user, and the rate."""
    return f"{p.control.rate_hz}|{p.sim.model_dump_json()}"


def _figure(
    path: Path,
    results: dict[str, dict[str, Any]],
    pend: dict[str, dict[str, Any]] | None,
    params: Params,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(13, 8))
    dt = 1.0 / params.control.rate_hz
    window = slice(-round(3.0 / dt), None)  # the last 3 s
    for mode, r in results.items():
        series = r.get("series")
        if series is None:
            continue
        cols, sim = series["cols"], series["sim"]
        t = cols["t"][window]
        if sim.get("right") is not None:
            axes[0, 0].plot(t, sim["right"]["cuff"][window], label=mode)
            axes[0, 1].plot(t, sim["right"]["moment"][window], label=f"{mode}: M_bio")
        tau = cols["tau_right"] - np.mean(cols["tau_right"])
        spec = np.abs(np.fft.rfft(tau)) / len(tau)
        f = np.fft.rfftfreq(len(tau), dt)
        axes[1, 0].semilogy(f, spec + 1e-9, label=mode)
    if results:
        first = next(iter(results.values())).get("series")
        if first is not None and first["sim"].get("right") is not None:
            t = first["cols"]["t"][window]
            axes[0, 1].plot(t, first["sim"]["right"]["normative"][window], "k--", label="M_n")
    axes[0, 0].set(title="cuff torque, right hip", xlabel="t (s)", ylabel="Nm")
    axes[0, 1].set(title="biological hip moment, right", xlabel="t (s)", ylabel="Nm (flexion +)")
    axes[1, 0].set(
        title="commanded torque spectrum", xlabel="Hz", ylabel="Nm motor side", xlim=(0, 60)
    )
    axes[1, 0].axvline(5.0, color="grey", lw=0.8)
    if pend:
        for mode, r in pend.items():
            axes[1, 1].plot(r["series"]["t"], np.degrees(r["series"]["q"]), label=mode)
        axes[1, 1].axhline(math.degrees(params.sim.com_angle), color="k", ls=":", lw=0.8)
    axes[1, 1].set(title="pendulum released 20° (paper Fig. 1b)", xlabel="t (s)", ylabel="q (°)")
    for ax in axes.flat:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        _save_atomic(fig, path)
    finally:
        plt.close(fig)


def _save_atomic(fig: Any, path: Path) -> None:
    """Save under a temporary name next to `path`, then rename: never half a figure."""
    import os
    import tempfile

    from controller.recording import FILE_MODE, temp_prefix

    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path), suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format=path.suffix.lower().lstrip("."), dpi=100)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
