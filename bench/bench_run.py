"""Bench: `exoassist run --scenario walk` speed and real-time timing.

    .venv/bin/python bench/bench_run.py [--duration 60] [--rt-duration 60] [--skip-rt]

1. Without --realtime: the real-time factor (controller seconds per wall second) with
   the CAN frames in the loop (SimulatedDrives on the virtual bus), and in the same run
   the same loop on the same plants without CAN (controller/sim.py PlantNetwork) as the
   baseline; the difference per cycle is what the drive layer costs.
2. With --realtime at 1 kHz: |period error| p50/p99/max and late cycles against the
   SPEC section 8 bar (p99 <= 200 us, <= 0.1 % of cycles more than 0.5 ms late).

Prints the machine load: on a shared 2-core machine the figures move with it.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.cli import main
from controller.config import Params
from controller.loop import ControlLoop
from controller.sim import PlantNetwork, build_joints, interaction_by_leg


def _run_cli(args: list[str]) -> tuple[dict, float]:
    with tempfile.TemporaryDirectory() as d:
        met = Path(d) / "m.json"
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            rc = main(["run", *args, "--metrics", str(met)])
        wall = time.perf_counter() - t0
        if rc != 0:
            raise SystemExit(f"exoassist run {' '.join(args)} exited {rc}")
        return json.loads(met.read_text()), wall


def _baseline(duration: float) -> float:
    """Wall seconds for the same loop and plants without CAN."""
    params = Params()
    joints = build_joints(params, "walk", duration)
    loop = ControlLoop(params, PlantNetwork(params, joints),
                       interaction=lambda: interaction_by_leg(joints))  # fmt: skip
    t0 = time.perf_counter()
    loop.run_for(duration)
    return time.perf_counter() - t0


def main_bench() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--rt-duration", type=float, default=60.0)
    ap.add_argument("--skip-rt", action="store_true")
    a = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start")

    m, wall = _run_cli(["--scenario", "walk", "--duration", str(a.duration)])
    cycles = m["loop"]["cycles"]
    base = _baseline(a.duration)
    rtf, rtf_base = a.duration / wall, a.duration / base
    us_can, us_base = wall / cycles * 1e6, base / cycles * 1e6
    print(f"run --scenario walk --duration {a.duration:g} (not paced), {cycles} cycles:")
    print(f"  with CAN (SimulatedDrives on the virtual bus): {wall:.2f} s wall, "
          f"real-time factor {rtf:.1f}x, {us_can:.0f} us/cycle "
          f"({'meets' if rtf >= 10 else 'MISSES'} the 10x bar)")  # fmt: skip
    print(f"  baseline, same loop and plants without CAN:    {base:.2f} s wall, "
          f"real-time factor {rtf_base:.1f}x, {us_base:.0f} us/cycle")  # fmt: skip
    print(f"  drive layer (frames, master, simulated drives): {us_can - us_base:.0f} us/cycle "
          f"= {(us_can - us_base) / us_can:.0%} of the cycle; ratio CAN/baseline "
          f"{us_can / us_base:.2f}")  # fmt: skip
    print(f"  load average after: {os.getloadavg()[0]:.2f}")

    if a.skip_rt:
        return
    m, wall = _run_cli(["--scenario", "walk", "--duration", str(a.rt_duration), "--realtime"])
    lp = m["loop"]
    pe = lp["period_error_us"]
    late_pct = 100.0 * lp["late_cycles"] / max(lp["cycles"], 1)
    ok = pe["p99"] <= 200.0 and late_pct <= 0.1
    print(f"run --scenario walk --duration {a.rt_duration:g} --realtime at {lp['rate_hz']:g} Hz:")
    print(f"  {lp['cycles']} cycles in {wall:.2f} s wall")
    print(f"  |period error| p50 {pe['p50']:.1f} us, p99 {pe['p99']:.1f} us, "
          f"max {pe['max']:.1f} us (bar: p99 <= 200 us)")  # fmt: skip
    print(f"  late cycles (> 0.5 ms): {lp['late_cycles']} = {late_pct:.3f} % (bar: <= 0.1 %), "
          f"worst lateness {lp['max_late_us']:.0f} us")  # fmt: skip
    cc = lp["cycle_cost_us"]
    print(f"  cycle computation p50 {cc['p50']:.0f} us, p99 {cc['p99']:.0f} us, "
          f"max {cc['max']:.0f} us")  # fmt: skip
    print(
        f"  SPEC section 8 timing bar: {'met' if ok else 'NOT met'}; "
        f"load average after: {os.getloadavg()[0]:.2f}"
    )


if __name__ == "__main__":
    main_bench()
