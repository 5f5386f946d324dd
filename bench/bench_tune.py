"""Wall time of `exoassist tune`'s evaluation: candidates x trials x legs in one batch.

    .venv/bin/python bench/bench_tune.py [--candidates 300] [--duration 20] [--quick] [--jobs 2]

Prints the wall time of one generation (every candidate on the default suite) and the
throughput in pool-samples per second (one pool = one candidate on one trial and leg)
and in candidate-samples per second (all trials and legs of a candidate per sample).
Run it with `nice` on a shared machine; the figures depend on the load.
"""

from __future__ import annotations

import argparse
import time

from controller.config import Params, apply_patch
from controller.tuning import default_suite, search


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--candidates", type=int, default=300)
    ap.add_argument("--generations", type=int, default=1)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--jobs", type=int, default=1, help="processes (search(jobs=...))")
    args = ap.parse_args()
    # the batch search tunes the adaptive-oscillator gains: the robust variant's
    params = apply_patch(Params(), {"oscillator": {"variant": "robust"}})
    suite = default_suite(args.duration, quick=args.quick)
    samples = round(args.duration * params.control.rate_hz)
    pools = args.candidates * len(suite) * 2
    t0 = time.perf_counter()
    results = search(params, args.candidates, args.generations, seed=0, suite=suite, jobs=args.jobs)
    wall = time.perf_counter() - t0
    total = args.candidates * args.generations
    print(f"suite: {len(suite)} trials x 2 legs, {args.duration:g} s at 1 kHz ({samples} samples)")
    print(f"candidates: {total} ({args.generations} generation(s) of {args.candidates}), "
          f"{args.jobs} process(es)")  # fmt: skip
    print(f"wall time: {wall:.1f} s ({wall / args.generations:.1f} s per generation)")
    print(f"pool-samples/s: {pools * samples * args.generations / wall:.3g}")
    print(f"candidate-samples/s: {total * samples / wall:.3g}")
    print(f"best score: {results[0].figures.score:.3f}")


if __name__ == "__main__":
    main()
