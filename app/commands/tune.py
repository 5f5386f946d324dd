"""`exoassist tune`: search the oscillator's learning gains and bounds on synthetic gait.

The paper tuned its gains on synthetic gait patterns of a person walking at variable
speed; this command does the same with controller/tuning.py: a suite of trials (starts
at 0.4-1.8 m/s, speed steps, a stop and restart, an asymmetric gait, starts from half
and twice the true ω), every candidate on every trial and leg in one numpy batch, a
documented score (docs/oscillators.md). The result is a TOML file with only the
sections and keys it tunes, loadable with `--config` (other keys take their defaults)
or merged into a full config.

    exoassist tune --candidates 200 --generations 3 --seed 0 --out tuned.toml
    exoassist tune --quick --out /tmp/t.toml          # short trials, a smoke test
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import tomli_w

from app.commands import CommandError
from app.progress import progress_bar
from controller.config import Params, apply_patch, deep_merge, load_params
from controller.tuning import (
    SEARCH_SPACE,
    Figures,
    chunk_sizes,
    default_suite,
    evaluate,
    search,
    tuned_sections,
)

COMMON_FLAGS = ("config", "set")  # synthetic gait only: no hardware
log = logging.getLogger("exoassist.tune")
SEARCH_CHUNK = 400  # candidates evaluated in one numpy batch


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--candidates", type=int, default=200, help="candidates per generation")
    parser.add_argument("--generations", type=int, default=3, help="rounds of the search")
    parser.add_argument("--seed", type=int, default=0, help="search and gait seed")
    parser.add_argument("--out", default="tuned.toml", help="config file to write")
    parser.add_argument("--quick", action="store_true", help="fewer, shorter trials")
    parser.add_argument("--duration", type=float, default=None, help="trial length, s")
    parser.add_argument("--top", type=int, default=5, help="best candidates to print")
    parser.add_argument(
        "--jobs", type=int, default=1, help="processes for the search (same results as 1)"
    )
    parser.add_argument(
        "--only",
        default=None,
        help=f"comma-separated subset of the search space ({', '.join(SEARCH_SPACE)})",
    )


def _row(label: str, f: Figures) -> str:
    return (
        f"{label:<10} {f.score:7.3f} {f.onset:6.2f} {f.onset_worst:6.2f} {f.rms_pred:6.2f} "
        f"{f.assist_err:6.2f} {f.f_err:6.2f} {f.standing:8.4f} {f.recovery:6.2f}"
    )


HEADER = (
    f"{'':<10} {'score':>7} {'onset':>6} {'worst':>6} {'pred°':>6} {'asst°':>6} "
    f"{'f %':>6} {'standing':>8} {'recov':>6}\n"
    f"{'better:':<10} {'lower':>7} {'lower':>6} {'lower':>6} {'lower':>6} {'lower':>6} "
    f"{'lower':>6} {'lower':>8} {'lower':>6}"
)
LEGEND = (
    "every column: lower is better. onset, worst: strides until assistance (mean, worst "
    "trial); pred°: prediction RMS in steady walking; asst°: the same weighted by w_A; "
    "f %: stride-frequency error; standing: assistance standing / walking (RMS); "
    "recov: strides back on track after a speed step"
)


def run(args: argparse.Namespace, params: Params) -> int:
    if args.candidates < 1 or args.generations < 1:
        raise CommandError("--candidates and --generations must be >= 1")
    if args.jobs < 1:
        raise CommandError("--jobs must be >= 1")
    if params.oscillator.variant == "normalised":
        raise CommandError(
            "tune searches the adaptive-oscillator gains of the paper and robust variants; "
            "the normalised variant's parameters are chosen by bench/bench_gait.py"
        )
    names = list(SEARCH_SPACE)
    if args.only:
        names = [x.strip() for x in args.only.split(",") if x.strip()]
        unknown = [x for x in names if x not in SEARCH_SPACE]
        if unknown:
            raise CommandError(f"--only: unknown parameter(s) {unknown}")
    duration = args.duration or (10.0 if args.quick else 20.0)
    suite = default_suite(duration, seed=args.seed, quick=args.quick)
    rows = len(suite) * 2
    n_samples = round(duration * params.control.rate_hz)
    log.info(
        "%d candidates x %d generations, %d trials x 2 legs of %g s at %g Hz "
        "(%d pools in a batch, %d samples)",
        args.candidates, args.generations, len(suite), duration, params.control.rate_hz,
        args.candidates * rows, n_samples,
    )  # fmt: skip
    t0 = time.perf_counter()
    # evaluate() runs per batch: its samples count once per batch (+ the check below)
    first = len(chunk_sizes(args.candidates, SEARCH_CHUNK, args.jobs))
    batches = args.generations * first + 1
    with progress_bar("tune", total=batches * n_samples) as bar:
        results = search(
            params,
            candidates=args.candidates,
            generations=args.generations,
            seed=args.seed,
            suite=suite,
            names=names,
            chunk=SEARCH_CHUNK,
            progress=log.info,
            on_samples=bar.advance,
            jobs=args.jobs,
        )
        wall = time.perf_counter() - t0
        # the file holds rounded values: judge what is written, never worse than the start
        sections = tuned_sections(results[0].params, names)
        written = apply_patch(params, sections)
        start_fig, written_fig = evaluate([params, written], suite, on_samples=bar.advance)
    if written_fig.score > start_fig.score:
        sections = tuned_sections(params, names)
        written, written_fig = params, start_fig
        log.warning("no candidate beat the starting point; writing it unchanged")
    out = Path(args.out)
    header = (
        "# exoassist tune: learning gains and bounds searched on synthetic gait\n"
        f"# seed {args.seed}, {args.candidates} x {args.generations} candidates, "
        f"{len(suite)} trials of {duration:g} s; score {written_fig.score:.3f} "
        f"(start {start_fig.score:.3f}). Load with --config or merge into a config.\n"
    )
    out.write_text(header + tomli_w.dumps(sections))
    check = load_params(out)  # what a user gets: must validate
    merged = Params.model_validate(deep_merge(params.model_dump(), sections))
    if any(
        getattr(getattr(check, sec), key) != getattr(getattr(merged, sec), key)
        for sec, body in sections.items()
        for key in body
    ):
        raise CommandError(f"{out} does not load back as written", code=1)
    log.info("%d candidates in %.1f s; wrote %s", len(results), wall, out)
    print(LEGEND)
    print(HEADER)
    print(_row("start", start_fig))
    print(_row("written", written_fig))
    for k, r in enumerate(results[: args.top], start=1):
        print(_row(f"#{k}", r.figures))
    print()
    for sec, body in sections.items():
        print(f"[{sec}] " + ", ".join(f"{k} = {v}" for k, v in body.items()))
    return 0
