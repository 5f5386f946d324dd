"""How fast each estimator lets go of legs that stop dead mid-stride: freezing of gait
(Nutt et al. 2011, "Freezing of gait: moving forward on a mysterious clinical
phenomenon", Lancet Neurol 10:734: episodes of seconds in which the feet stop as if
glued) or a stumble caught. No gait family stops this way: their stops take half a
stride (gait termination).

Both legs are held where they are (the family's own sensor noise on top) for 2 s, at
evenly spaced phases of one stride in the middle of the family's first steady run
(controller/gait_eval.py: frozen, freeze_points, freeze_withdrawal), through the control
law's JointLaw as the loop runs it. Printed per variant and family, over the phases and
seeds (worse leg): the time until w_A < 0.5 (median, worst), until w_A < 0.1 (worst),
and `pushed`, the largest assistance w_A (qpred - qhat) from 0.4 s after the freeze on
(the grace the idle figure of bench_gait.py gives a stop), in degrees.

    .venv/bin/python bench/bench_freeze.py [--seeds 0,1,2] [--phases 8] [--jobs 2]
                                           [--families steady,slow]
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.config import Params, apply_patch
from controller.gait_eval import Withdrawal, freeze_points, freeze_withdrawal, law_runner
from controller.sim.gait_families import family

VARIANTS = ("paper", "robust", "normalised")
FAMILIES = ("steady", "slow", "variability", "asymmetric", "noise_spikes", "stairs_up")


def task(job: tuple[str, str, int, int]) -> tuple[str, str, list[Withdrawal]]:
    variant, name, seed, phases = job
    runner = law_runner(apply_patch(Params(), {"oscillator": {"variant": variant}}))
    tr = family(name, seed)
    return variant, name, [freeze_withdrawal(runner, tr, k) for k in freeze_points(tr, phases)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--phases", type=int, default=8)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--families", default=",".join(FAMILIES))
    args = ap.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    names = args.families.split(",")
    jobs = [(v, f, s, args.phases) for v in VARIANTS for f in names for s in seeds]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as ex:
        results = list(ex.map(task, jobs))
    wall = time.perf_counter() - t0
    print(f"freezes of 2 s: {args.phases} phases x seeds {args.seeds}, wall {wall:.0f} s")
    head = f"{'variant':<11} {'family':<13} {'w<0.5 median':>12} {'worst':>7} "
    print(head + f"{'w<0.1 worst':>11} {'pushed worst':>12} {'pushed median':>13}")
    for v in VARIANTS:
        by_family = {n: [w for vv, f, res in results if vv == v and f == n for w in res]
                     for n in names}  # fmt: skip
        by_family["all"] = [w for ws in by_family.values() for w in ws]
        for name, ws in by_family.items():
            half = np.array([w.half for w in ws])
            off = np.array([w.off for w in ws])
            pushed = np.array([w.pushed for w in ws])
            print(
                f"{v:<11} {name:<13} {np.median(half):10.3f} s {half.max():5.3f} s "
                f"{off.max():9.3f} s {pushed.max():10.2f}° {np.median(pushed):11.2f}°"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
