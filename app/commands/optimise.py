"""`exoassist optimise`: per-subject optimisation of the assistance on the simulator.

    exoassist optimise --budget N [--seed S] [--out PRESET.toml]
                       [--box KEY=LOW:HIGH ...] [--cost NAME] [--sampler NAME]
                       [--strides N] [--settle N]

One continuous simulated walk of the subject in the config's `sim` section
(`sim.walk_speed`, `sim.asymmetry`, `sim.leg_length`, ...), through the real loop and
the simulated drives (controller/optimise.py). One line per evaluation on stdout, then
the JSON summary on one line: {"best": {"params", "cost"}, "default_cost",
"evaluations": [{"params", "cost"}, ...], ...}. After the search the `--confirm-top` best
candidates are re-checked `--confirm` times each, switched on anew from the starting
preset; the best is the one with the least mean re-checked cost among those that held
the estimator's lock every time (the starting preset if none did). `--out` writes it as a
preset TOML (a [preset] table and the parameter sections, as the dashboard exports
them). Deterministic for a given config and --seed. Exit 1 if the run stopped early (a
fault, the lock lost with the starting parameters).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import tomli_w

from app.commands import CommandError
from app.progress import progress_bar
from controller.config import ConfigError, Params
from controller.optimise import (
    COST_UNITS,
    COSTS,
    DEFAULT_BOX,
    SAMPLERS,
    Box,
    Evaluation,
    OptimiseRun,
    OptimiseSettings,
    nested,
    optimise_sim,
)
from controller.recording import write_text_atomic


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--budget", type=int, required=True, help="evaluations (candidates)")
    parser.add_argument("--seed", type=int, default=0, help="the sampler's seed")
    parser.add_argument("--out", type=Path, default=None, metavar="PRESET.toml")
    parser.add_argument(
        "--box", action="append", default=[], metavar="KEY=LOW:HIGH",
        help="a parameter's range (repeatable; default "
        + ", ".join(f"{k}={lo:g}:{hi:g}" for k, (lo, hi) in DEFAULT_BOX.items()) + ")",
    )  # fmt: skip
    parser.add_argument("--cost", choices=[c for c in COSTS if c != "rating"], default="metabolic")
    parser.add_argument(
        "--sampler", choices=SAMPLERS, default=None,
        help="default: gp where the `gp` extra (torch, scipy) is installed, else tpe",
    )  # fmt: skip
    parser.add_argument("--strides", type=float, default=5.0, help="strides measured per candidate")
    parser.add_argument("--settle", type=float, default=2.0, help="strides before measuring")
    parser.add_argument(
        "--confirm", type=int, default=2, metavar="N",
        help="re-checks of each of the best candidates after the search, each switched on "
        "anew from the starting preset (0: none; the best of the search is then the result)",
    )  # fmt: skip
    parser.add_argument(
        "--confirm-top", type=int, default=3, metavar="K", help="how many of the best to re-check"
    )


def preset_toml(point: dict[str, float], name: str, notes: str) -> str:
    """A preset file of `point` (the format of the dashboard's preset export)."""
    return tomli_w.dumps({"preset": {"name": name, "notes": notes}, **nested(point)})


def _line(
    ev: Evaluation, n: int, budget: int, unit: str, best: Evaluation | None, kind: str = "eval"
) -> str:
    what = "default" if ev.baseline else f"{n}/{budget}"
    params = " ".join(f"{k.split('.')[1]}={v:.4g}" for k, v in ev.params.items())
    cost = f"{ev.cost:.4g} {unit}".strip() if math.isfinite(ev.cost) else f"failed: {ev.failed}"
    tail = f"  (best {best.cost:.4g})" if best is not None else ""
    return f"{kind:5}{what:>7}  {params}  cost {cost}{tail}"


def run(args: argparse.Namespace, params: Params) -> int:
    if params.hardware.kind != "sim":
        raise ConfigError("optimise runs on the simulator: --hardware sim")
    if args.out is not None and not args.out.parent.is_dir():
        raise ConfigError(f"folder does not exist: {args.out.parent}")
    box = Box.parse(args.box) if args.box else Box(DEFAULT_BOX)
    settings = OptimiseSettings(
        box,
        args.budget,
        cost=args.cost,
        sampler=args.sampler,
        seed=args.seed,
        settle_strides=args.settle,
        measure_strides=args.strides,
        confirm=args.confirm,
        confirm_top=args.confirm_top,
    )
    unit = COST_UNITS[settings.cost]
    count = checks = 0
    n_checks = settings.max_checks
    with progress_bar("optimising", total=settings.budget + 1 + n_checks) as bar:

        def on_evaluation(ev: Evaluation, run: OptimiseRun) -> None:
            nonlocal count, checks
            if ev.confirm:
                checks += 1
                print(_line(ev, checks, n_checks, unit, run.best(), "check"), flush=True)
            else:
                count += 0 if ev.baseline else 1
                print(_line(ev, count, settings.budget, unit, run.best()), flush=True)
            bar.advance(1)

        try:
            result = optimise_sim(params, settings, on_evaluation=on_evaluation)
        except ImportError as exc:
            raise CommandError(f"the {settings.sampler} sampler needs {exc.name}: {exc}") from None
    summary: dict[str, Any] = result.summary()
    print(json.dumps(summary))
    best = summary["best"]
    if args.out is not None:
        if best is None:
            raise CommandError(
                "no candidate was measured (or none held the lock when re-checked): "
                "nothing to write",
                code=1,
            )
        start = summary["default_cost"]
        checks = best["checks"]
        spread = (
            f" over {len(checks['costs'])} re-checks"
            + (f", SD {checks['sd']:.2g}" if checks["sd"] is not None else "")
            if checks
            else ""
        )
        notes = (
            f"exoassist optimise: {settings.cost} cost {best['cost']:.4g} {unit}{spread} (starting "
            f"preset {'-' if start is None else format(start, '.4g')}), "
            f"{len(summary['evaluations'])} evaluations, sampler {settings.sampler}, "
            f"seed {settings.seed}"
        )
        write_text_atomic(args.out, preset_toml(best["params"], args.out.stem, notes))
    return 1 if summary["stopped"] else 0
