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
from controller.recording import write_text_atomic
from controller.tuning import (
    SEARCH_SPACE,
    FamilyResult,
    Figures,
    chunk_sizes,
    default_suite,
    evaluate,
    normalised_sections,
    search,
    search_normalised,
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
    names = list(SEARCH_SPACE)
    if args.only:
        names = [x.strip() for x in args.only.split(",") if x.strip()]
        unknown = [x for x in names if x not in SEARCH_SPACE]
        if unknown:
            raise CommandError(f"--only: unknown parameter(s) {unknown}")
    if params.oscillator.variant == "normalised":
        if args.only:
            raise CommandError(
                "--only selects among the robust/paper gains; the normalised variant's "
                "five parameters are searched together"
            )
        return _run_normalised(args, params)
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
    write_text_atomic(out, header + tomli_w.dumps(sections))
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


def _worst(r: FamilyResult) -> dict[str, float]:
    s = list(r.scores.values())
    return {k: max(getattr(x, k) for x in s) for k in ("pred", "onset", "relock", "f_err", "idle")}


NORMALISED_HEADER = (
    f"{'':<10} {'score':>8} {'pred°':>7} {'onset':>7} {'relock':>7} {'f Hz':>7} {'idle°':>7}\n"
    f"{'better:':<10} {'lower':>8} {'lower':>7} {'lower':>7} {'lower':>7} {'lower':>7} "
    f"{'lower':>7}"
)
NORMALISED_LEGEND = (
    "every column: lower is better. score: the sum over the gait families of each figure "
    "over its target; the others are the worst family: pred° prediction RMS over walking "
    "(0.1 s ahead), onset and relock in strides, f Hz stride-frequency error, idle° "
    "assistance while not walking"
)


def _nrow(label: str, r: FamilyResult) -> str:
    w = _worst(r)
    return (
        f"{label:<10} {r.total:8.3f} {w['pred']:7.2f} {w['onset']:7.2f} {w['relock']:7.2f} "
        f"{w['f_err']:7.3f} {w['idle']:7.3f}"
    )


def _run_normalised(args: argparse.Namespace, params: Params) -> int:
    """The normalised variant: its five parameters on the gait families (one draw of
    --candidates; --generations, --duration and --only do not apply)."""
    from controller.sim.gait_families import FAMILIES

    families = ["steady", "cadence_steps", "stop_go"] if args.quick else list(FAMILIES)
    total = (args.candidates + 1) * len(families)  # + the check of what is written
    log.info(
        "normalised variant: %d candidates x %d gait families, %d process(es)",
        args.candidates, len(families), args.jobs,
    )  # fmt: skip
    t0 = time.perf_counter()
    with progress_bar("tune", total=total) as bar:
        results = search_normalised(
            params, args.candidates, args.seed, families, jobs=args.jobs, on_done=bar.advance
        )
        sections = normalised_sections(results[0].params)
        written = apply_patch(params, sections)
        check = search_normalised(written, 1, args.seed, families, on_done=bar.advance)[0]
    start = next(r for r in results if r.params is params)
    if check.total > start.total:
        sections = normalised_sections(params)
        check = start
        log.warning("no candidate beat the starting point; writing it unchanged")
    out = Path(args.out)
    header = (
        "# exoassist tune: the normalised variant's parameters on the gait families\n"
        f"# seed {args.seed}, {args.candidates} candidates, {len(families)} families; "
        f"score {check.total:.3f} (start {start.total:.3f}). Load with --config or merge.\n"
    )
    write_text_atomic(out, header + tomli_w.dumps(sections))
    loaded = load_params(out)
    if any(getattr(loaded.oscillator, k) != v for k, v in sections["oscillator"].items()):
        raise CommandError(f"{out} does not load back as written", code=1)
    log.info("%d candidates in %.1f s; wrote %s", len(results), time.perf_counter() - t0, out)
    print(NORMALISED_LEGEND)
    print(NORMALISED_HEADER)
    print(_nrow("start", start))
    print(_nrow("written", check))
    for k, r in enumerate(results[: args.top], start=1):
        print(_nrow(f"#{k}", r))
    print()
    print("[oscillator] " + ", ".join(f"{k} = {v}" for k, v in sections["oscillator"].items()))
    return 0
