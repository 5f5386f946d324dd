"""µs per control cycle of the law for two legs at N = 4: scalar (the product) vs numpy.

Pure compute, no I/O: a synthetic 1 kHz walk is fed cycle by cycle and every cycle is
timed with perf_counter_ns (timer overhead measured and printed, not subtracted).

- ControlLaw.step (both hips through the joint-name dicts, as the loop calls it) and
  JointLaw.step for each leg, for the default config (its variant, "normalised") and
  for the "paper" variant;
- a straightforward numpy implementation of the paper variant written here (state as
  numpy arrays, np.sin/np.cos over the harmonics), once per leg and once with both legs
  in one (2, N) array. It is checked against JointLaw (variant "paper") first: the
  printed max |difference| of qhat, qpred and tau must be at rounding level.

The ratio printed is numpy / scalar for the same (paper) law. Target: <= 20 µs median
per cycle for the two legs.

    .venv/bin/python bench/bench_law.py [--cycles 20000]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.config import Params, apply_patch, load_params
from controller.law import ControlLaw, JointLaw
from controller.sim.gait import scenario, synthesize

TARGET_US = 20.0
LEGS = ("right", "left")


class NumpyPaperLaw:
    """The paper's law, variant "paper", for `legs` legs at once: arrays of shape (L, N)."""

    def __init__(self, params: Params, legs: int) -> None:
        o, a = params.oscillator, params.assistance
        self.dt = 1.0 / params.control.rate_hz
        self.i = np.arange(1, o.n + 1, dtype=float)
        self.phi = np.zeros((legs, o.n))
        self.alpha = np.zeros((legs, o.n))
        self.alpha0 = np.zeros(legs)
        self.omega = np.full(legs, o.omega_init)
        self.k_phi, self.k_omega, self.k_alpha = o.k_phi, o.k_omega, o.k_alpha
        self.k_t = params.transparency.k_t if params.transparency.enabled else 0.0
        self.k_a, self.h, self.p_max, self.eps = a.k_a, a.horizon, a.p_max, a.epsilon
        self.limit = params.control.torque_limit

    def step(self, q: np.ndarray, q_motor: np.ndarray) -> tuple[np.ndarray, ...]:
        s = np.sin(self.phi)
        qhat = self.alpha0 + np.sum(self.alpha * s, axis=1)
        shifted = self.phi + self.i * (self.omega * self.h)[:, None]
        qpred = self.alpha0 + np.sum(self.alpha * np.sin(shifted), axis=1)
        p = q - qhat
        w = 0.5 * (1.0 - np.tanh((np.abs(p) - self.p_max) / self.eps))
        tau_t = self.k_t * (q - q_motor)
        tau_a = self.k_a * (qpred - qhat)
        tau = np.clip(tau_t + w * tau_a, -self.limit, self.limit)
        c = np.cos(self.phi)
        dt = self.dt
        self.phi = self.phi + dt * (self.i * self.omega[:, None] + self.k_phi * p[:, None] * c)
        self.omega = self.omega + dt * self.k_omega * p * c[:, 0]
        self.alpha0 = self.alpha0 + dt * self.k_alpha * p
        self.alpha = self.alpha + dt * self.k_alpha * p[:, None] * s
        return qhat, qpred, tau


def timings(fn: Callable[[int], object], cycles: int, warmup: int = 500) -> np.ndarray:
    """ns per call of fn(k), k = 0..cycles-1 (after `warmup` untimed calls)."""
    for k in range(warmup):
        fn(k)
    out = np.empty(cycles - warmup)
    clock = time.perf_counter_ns
    for k in range(warmup, cycles):
        t0 = clock()
        fn(k)
        out[k - warmup] = clock() - t0
    return out


def line(name: str, ns: np.ndarray) -> tuple[str, float]:
    med = float(np.median(ns)) / 1e3
    p99 = float(np.percentile(ns, 99)) / 1e3
    return f"  {name:<44} median {med:6.2f} us   p99 {p99:6.2f} us", med


def check_numpy_against_scalar(params: Params, q: dict[str, list[float]], n: int) -> float:
    laws = {leg: JointLaw(params, leg) for leg in LEGS}
    npl = NumpyPaperLaw(params, 2)
    worst = 0.0
    for k in range(n):
        qs = np.array([q["right"][k], q["left"][k]])
        qhat, qpred, tau = npl.step(qs, qs - 0.003)
        for j, leg in enumerate(LEGS):
            o = laws[leg].step(qs[j], qs[j] - 0.003)
            worst = max(worst, abs(o.qhat - qhat[j]), abs(o.qpred - qpred[j]), abs(o.tau - tau[j]))
    return worst


def bench_variant(params: Params, q: dict[str, list[float]], qm: dict[str, list[float]],
                  cycles: int, label: str) -> dict[str, float]:  # fmt: skip
    res = {}
    law = ControlLaw(params)
    names = {leg: j.name for j in params.hardware.joints for leg in LEGS if j.side == leg}
    qr, ql = q["right"], q["left"]
    mr, ml = qm["right"], qm["left"]
    nr, nl = names["right"], names["left"]

    def control_law(k: int) -> object:
        return law.step({nr: qr[k], nl: ql[k]}, {nr: mr[k], nl: ml[k]})

    text, res["ControlLaw"] = line(
        f"ControlLaw.step, 2 legs ({label})", timings(control_law, cycles)
    )
    print(text)
    jr, jl = JointLaw(params, "right"), JointLaw(params, "left")
    sr, sl = jr.step, jl.step

    def joint_laws(k: int) -> object:
        return sr(qr[k], mr[k]), sl(ql[k], ml[k])

    text, res["JointLaw"] = line(f"JointLaw.step x 2 ({label})", timings(joint_laws, cycles))
    print(text)
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=20000)
    args = ap.parse_args()
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()}")
    clock = time.perf_counter_ns
    overhead = statistics.median(-(clock() - clock()) for _ in range(10000))
    print(f"perf_counter_ns overhead: {overhead / 1e3:.3f} us per reading pair")
    params = load_params()
    if params.oscillator.n != 4:
        params = apply_patch(params, {"oscillator": {"n": 4}})
    # the paper's law whole: its oscillators and its transparency K_T (q - q_M), which is
    # what the numpy implementation below computes (the default "damped" transparency
    # adds the damper and the feedforward terms)
    paper = apply_patch(params, {"oscillator": {"variant": "paper"},
                                 "transparency": {"variant": "paper"}})  # fmt: skip
    rate = params.control.rate_hz
    walk = synthesize(scenario("walk", args.cycles / rate + 1.0), rate)
    q = {leg: walk.q[leg].tolist() for leg in LEGS}
    qm = {leg: (walk.q[leg] - 0.003 * np.sin(walk.t * 7.0)).tolist() for leg in LEGS}

    worst = check_numpy_against_scalar(paper, q, 5000)
    print(f"numpy paper law vs JointLaw(variant=paper), 5000 cycles: max |diff| {worst:.2e}")
    if not worst < 1e-9:
        print("the numpy implementation does not match; figures below are not comparable")

    print(f"per control cycle, two legs, N = {params.oscillator.n}, {args.cycles} cycles:")
    robust = bench_variant(params, q, qm, args.cycles, params.oscillator.variant)
    scalar = bench_variant(paper, q, qm, args.cycles, "paper")

    per_leg = {leg: NumpyPaperLaw(paper, 1) for leg in LEGS}
    qa = {leg: np.asarray(q[leg]) for leg in LEGS}
    qma = {leg: np.asarray(qm[leg]) for leg in LEGS}

    def numpy_per_leg(k: int) -> object:
        return [per_leg[leg].step(qa[leg][k : k + 1], qma[leg][k : k + 1]) for leg in LEGS]

    text, np_leg = line("numpy per leg, 2 legs (paper)", timings(numpy_per_leg, args.cycles))
    print(text)
    both = NumpyPaperLaw(paper, 2)
    q2 = np.column_stack([qa["right"], qa["left"]])
    qm2 = np.column_stack([qma["right"], qma["left"]])

    def numpy_both(k: int) -> object:
        return both.step(q2[k], qm2[k])

    text, np_both = line(
        "numpy, both legs in one (2, N) array (paper)", timings(numpy_both, args.cycles)
    )
    print(text)
    base = scalar["JointLaw"]
    print(
        f"ratio numpy / scalar (paper law, medians): per leg {np_leg / base:.1f}x, "
        f"both legs vectorised {np_both / base:.1f}x"
    )
    best = robust["ControlLaw"]
    print(
        f"target <= {TARGET_US:g} us median per cycle (ControlLaw, {params.oscillator.variant}): "
        f"{best:.2f} us -> {'met' if best <= TARGET_US else 'MISSED'}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
