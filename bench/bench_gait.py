"""Every estimator on every gait family: the issue's targets as the columns, the worst
family per estimator, leave-one-family-out selection for the normalised variant, the
PyPI `adaptive-oscillator` package as a peer where it is installed, and µs per
leg-sample of the 1 kHz path.

    .venv/bin/python bench/bench_gait.py [--seed 0] [--jobs 2] [--candidates 12]
                                         [--families steady,starts] [--no-peer]
                                         [--validate-seeds 1,2,3]
    .venv/bin/python bench/bench_gait.py --closed-loop [--seed 0 | --seeds 0,1,2]
                                         [--jobs 2] [--families steady,starts]
                                         [--variants normalised] [--set KEY=VALUE]

Families: controller/sim/gait_families.py (published normative data, independent of the
tuning generator). Scoring: controller/gait_eval.py (prediction at Δt = 0.1 s, both
legs, through the control law's JointLaw). Rows:

- paper, robust, normalised: the variants with the defaults of configs/default.toml
  (the robust defaults were tuned on controller/sim/gait.py, which none of the families
  come from: every family is held out for them);
- normalised LOFO: for each family, the candidate (the defaults and seeded uniform
  draws of the normalised variant's own parameters, controller/tuning.py)
  with the lowest summed score on the *other* families, reported on the held-out one;
- adaptive-oscillator (peer): its AdaptiveOscillator at its own 100 Hz with its default
  gains and our omega_init, w_A by the paper's rule from its raw |p| (it has no gate);
- hold q (baseline): the future angle predicted as the angle now, never assisting
  (gait_eval.hold_runner): the prediction's baseline, printed as each variant's ratio
  to it at the end.

--validate-seeds: the same rows (the LOFO row with the picks made on --seed) on the
families drawn anew with each of these seeds, each figure the worst over them: draws
that took part in no choice.

Columns (lower is better everywhere; targets in brackets): pred [<= 1.5°] whole walking
segments; pred_st steady walking only; assist w_A-weighted prediction error; onset and
relock [<= 2 strides]; f_err [<= 0.02 Hz]; idle [0°] the largest assistance
w_A (qpred - qhat) while not walking.

--closed-loop: the same figures with the real loop against the simulated drives, the
torque-driven user walking each family, assistance on at the config's gains and horizon
(app/gait_closed_loop.py: judged on the leg as it moved, at the loop's horizon), plus
the user's positive work per stride against the same family walked transparent, `off`
(the share of each walking bout after its first assistance with w_A <= 0.5, worse leg),
the faults, and the free pendulum with assistance on.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields
from typing import Any

import numpy as np

from controller.config import LEGS, Params, apply_patch, load_params
from controller.gait_eval import (
    HORIZON,
    MISS,
    Run,
    Scores,
    evaluate_family,
    evaluate_params,
    frequency_floor,
    hold_runner,
    law_params,
    worst,
)
from controller.law import JointLaw
from controller.sim.gait_families import FAMILIES, family
from controller.tuning import NORMALISED_SPACE, normalised_candidates

COLUMNS = [f.name for f in fields(Scores)]


def variant(name: str, extra: dict[str, float] | None = None, base: Params | None = None) -> Params:
    return apply_patch(base or Params(), {"oscillator": {"variant": name, **(extra or {})}})


def _patched(sets: list[str]) -> Params:
    """The defaults with the --set overrides (closed loop: config values of the loop)."""
    return load_params(None, sets)


def peer_runner(omega_init: float):
    """The PyPI package's AdaptiveOscillator, or None when it is not installed."""
    try:
        from adaptive_oscillator.definitions import AOParameters
        from adaptive_oscillator.oscillator import AdaptiveOscillator
    except ImportError:
        return None
    import logging

    logging.getLogger("adaptive_oscillator").setLevel(logging.WARNING)
    a = Params().assistance
    peer_dt = 0.01

    def run(q: np.ndarray, rate_hz: float, leg: str, hips: Sequence[int]) -> Run:
        # one leg's oscillator: the package has no use for the other leg
        step = max(1, round(peer_dt * rate_hz))
        ao = AdaptiveOscillator(AOParameters(omega_init=omega_init))
        harm = np.arange(1, ao.n + 1)
        qs = q[::step]
        qhat, qpred, om = np.empty(len(qs)), np.empty(len(qs)), np.empty(len(qs))
        for k, x in enumerate(qs.tolist()):
            ao.update((k + 1) * step / rate_hz, x)
            qhat[k] = ao.theta_hat
            qpred[k] = ao.alpha_0 + float(
                np.sum(ao.alpha * np.sin(ao.phi + harm * ao.omega * HORIZON))
            )
            om[k] = ao.omega
        w = 0.5 * (1.0 - np.tanh((np.abs(qs - qhat) - a.p_max) / a.epsilon))
        up = lambda x: np.repeat(x, step)[: len(q)]  # noqa: E731 - hold between samples
        return Run(up(qhat), up(qpred), up(w), up(om))

    return run


def _peer_task(name: str, seed: int, rate: float, omega_init: float) -> Scores | None:
    run = peer_runner(omega_init)
    return None if run is None else evaluate_family(run, family(name, seed, rate))


def us_per_leg_sample(params: Params, samples: int = 20000) -> float:
    """JointLaw.step per leg on the steady family: the 1 kHz path's cost."""
    tr = family("steady", seed=0)
    law = JointLaw(law_params(params), "right", hip=True)
    q = tr.q["right"][:samples].tolist()
    best = math.inf
    for _ in range(3):  # the least disturbed of three runs (a shared machine)
        law.reset()
        t0 = time.perf_counter()
        for x in q:
            law.step(x, x)
        best = min(best, (time.perf_counter() - t0) / len(q))
    return best * 1e6


def table(rows: dict[str, list[Scores]], names: list[str]) -> None:
    head = f"{'estimator':<22} {'family':<17}" + "".join(f"{c:>12}" for c in COLUMNS)
    print(head)
    print(f"{'(lower is better)':<22} {'target':<17}" + "".join(
        f"{t:>12}" for t in ("<=1.5°", "", "", "<=2 str", "<=2 str", "<=0.02 Hz", "0°")
    ))  # fmt: skip
    for est, scores in rows.items():
        for fam, s in zip(names, scores, strict=True):
            d = s.as_dict()
            print(f"{est:<22} {fam:<17}" + "".join(f"{d[c]:>12.3f}" for c in COLUMNS))
        w = worst(scores).as_dict()
        print(f"{est:<22} {'WORST':<17}" + "".join(f"{w[c]:>12.3f}" for c in COLUMNS))
        print()


CLOSED_VARIANTS = ("paper", "robust", "normalised")


def _closed_task(v: str | None, name: str, seed: int, sets: list[str]) -> dict:
    """One closed-loop run (v None: transparent, the effort baseline) as plain figures."""
    from app.gait_closed_loop import run_family

    p = _patched(sets) if v is None else variant(v, base=_patched(sets))
    return run_family(p, name, seed, mode="transparent" if v is None else "assist").as_dict()


def _pendulum_task(v: str | None, mode: str, sets: list[str]) -> float:
    from app.gait_closed_loop import pendulum_swing

    p = _patched(sets)
    return pendulum_swing(p if v is None else variant(v, base=p), mode)


def _mean_runs(ds: list[dict]) -> dict:
    """The closed-loop figures of one family over its seeds: the mean of each (positive
    work None if any run had none), the faults of all."""
    out: dict[str, Any] = {c: float(np.mean([d[c] for d in ds])) for c in (*COLUMNS, "off")}
    works = [d["positive_work_j"] for d in ds]
    out["positive_work_j"] = None if any(w is None for w in works) else float(np.mean(works))
    out["faults"] = [f for d in ds for f in d["faults"]]
    return out


def closed_loop(args: argparse.Namespace) -> None:
    from app.gait_closed_loop import CLOSED_LOOP_FAMILIES

    names = [x for x in args.families.split(",") if x in CLOSED_LOOP_FAMILIES]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.jobs) as ex:
        variants = [v for v in args.variants.split(",") if v in CLOSED_VARIANTS]
        sets = args.set
        pend = {v: ex.submit(_pendulum_task, v, "assist", sets) for v in variants}
        pend_ref = {m: ex.submit(_pendulum_task, None, m, sets) for m in ("passive", "transparent")}
        seeds = [int(x) for x in args.seeds.split(",") if x] if args.seeds else [args.seed]
        base = {f: [ex.submit(_closed_task, None, f, sd, sets) for sd in seeds] for f in names}
        futs = {v: [[ex.submit(_closed_task, v, f, sd, sets) for sd in seeds] for f in names]
                for v in variants}  # fmt: skip
        transparent = {f: _mean_runs([fu.result() for fu in fs]) for f, fs in base.items()}
        per_seed = {v: [[fu.result() for fu in per] for per in fs] for v, fs in futs.items()}
        rows = {v: [_mean_runs(ds) for ds in per] for v, per in per_seed.items()}
        swings = {v: fu.result() for v, fu in pend.items()}
        swings_ref = {m: fu.result() for m, fu in pend_ref.items()}
    wall = time.perf_counter() - t0
    used = _patched(args.set)
    horizon = used.assistance.horizon
    which = (
        f"seed {seeds[0]}"
        if len(seeds) == 1
        else (f"seeds {', '.join(map(str, seeds))} (each figure the mean over them)")
    )
    print(f"closed loop: gait families {', '.join(names)}; {which}; the config's "
          f"gains (K_A {used.assistance.k_a:g}, horizon {horizon:g} s"
          + (f"; {' '.join(args.set)}" if args.set else "") + "); both legs")  # fmt: skip
    cols = [*COLUMNS, "work", "off", "faults"]
    print(f"{'estimator':<14} {'family':<17}" + "".join(f"{c:>12}" for c in cols))
    targets = (
        "",
        "",
        "",
        "<=2 str",
        "<=2 str",
        "<=0.02 Hz",
        "0°",
        "vs transp.",
        "w_A<=0.5",
        "none",
    )
    print(f"{'(lower better)':<14} {'target':<17}" + "".join(f"{t:>12}" for t in targets))

    def work_change(d: dict, fam: str) -> float | None:
        w, w0 = d["positive_work_j"], transparent[fam]["positive_work_j"]
        return None if w is None or not w0 else w / w0 - 1.0

    for v, ds in rows.items():
        changes = []
        for fam, d in zip(names, ds, strict=True):
            wc = work_change(d, fam)
            changes.append(wc)
            cells = [f"{d[c]:>12.3f}" for c in COLUMNS]
            cells.append(f"{wc:>+12.1%}" if wc is not None else f"{'-':>12}")
            cells.append(f"{d['off']:>12.1%}")
            cells.append(f"{len(d['faults']):>12d}")
            print(f"{v:<14} {fam:<17}" + "".join(cells))
        w = {c: max(d[c] for d in ds) for c in COLUMNS}
        known = [c for c in changes if c is not None]
        cells = [f"{w[c]:>12.3f}" for c in COLUMNS]
        cells.append(f"{max(known):>+12.1%}" if known else f"{'-':>12}")
        cells.append(f"{max(d['off'] for d in ds):>12.1%}")
        cells.append(f"{sum(len(d['faults']) for d in ds):>12d}")
        print(f"{v:<14} {'WORST':<17}" + "".join(cells))
        if len(seeds) > 1:
            runs = [d for per in per_seed[v] for d in per]
            print(f"{v:<14} misses over {len(runs)} runs: onset "
                  f"{sum(d['onset'] >= MISS for d in runs)}, relock "
                  f"{sum(d['relock'] >= MISS for d in runs)}")  # fmt: skip
        print()
    print("transparent (assistance off): positive work per stride (J) "
          + ", ".join(f"{f} {d['positive_work_j']:.2f}" for f, d in transparent.items()
                      if d["positive_work_j"] is not None))  # fmt: skip
    print("pendulum released 20° beyond its equilibrium, largest excursion (°, < 20: not "
          "pumped): " + ", ".join(f"{m} {s:.1f}" for m, s in swings_ref.items()) + "; with "
          "assistance " + ", ".join(f"{v} {s:.1f}" for v, s in swings.items()))  # fmt: skip
    print(f"wall time {wall:.0f} s with {args.jobs} process(es)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="family seed (and candidate draw)")
    ap.add_argument("--jobs", type=int, default=2, help="processes")
    ap.add_argument("--candidates", type=int, default=12, help="LOFO candidates (1: none)")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--closed-loop", action="store_true", help="the loop and the simulator")
    ap.add_argument("--seeds", default="",
                    help="--closed-loop: family seeds (0,1,2), each figure the mean")  # fmt: skip
    ap.add_argument("--validate-seeds", default="",
                    help="also report on the families drawn with these seeds (1,2,3)")  # fmt: skip
    ap.add_argument("--variants", default=",".join(CLOSED_VARIANTS),
                    help="--closed-loop: the estimators to run")  # fmt: skip
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="--closed-loop: a config value for every run, e.g. "
                         "assistance.horizon=0.1 (repeatable)")  # fmt: skip
    args = ap.parse_args()
    if args.set and not args.closed_loop:
        ap.error("--set is for --closed-loop (open loop scores each variant's own defaults)")
    if args.closed_loop:
        closed_loop(args)
        return
    names = [x for x in args.families.split(",") if x]
    t0 = time.perf_counter()
    rows: dict[str, list[Scores]] = {}
    cands = normalised_candidates(variant("normalised"), args.candidates, args.seed)
    with ProcessPoolExecutor(max_workers=args.jobs) as ex:
        base = {v: [ex.submit(evaluate_params, variant(v), f, args.seed, args.rate) for f in names]
                for v in ("paper", "robust")}  # fmt: skip
        grid = [[ex.submit(evaluate_params, c, f, args.seed, args.rate) for f in names]
                for c in cands]  # fmt: skip
        peer = None
        if not args.no_peer:
            w0 = Params().oscillator.omega_init
            peer = [ex.submit(_peer_task, f, args.seed, args.rate, w0) for f in names]
        for v, futs in base.items():
            rows[v] = [f.result() for f in futs]
        scores = [[f.result() for f in row] for row in grid]
        rows["normalised"] = scores[0]
        if len(cands) > 1:
            lofo = []
            picks = []
            for i in range(len(names)):
                others = [sum(s.score() for j, s in enumerate(row) if j != i) for row in scores]
                best = int(np.argmin(others))
                picks.append(best)
                lofo.append(scores[best][i])
            rows["normalised LOFO"] = lofo
        # the prediction's baseline: the angle held (qpred = q); its other figures are
        # those of an estimator that never assists
        rows["hold q (baseline)"] = [
            evaluate_family(hold_runner, family(f, args.seed, args.rate)) for f in names
        ]
        if peer is not None:
            got = [f.result() for f in peer]
            if all(g is not None for g in got):
                rows["adaptive-oscillator"] = [g for g in got if g is not None]
            else:
                print("adaptive-oscillator: not installed, no peer row")
    wall = time.perf_counter() - t0
    print(f"gait families {', '.join(names)}; seed {args.seed}; {args.rate:g} Hz; both legs "
          f"{', '.join(LEGS)}; prediction at {HORIZON:g} s")  # fmt: skip
    table(rows, names)
    if len(cands) > 1:
        print("LOFO picks (candidate per held-out family; 0 = the defaults):")
        for fam, k in zip(names, picks, strict=True):
            o = cands[k].oscillator
            txt = ", ".join(f"{n} {getattr(o, n):.3g}" for n in NORMALISED_SPACE)
            print(f"  {fam:<17} #{k}: {txt}")
    if args.validate_seeds:
        # the same estimators on families drawn anew: the defaults and the LOFO picks
        # were chosen on --seed's draws, these never took part in any choice
        vseeds = [int(x) for x in args.validate_seeds.split(",") if x]
        chosen: dict[str, list[Params]] = {v: [variant(v)] * len(names) for v in
                                           ("paper", "robust", "normalised")}  # fmt: skip
        if len(cands) > 1:
            chosen["normalised LOFO"] = [cands[k] for k in picks]
        with ProcessPoolExecutor(max_workers=args.jobs) as ex:
            vfuts = {est: [[ex.submit(evaluate_params, p, f, sd, args.rate) for sd in vseeds]
                           for p, f in zip(ps, names, strict=True)]
                     for est, ps in chosen.items()}  # fmt: skip
            vrows = {est: [worst([fu.result() for fu in per]) for per in fs]
                     for est, fs in vfuts.items()}  # fmt: skip
        print(f"validation: the families drawn with seeds {', '.join(map(str, vseeds))}, "
              "each figure the worst over those seeds")  # fmt: skip
        table(vrows, names)
    print()
    hold = rows["hold q (baseline)"]
    for v in ("paper", "robust", "normalised"):
        # the walking families (the others have no walking segment to predict)
        ratio = {f: s.pred / h.pred for f, s, h in zip(names, rows[v], hold, strict=True)
                 if h.pred > 0}  # fmt: skip
        bad = max(ratio, key=ratio.__getitem__)
        mid = float(np.median(list(ratio.values())))
        print(f"prediction / holding the angle ({v}): median {mid:.2f}, "
              f"worst {ratio[bad]:.2f} ({bad})")  # fmt: skip
    # what stride-to-stride variability leaves to any causal estimator of the cadence
    floors = {f: frequency_floor(family(f, args.seed, args.rate)) for f in names}
    print("f_err floor (the true frequency over the last 1-3 strides, the best; Hz): "
          + ", ".join(f"{f} {x:.4f}" for f, x in floors.items() if x > 0))  # fmt: skip
    for v in ("paper", "robust", "normalised"):
        print(f"µs per leg-sample (JointLaw.step, {v}): {us_per_leg_sample(variant(v)):.2f}")
    print(f"wall time {wall:.0f} s with {args.jobs} process(es), {len(cands)} LOFO candidates")


if __name__ == "__main__":
    main()
