"""Transparency, assistance and the user's effort on the honest simulator: the targets.

    .venv/bin/python bench/bench_transparency.py [--duration S] [--quick] [--set K=V ...]

Runs the real loop against the simulated EPOS4 drives (one period measurement to
actuation) through app/commands/evaluate.py: passive, transparent and transparent +
assistance with the default gains, on

- the 1.0 m/s walk (where the defaults were chosen),
- the same walk with 2 % of the SYNCs 1-3 ms late (sim.late_fraction = 0.02),
- validation: speed-change (1.0 / 1.4 / 0.7 m/s) and asymmetric (0.9 m/s, 20 % less
  range on the left), not used for choosing anything,

then prints each target with its figure, and what the old simulator (no delay) and the
paper's transparency law show on the honest one. Figures belong in bench/RESULTS.md.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app.commands.evaluate import MODES, _mean_legs, simulate, summary
from controller.config import Params, apply_patch, load_params

CASES = (
    ("walk 1.0 m/s", "walk", {}),
    ("walk, 2% late 1-3 ms", "walk", {"sim": {"late_fraction": 0.02}}),
    ("speed-change (validation)", "speed-change", {}),
    ("asymmetric (validation)", "asymmetric", {}),
)


def _check(name: str, value: float | None, op: str, bound: float) -> str:
    if value is None:
        return f"  {name:<46} -"
    ok = value <= bound if op == "<=" else value >= bound
    margin = value - bound
    return (
        f"  {name:<46} {value:8.4f}  {op} {bound:<6}  {'met' if ok else 'NOT met'} ({margin:+.4f})"
    )


def targets(s: dict[str, Any]) -> list[str]:
    return [
        _check("chatter_rms transparent (Nm)", s["chatter_transparent"], "<=", 0.01),
        _check("chatter_rms with assistance (Nm)", s["chatter_assist"], "<=", 0.02),
        _check("cuff transparent / passive", s["cuff_transparent_over_passive"], "<=", 0.25),
        _check("delivered_fraction", s["delivered_fraction"], ">=", 0.8),
        _check(
            "positive work / stride, assist vs transparent", s["positive_work_change"], "<=", -0.15
        ),
        _check("peak biological moment, assist vs transparent", s["peak_moment_change"], "<=", 0.0),
    ]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    ap.add_argument("--quick", action="store_true", help="the 1.0 m/s walk only")
    ap.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="config override"
    )
    args = ap.parse_args()
    base = load_params(overrides=args.set)
    cases = CASES[:1] if args.quick else CASES
    for label, scenario, patch in cases:
        params = apply_patch(base, patch)
        with contextlib.redirect_stdout(io.StringIO()):
            runs = {m: simulate(params, scenario, args.duration, m) for m in MODES}
        s = summary(runs)
        late = runs["assist"]["late_syncs"]
        faults = sorted({f for r in runs.values() for f in r["faults"]})
        what = f"{args.duration:.0f} s per mode; late SYNCs {late}; faults {faults or 'none'}"
        print(f"{label}  ({what})")
        for line in targets(s):
            print(line)
        for key in ("interaction_rms", "positive_work_j", "moment_peak", "metabolic_proxy_w"):
            vals = "  ".join(
                f"{m} {_mean_legs(runs[m]['measures'], key) or 0.0:.3f}" for m in MODES
            )
            print(f"    {key:<20} {vals}")
        print(
            f"    delivered_fraction of the command as sent (no gear): "
            f"{_cmd_fraction(runs['assist']):.3f}"
        )
        print()
    if not args.quick:
        print("transparent walk 1.0 m/s: what the older simulator hid")
        for label, patch in (
            ("paper law, honest timing", {"transparency": {"variant": "paper"}}),
            ("paper law, ideal timing (old simulator)",
             {"transparency": {"variant": "paper"}, "sim": {"drive_timing": "ideal"}}),
            ("damped law, honest timing", {}),
        ):  # fmt: skip
            with contextlib.redirect_stdout(io.StringIO()):
                r = simulate(apply_patch(base, patch), "walk", args.duration, "transparent")
            m = r["measures"]
            c, hz = _mean_legs(m, "chatter_rms"), _mean_legs(m, "chatter_hz")
            cuff = _mean_legs(m, "interaction_rms")
            print(f"  {label:<42} chatter {c:.4f} Nm at {hz:.1f} Hz, cuff {cuff:.3f} Nm")
    return 0


def _cmd_fraction(run: dict[str, Any]) -> float:
    """<tau, w tau_A> / <w tau_A, w tau_A> from the command alone: the cancellation by the
    transparency term, without the gear's losses."""
    import numpy as np

    from controller.measures import delivered_fraction

    cols = run["series"]["cols"]
    out = []
    for leg in ("right", "left"):
        cmd = cols[f"w_{leg}"] * cols[f"tau_a_{leg}"] * cols[f"assist_{leg}"]
        out.append(delivered_fraction(cmd[2000:], cols[f"tau_{leg}"][2000:]))
    return float(np.mean(out))


if __name__ == "__main__":
    Params()  # the models import cleanly before the long runs
    sys.exit(main())
