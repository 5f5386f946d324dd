"""`exoassist run`: the controller headless against the simulator (or real drives).

    exoassist run --duration S [--scenario NAME] [--drive MODE] [--realtime]
                  [--record OUT.csv] [--metrics OUT.json]

The loop runs in the calling thread, so a tool in the same process can
share the `virtual` bus. Without --realtime the cycles follow each other as fast as the
machine allows (SYNC-driven: the result is the same); with it they are paced at
control.rate_hz. With --hardware can the loop is always paced (real drives expect SYNC
at the 0x60C2 period); unpaced runs are for the simulator only.
Scenarios: controller/sim/exoskeleton.py SCENARIOS; drive modes: DRIVE_MODES
(passive, transparent, assist, stiff, or config: as configured). The transparency check
of the paper is `--scenario pendulum` with `--drive passive|transparent|stiff`; the
objective measure is `interaction_rms` of `--scenario walk` under passive, transparent
and assist (docs/control-loop.md). Exit 0 on success, 1 if any fault occurred.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from app.commands import CommandError, Interrupted
from app.progress import progress_bar
from controller.config import ConfigError, Params, apply_patch
from controller.loop import ControlLoop
from controller.measures import run_measures
from controller.metrics import leg_metrics
from controller.realtime import fifo_scheduling
from controller.recording import write_json_atomic
from controller.sim.exoskeleton import DRIVE_MODES, SCENARIOS, drive_mode_patch

DRAIN_EVERY = 500  # cycles between copies out of the telemetry ring (it holds 8192)
LONG_RUN_S = 10.0  # an unpaced run at least this long shows a progress bar on a terminal


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, required=True, help="seconds of control")
    parser.add_argument(
        "--scenario", choices=SCENARIOS, default="walk", help="what the simulated user does"
    )
    parser.add_argument(
        "--drive", choices=DRIVE_MODES, default="config",
        help="passive (zero torque), transparent, assist, stiff (sim: motor held), config",
    )  # fmt: skip
    parser.add_argument(
        "--realtime", action="store_true", help="sim: pace SYNC by the clock (can: always)"
    )
    parser.add_argument(
        "--record", type=Path, default=None, metavar="OUT.csv",
        help="per-cycle recording: OUT.csv, or OUT.csv.gz compressed for long trials",
    )  # fmt: skip
    parser.add_argument(
        "--metrics", type=Path, default=None, metavar="OUT.json", help="metrics JSON"
    )
    parser.add_argument("--subject", default=None, help="subject name for the recording")
    parser.add_argument(
        "--rt-priority", type=int, default=None, metavar="1..99",
        help="with --realtime: run the paced loop SCHED_FIFO at this priority (Linux, root)",
    )  # fmt: skip


class RunCollector:
    """Copies the signals the metrics need out of the loop's telemetry ring."""

    def __init__(self, loop: ControlLoop) -> None:
        self.loop = loop
        ring = loop.telemetry_ring
        self.names = ["t", "interaction_right", "interaction_left"]
        for leg in loop.leg_order:
            # the metrics' signals, then what controller/measures.py needs
            cols = ("q", "qhat", "qpred", "w", "omega", "tau", "q_motor", "tau_a", "tau_actual")
            self.names += [f"{c}_{leg}" for c in (*cols, "assist")]
        self.idx = [ring.index[n] for n in self.names if n in ring.index]
        self.names = [n for n in self.names if n in ring.index]
        self.chunks: list[np.ndarray] = []
        self.seq = ring.seq
        self.lost = 0
        self.on_rows: Callable[[int], None] | None = None  # a progress bar's advance

    def drain(self, _k: int = 0) -> None:
        rows, self.seq, lost = self.loop.telemetry_ring.since(self.seq)
        self.lost += lost
        if len(rows):
            self.chunks.append(rows[:, self.idx])
            if self.on_rows is not None:
                self.on_rows(len(rows))

    def on_cycle(self, k: int) -> None:
        if k % DRAIN_EVERY == DRAIN_EVERY - 1:
            self.drain()

    def columns(self) -> dict[str, np.ndarray]:
        data = np.concatenate(self.chunks) if self.chunks else np.zeros((0, len(self.names)))
        return {n: data[:, i] for i, n in enumerate(self.names)}


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def compute_metrics(loop: ControlLoop, cols: dict[str, np.ndarray]) -> dict[str, Any]:
    """The metrics JSON of `run` (docs/recordings.md)."""
    horizon = loop.params().assistance.horizon
    t = cols["t"]
    legs = {}
    taus = []
    for leg in loop.leg_order:
        legs[leg] = leg_metrics(
            t, cols[f"q_{leg}"], cols[f"qhat_{leg}"], cols[f"qpred_{leg}"],
            cols[f"w_{leg}"], cols[f"omega_{leg}"], horizon,
        )  # fmt: skip
        taus.append(cols[f"tau_{leg}"])
    inter = np.concatenate([cols["interaction_right"], cols["interaction_left"]])
    max_abs_tau = float(np.max(np.abs(np.concatenate(taus)))) if taus and len(t) else 0.0
    return {
        "legs": legs,
        "max_abs_tau": max_abs_tau,
        "interaction_rms": _finite_or_none(float(np.sqrt(np.mean(inter**2)))) if len(t) else None,
        "interaction_rms_by_leg": {
            leg: _finite_or_none(float(np.sqrt(np.mean(cols[f"interaction_{leg}"] ** 2))))
            for leg in loop.leg_order
            if len(t)
        },
        "loop": loop.loop_stats(),
        "faults": loop.faults,
        "samples": len(t),
    }


def run(args: argparse.Namespace, params: Params) -> int:
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise ConfigError("--duration must be a positive number of seconds")
    if args.drive == "stiff" and params.hardware.kind != "sim":
        raise ConfigError("--drive stiff holds the simulated motor: it needs --hardware sim")
    for path in (args.record, args.metrics):
        if path is not None and not path.parent.is_dir():
            raise ConfigError(f"folder does not exist: {path.parent}")
    params = apply_patch(params, drive_mode_patch(args.drive))

    from controller.hardware import DriveError, HardwareError, build_controller

    if args.rt_priority is not None and not 1 <= args.rt_priority <= 99:
        raise ConfigError("--rt-priority must be within 1..99")
    # With --rt-priority the whole run (and the threads started in it: the recorder's
    # flusher, the CAN trace's writer, started with the network) is SCHED_FIFO just
    # below the paced loop: a normal-priority thread preempted while holding the GIL
    # would stall the loop (priority inversion).
    background_prio = max(1, args.rt_priority - 1) if args.realtime and args.rt_priority else None
    scheduling = contextlib.ExitStack()
    scheduling.enter_context(fifo_scheduling(background_prio))
    try:
        loop, _hw = build_controller(
            params,
            scenario=args.scenario,
            duration=args.duration,
            drive_mode=args.drive,
            wall_clock=args.realtime,  # paced: late cycles reach the plant
            rt_priority=args.rt_priority,
        )
    except DriveError as exc:
        scheduling.close()
        raise CommandError(str(exc), code=1) from None
    except HardwareError as exc:  # no bus to open: one line, as serve says it
        scheduling.close()
        raise CommandError(str(exc)) from None
    except BaseException:
        scheduling.close()
        raise
    collector = RunCollector(loop)
    probe = _hw.sim.probe() if _hw.sim is not None else None

    def on_cycle(k: int) -> None:
        collector.on_cycle(k)
        if probe is not None:
            probe.sample(k)

    # app/cli.py turns SIGINT and SIGTERM into Interrupted: the run stops, the recording
    # is closed and the metrics of what ran are written, then it exits 130 or 143
    stopped_by: int | None = None
    # Not with --realtime: the bar writes to the terminal from the loop's thread, and a
    # terminal that blocks (scrolled back, paused with Ctrl-S) must not stall paced cycles.
    if not args.realtime and args.duration >= LONG_RUN_S:
        cycles = round(args.duration * params.control.rate_hz)
        collector.on_rows = scheduling.enter_context(progress_bar("run", cycles)).advance
    try:
        loop.bring_up()
        if args.record is not None:
            meta = {
                "subject": args.subject,
                "scenario": args.scenario,
                "drive": args.drive,
                "source": "cli",
                "command": "run",
            }
            loop.start_recording(args.record, meta)
        # real drives in CST expect SYNC at their 0x60C2 period: always paced on a bus
        paced = args.realtime or params.hardware.kind == "can"
        loop.run_for(args.duration, realtime=paced, on_cycle=on_cycle)
        collector.drain()
    except Interrupted as exc:
        stopped_by = exc.signum
        collector.drain()
    except KeyboardInterrupt:  # run from a thread that got no handler of app/cli.py
        stopped_by = signal.SIGINT
        collector.drain()
    except DriveError as exc:  # bring-up failed: the drives were left disabled
        raise CommandError(str(exc), code=1) from None
    finally:
        try:
            loop.stop_recording()
        finally:
            loop.close()  # zero torque, drives disabled, bus released
            scheduling.close()

    metrics = compute_metrics(loop, collector.columns())
    if _hw.sim is not None and loop.cycles:
        # mean power the device delivers to the user (W): < 0 when the user drags it
        # along (passive), ~0 when transparent, > 0 when the assistance does work
        seconds = loop.cycles * loop.dt
        work = _hw.sim.human_work()
        metrics["assist_power_w"] = {leg: -w / seconds for leg, w in work.items()}
    metrics["measures"] = run_measures(
        loop.params(), collector.columns(), probe.columns() if probe is not None else None
    )
    metrics["scenario"] = args.scenario
    metrics["drive"] = args.drive
    metrics["interrupted"] = stopped_by is not None
    if args.metrics is not None:
        write_json_atomic(args.metrics, metrics)
    _print_summary(metrics, args)
    if stopped_by is not None:
        return 128 + stopped_by
    return 1 if metrics["faults"] else 0


def _print_summary(m: dict[str, Any], args: argparse.Namespace) -> None:
    lp = m["loop"]
    pe = lp["period_error_us"]
    out = {
        "scenario": args.scenario,
        "drive": args.drive,
        "cycles": lp["cycles"],
        "interaction_rms": m["interaction_rms"],
        "max_abs_tau": m["max_abs_tau"],
        "late_cycles": lp["late_cycles"],
        "period_error_us": pe if lp["paced"] else "not paced",
        "faults": [f["reason"] for f in m["faults"]],
        "legs": m["legs"],
    }
    print(json.dumps(out, indent=1, default=str), file=sys.stdout)
