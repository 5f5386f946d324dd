"""The optimiser against a grid search on the simulator, for several simulated subjects.

    .venv/bin/python bench/bench_optimise.py [--subject NAME ...] [--budget 20]
        [--samplers gp,tpe,random] [--strides 4] [--settle 1] [--json OUT.json]

For each subject (leg length, speed, asymmetry in the config's `sim` section; the leg
inertia grows with the leg length squared), one continuous walk per search through the
real loop and the simulated drives (controller/optimise.py):

- the grid: GRID_K_A x GRID_HORIZON (optuna's GridSampler through the same run);
- each sampler with `--budget` candidates in the grid's box.

Printed per subject and sampler: the default preset's cost, the grid's best, the best
found, the evaluations needed to come within 5 % of the grid's best (candidates, not
counting the starting point), and the improvement over the default. Figures belong
in bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from controller.config import apply_patch, load_params
from controller.optimise import Box, OptimiseSettings, Proposer, optimise_sim

GRID_K_A = (0.1, 0.3, 0.5, 0.7, 0.9)
GRID_HORIZON = (0.0, 0.1, 0.2, 0.3)
BOX = {"assistance.k_a": (0.1, 0.9), "assistance.horizon": (0.0, 0.3)}
REFERENCE_LEG = 0.9
CONFIRM_N = 3  # measurements of a confirmation
REFERENCE_INERTIA = 1.5
# name -> (leg length m, speed m/s, asymmetry)
SUBJECTS = {
    "A 0.90 m, 1.0 m/s": (0.90, 1.0, 0.0),
    "B 1.00 m, 1.3 m/s": (1.00, 1.3, 0.0),
    "C 0.80 m, 0.8 m/s, asym 0.2": (0.80, 0.8, 0.2),
}


def subject_params(leg: float, speed: float, asym: float) -> Any:
    inertia = REFERENCE_INERTIA * (leg / REFERENCE_LEG) ** 2
    patch = {"sim": {"leg_length": leg, "walk_speed": speed, "asymmetry": asym}}
    patch["sim"]["leg_inertia"] = inertia
    return apply_patch(load_params(), patch)


class GridProposer(Proposer):
    """The grid's points in order, through the same run (optuna's GridSampler stops
    its study from inside tell(), which only an optimize() loop may)."""

    def __init__(self, box: Box) -> None:
        super().__init__(box, "random")
        self._points = [
            {"assistance.k_a": k, "assistance.horizon": h} for k in GRID_K_A for h in GRID_HORIZON
        ]

    def ask(self) -> dict[str, float]:
        return self.box.check(self._points.pop(0))

    def tell(self, cost: float, lock: float | None = None) -> None:
        pass

    def add(self, point: Any, cost: float, lock: float | None = None) -> None:
        pass


class RepeatProposer(GridProposer):
    """One point, again and again: the spread of the cost measured at a fixed setting."""

    def __init__(self, box: Box, point: dict[str, float], n: int) -> None:
        super().__init__(box)
        self._points = [dict(point) for _ in range(n)]


def noise(params: Any, n: int, args: argparse.Namespace) -> dict[str, Any]:
    """The default preset evaluated n times in one walk, as a search would measure it."""
    box = Box(BOX)
    point = {k: float(getattr(getattr(params, k.split(".")[0]), k.split(".")[1])) for k in BOX}
    settings = OptimiseSettings(
        box, n, settle_strides=args.settle, measure_strides=args.strides, sampler="random",
        confirm=0,
    )  # fmt: skip
    run = optimise_sim(params, settings, proposer=RepeatProposer(box, point, n))
    costs = np.array([e.cost for e in run.evaluations if not e.baseline])
    ok = costs[np.isfinite(costs)]
    return {
        "costs": [float(c) if math.isfinite(c) else None for c in costs],
        "mean": float(np.mean(ok)) if len(ok) else None,
        "sd": float(np.std(ok, ddof=1)) if len(ok) > 1 else None,
    }


def search(params: Any, sampler: str, budget: int, seed: int, args: argparse.Namespace) -> Any:
    box = Box(BOX)
    proposer = None
    confirm = args.confirm
    if sampler == "grid":
        proposer = GridProposer(box)
        budget = len(GRID_K_A) * len(GRID_HORIZON)
        confirm = 0  # the grid is the reference landscape: its least measured cost
    settings = OptimiseSettings(
        box,
        budget,
        sampler="random" if sampler == "grid" else sampler,
        seed=seed,
        settle_strides=args.settle,
        measure_strides=args.strides,
        confirm=confirm,
        confirm_top=args.confirm_top,
        lock_constraint=args.lock_constraint,
    )
    return optimise_sim(params, settings, proposer=proposer)


def confirm(params: Any, point: dict[str, float] | None, args: argparse.Namespace) -> Any:
    """The cost of `point` (None: the default preset) measured again, CONFIRM_N times on
    a new walk, as a clinician would switch it on: the default preset locks first, then
    the point is applied and measured like a candidate. The best of a search is the
    least of many measurements, so it is measured again before it is compared."""
    box = Box(BOX)
    if point is None:
        point = {k: float(getattr(getattr(params, k.split(".")[0]), k.split(".")[1])) for k in BOX}
    settings = OptimiseSettings(
        box, CONFIRM_N, settle_strides=args.settle, measure_strides=args.strides,
        sampler="random", confirm=0,
    )  # fmt: skip
    run = optimise_sim(params, settings, proposer=RepeatProposer(box, point, CONFIRM_N))
    evs = [e for e in run.evaluations if not e.baseline]
    ok = [e.cost for e in evs if math.isfinite(e.cost)]
    return {
        "mean": float(np.mean(ok)) if ok else None,
        "sd": float(np.std(ok, ddof=1)) if len(ok) > 1 else None,
        "failed": len(evs) - len(ok),
        "lock": [e.lock for e in evs],
    }


def within(costs: list[float], target: float) -> int | None:
    """Candidates needed until the best so far is within 5 % of `target`."""
    best = math.inf
    for i, c in enumerate(costs, start=1):
        if math.isfinite(c):
            best = min(best, c)
        if best <= 1.05 * target:
            return i
    return None


def _num(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def _pct(x: float | None, ref: float | None) -> str:
    return "-" if x is None or ref is None else f"{100 * (x / ref - 1):+.1f}%"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subject", action="append", choices=list(SUBJECTS), default=[])
    ap.add_argument("--budget", type=int, default=20)
    ap.add_argument("--samplers", default="gp,tpe,random")
    ap.add_argument("--strides", type=float, default=5.0)
    ap.add_argument("--settle", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument(
        "--grid-from", type=Path, default=None, metavar="JSON",
        help="take each subject's grid from an earlier --json of this bench (the same "
        "config: the grid does not depend on the samplers' settings) instead of walking it",
    )  # fmt: skip
    ap.add_argument("--confirm", type=int, default=2, help="the run's re-checks per candidate")
    ap.add_argument("--confirm-top", type=int, default=3, help="candidates the run re-checks")
    ap.add_argument(
        "--lock-constraint", action="store_true",
        help="the samplers also model the lock as a constraint (OptimiseSettings)",
    )  # fmt: skip
    ap.add_argument(
        "--noise", type=int, default=0, metavar="N",
        help="only measure the default preset N times in one walk per subject (the noise)",
    )  # fmt: skip
    args = ap.parse_args()
    out: dict[str, Any] = {}
    if args.noise:
        for name in args.subject or list(SUBJECTS):
            r = noise(subject_params(*SUBJECTS[name]), args.noise, args)
            sd = "-" if r["sd"] is None else f"{r['sd']:.2f}"
            print(f"{name}: default preset x{args.noise}: mean {_num(r['mean'])} sd {sd} "
                  f"costs {[None if c is None else round(c, 2) for c in r['costs']]}")  # fmt: skip
            out[name] = r
        if args.json is not None:
            args.json.write_text(json.dumps(out, indent=1))
        return 0
    for name in args.subject or list(SUBJECTS):
        params = subject_params(*SUBJECTS[name])
        res: dict[str, Any] = {}
        # the samplers first: an earlier run's grid (--grid-from) is read once they are
        # done, so that the earlier run may still be finishing when this one starts
        for sampler in [*args.samplers.split(","), "grid"]:
            if sampler == "grid" and args.grid_from is not None:
                g = res["grid"] = json.loads(args.grid_from.read_text())[name]["runs"]["grid"]
                # a grid has no re-checks: its recommendation is its best (as walked here)
                g.setdefault("n_checks", 0)
                for key, of in (("rec_cost", "best_cost"), ("rec_params", "best_params")):
                    g.setdefault(key, g[of])
                for key, of in (
                    ("rec_confirmed", "confirmed"),
                    ("rec_confirm_failed", "confirm_failed"),
                ):
                    g.setdefault(key, g[of])
                continue
            t0 = time.perf_counter()
            run = search(params, sampler, args.budget, args.seed, args)
            evs = [e for e in run.evaluations if not e.baseline and not e.confirm]
            costs = [e.cost for e in evs]
            best = run.search_best()
            rec = run.best()
            res[sampler] = {
                "costs": [c if math.isfinite(c) else None for c in costs],
                "params": [e.params for e in evs],
                "lock": [e.lock for e in evs],
                "default_cost": run.default_cost(),
                "best_cost": None if best is None else best.cost,
                "best_params": None if best is None else best.params,
                # the run's recommendation: the best re-checked candidate (confirm > 0)
                "rec_cost": None if rec is None else rec.cost,
                "rec_params": None if rec is None else rec.params,
                "checks": run.confirmations(),
                "check_lock": [e.lock for e in run.evaluations if e.confirm],
                "n_checks": sum(1 for e in run.evaluations if e.confirm),
                "failed": sum(1 for c in costs if not math.isfinite(c)),
                "stopped": run.state.stopped_reason,
                "wall_s": time.perf_counter() - t0,
            }
            r = res[sampler]
            found = f"{json.dumps(r['best_params'])} {r['best_cost']}"
            recommended = f"{json.dumps(r['rec_params'])} {r['rec_cost']}"
            print(f"{name} {sampler}: search {found}; recommended {recommended}", flush=True)
        res = {"grid": res.pop("grid"), **res}
        for r in res.values():
            if "confirmed" in r:
                continue  # the grid taken from an earlier run, its confirmation with it
            # on a new walk, switched on after the default has locked (as a clinician
            # would): the search's best and, where it differs, the recommendation
            c = confirm(params, r["best_params"], args)
            r["confirmed"], r["confirm_failed"] = c["mean"], c["failed"]
            r["confirmed_sd"], r["confirm_lock"] = c["sd"], c["lock"]
            if r["rec_params"] == r["best_params"]:
                c2 = c
            else:
                c2 = confirm(params, r["rec_params"], args)
            r["rec_confirmed"], r["rec_confirm_failed"] = c2["mean"], c2["failed"]
            r["rec_confirmed_sd"], r["rec_confirm_lock"] = c2["sd"], c2["lock"]
        default_confirmed = confirm(params, None, args)["mean"]
        grid_best = res["grid"]["best_cost"]
        default = float(np.mean([d for r in res.values() if (d := r["default_cost"]) is not None]))
        for sampler, r in res.items():
            costs = [c if c is not None else math.nan for c in r["costs"]]
            r["evals_to_5pct"] = within(costs, grid_best) if sampler != "grid" else None
            r["vs_default"] = None if r["best_cost"] is None else r["best_cost"] / default - 1
        out[name] = {
            "grid_best": grid_best,
            "default_mean": default,
            "default_confirmed": default_confirmed,
            "runs": res,
        }
    print()
    print(f"{'subject':30} {'search':7} {'default':>8} {'grid best':>9} {'found':>8} "
          f"{'n to 5%':>7} {'vs def':>7} {'failed':>6} {'confirmed':>9} "
          f"{'conf def':>8} {'checks':>6} {'rec':>8} {'rec conf':>8} {'rec lost':>8} "
          f"{'rec vs conf def':>15}")  # fmt: skip
    for name, o in out.items():
        for sampler, r in o["runs"].items():
            n = r["evals_to_5pct"]
            print(
                f"{name:30} {sampler:7} {_num(r['default_cost']):>8} {_num(o['grid_best']):>9} "
                f"{_num(r['best_cost']):>8} {('-' if n is None else str(n)):>7} "
                f"{100 * r['vs_default']:+6.1f}% {r['failed']:6d} "
                f"{_num(r['confirmed']):>9} {_num(o['default_confirmed']):>8} "
                f"{r['n_checks']:6d} {_num(r['rec_cost']):>8} {_num(r['rec_confirmed']):>8} "
                f"{r['rec_confirm_failed']:8d} "
                f"{_pct(r['rec_confirmed'], o['default_confirmed']):>15}"
            )
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
