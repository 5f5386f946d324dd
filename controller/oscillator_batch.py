"""The oscillator pool of controller/oscillators.py over a numpy batch (for tuning).

Row b of the batch is one independent pool with its own parameters (gains, N, bounds);
state arrays have shape (batch, N_max) for the phases and (batch, N_max + 1) for the
amplitudes (column 0 is the offset). A row with n < N_max keeps its extra amplitudes at
exactly zero, so its qhat is the one of an n-oscillator pool. The variant switches
(clamp, gate, ...) are shared by the whole batch; the numbers are per row.

Every operation mirrors OscillatorPool.step in the same order, so the two agree to
rounding (tests/test_oscillators.py checks 1e-9 sample for sample). Time is stepped by
the caller in a Python loop; each step is a few dozen numpy operations on (batch,)
arrays, which is what makes a search over hundreds of candidates x trials x legs fast.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from controller.config import OscillatorParams
from controller.oscillators import (
    AMPLITUDE_FLOOR,
    LOCKED_FRACTION,
    LOCKED_OMEGA_TAU,
    P_START,
    SPEED_FILTER_TAU,
    STOP_SPEED_RATIO,
    TWO_PI,
    PoolParams,
)

_FLAGS = (
    "clamp_omega",
    "init_offset",
    "gate_standing",
    "filter_p",
    "positive_amplitude",
    "restart_on_stop",
    "scale_gains",
    "error_boost",
    "stop_detect",
    "start_boost",
    "release_per_stride",
    "relative_w",
)
_NUMBERS = (
    "k_phi",
    "k_omega",
    "k_alpha",
    "omega_init",
    "omega_min",
    "omega_max",
    "amplitude_max",
    "lock_ratio",
    "lock_min_amplitude",
    "standing_speed",
    "activity_tau",
    "gate_tau",
    "p_filter_tau",
    "p_attack_tau",
    "gain_omega_ref",
    "boost_gain",
    "boost_p",
    "stop_tau",
    "start_gain",
    "start_strides",
    "p_release_strides",
    "w_amplitude_ref",
)


@dataclass
class BatchParams:
    """Per-row numbers (shape (batch,)) and batch-wide variant switches."""

    n: np.ndarray  # int, oscillators per row
    numbers: dict[str, np.ndarray]
    flags: dict[str, bool]
    lock_guard: np.ndarray  # bool per row (the guard needs n >= 2)

    @property
    def size(self) -> int:
        return len(self.n)

    @classmethod
    def from_params(cls, rows: Sequence[OscillatorParams]) -> BatchParams:
        if any(r.variant not in ("paper", "robust") for r in rows):
            raise ValueError("the batch form holds the paper and robust variants only")
        pps = [PoolParams.from_params(r) for r in rows]
        if not pps:
            raise ValueError("an empty batch")
        flags = {f: getattr(pps[0], f) for f in _FLAGS}
        for pp in pps:
            for f in _FLAGS:
                if getattr(pp, f) != flags[f]:
                    raise ValueError(f"the batch must share the variant switch {f!r}")
        numbers = {k: np.array([getattr(pp, k) for pp in pps], dtype=float) for k in _NUMBERS}
        return cls(
            n=np.array([pp.n for pp in pps], dtype=np.int64),
            numbers=numbers,
            flags=flags,
            lock_guard=np.array([pp.lock_guard for pp in pps], dtype=bool),
        )


class BatchPool:
    """`batch` oscillator pools stepped together; the same rules as OscillatorPool."""

    def __init__(self, params: BatchParams, dt: float) -> None:
        self.bp = params
        self.dt = dt
        self.n_max = int(params.n.max())
        cols = np.arange(self.n_max)
        self.mask = (cols[None, :] < params.n[:, None]).astype(float)  # (B, N)
        self.harmonic = (cols + 1).astype(float)  # i = 1..N
        nb = params.numbers
        self.a_speed = dt / SPEED_FILTER_TAU
        self.a_gate = dt / nb["gate_tau"]
        self.reset()

    def reset(self) -> None:
        b = self.bp.size
        nb = self.bp.numbers
        omega = nb["omega_init"].copy()
        if self.bp.flags["clamp_omega"]:
            omega = np.minimum(np.maximum(omega, nb["omega_min"]), nb["omega_max"])
        self.phi = np.zeros((b, self.n_max))
        self.alpha = np.zeros((b, self.n_max + 1))
        self.omega = omega
        self.omega_locked = omega.copy()
        self.locked_once = np.zeros(b, dtype=bool)
        self.since_start = np.full(b, np.inf)
        self.p_filt = np.ones(b)
        self.q_lp = np.zeros(b)
        self.still = np.full(b, np.inf)
        self.mismatch = np.zeros(b)
        self.walking = np.zeros(b, dtype=bool)
        self.gate = np.zeros(b) if self.bp.flags["gate_standing"] else np.ones(b)
        self.started = False
        self.relocks = np.zeros(b, dtype=np.int64)

    def step(
        self, q: np.ndarray, horizon: float | np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One sample for every row: (qhat, qpred, p, p_weight, gate), each (batch,)."""
        fl = self.bp.flags
        nb = self.bp.numbers
        dt = self.dt
        n = self.n_max
        if not self.started:
            self.started = True
            self.q_lp = q.astype(float).copy()
            if fl["init_offset"]:
                self.alpha[:, 0] = q

        phi = self.phi
        alpha = self.alpha
        omega = self.omega
        w_h = omega * horizon
        sines = np.sin(phi)
        cosines = np.cos(phi)
        qhat = alpha[:, 0].copy()
        qpred = alpha[:, 0].copy()
        vhat = np.zeros_like(qhat)
        for k in range(n):  # sequential sums: the scalar form's order, bit for bit
            a = alpha[:, k + 1]
            qhat = qhat + a * sines[:, k]
            qpred = qpred + a * np.sin(phi[:, k] + (k + 1) * w_h)
            vhat = vhat + (k + 1) * a * cosines[:, k]
        vhat = vhat * omega
        p = q - qhat

        was_walking = self.walking
        if fl["gate_standing"]:
            speed = (q - self.q_lp) / SPEED_FILTER_TAU
            self.q_lp = self.q_lp + self.a_speed * (q - self.q_lp)
            moving = np.abs(speed) > nb["standing_speed"]
            self.still = np.where(moving, 0.0, self.still + dt)
            if fl["stop_detect"]:
                expect = np.abs(vhat) > STOP_SPEED_RATIO * nb["standing_speed"]
                self.mismatch = np.where(~moving & expect, self.mismatch + dt, 0.0)
                self.still = np.where(
                    self.mismatch >= nb["stop_tau"],
                    np.maximum(self.still, nb["activity_tau"]),
                    self.still,
                )
            self.walking = self.still < nb["activity_tau"]
            start = self.walking & ~was_walking
            self.p_filt = np.where(start, np.maximum(self.p_filt, P_START), self.p_filt)
            self.since_start = np.where(start, 0.0, self.since_start)
            self.gate = self.gate + self.a_gate * (self.walking.astype(float) - self.gate)
            g = self.gate
        else:
            g = np.ones_like(p)
        omega_b = np.minimum(np.maximum(omega, nb["omega_min"]), nb["omega_max"])
        abs_p = np.abs(p)
        if fl["filter_p"]:
            if fl["release_per_stride"]:
                release = nb["p_release_strides"] * TWO_PI / omega_b
            else:
                release = nb["p_filter_tau"]
            tau_f = np.where(abs_p > self.p_filt, nb["p_attack_tau"], release)
            self.p_filt = self.p_filt + dt / tau_f * (abs_p - self.p_filt)
            p_w = self.p_filt
        else:
            p_w = abs_p

        if fl["scale_gains"]:
            r = omega / nb["gain_omega_ref"]
            kp = nb["k_phi"] * r * p * g
            ka = nb["k_alpha"] * r * p
            ko = nb["k_omega"] * (r * r)
        else:
            kp = nb["k_phi"] * p * g
            ka = nb["k_alpha"] * p
            ko = nb["k_omega"]
        if fl["error_boost"]:
            bst = 1.0 + (nb["boost_gain"] - 1.0) * np.minimum(1.0, p_w / nb["boost_p"])
            ka = ka * bst
        if fl["start_boost"]:
            f = 1.0 + (nb["start_gain"] - 1.0) * np.exp(-self.since_start / nb["start_strides"])
            kp = kp * f
            ka = ka * f
            ko = ko * f
            self.since_start = self.since_start + dt * omega_b / TWO_PI
        ka_i = ka * g
        cos1 = cosines[:, 0]
        new_phi = phi + dt * (self.harmonic[None, :] * omega[:, None] + kp[:, None] * cosines)
        alpha[:, 1:] = alpha[:, 1:] + (dt * ka_i)[:, None] * sines * self.mask
        alpha[:, 0] = alpha[:, 0] + dt * ka
        omega = omega + dt * ko * p * g * cos1
        phi = new_phi

        if fl["positive_amplitude"]:
            neg = alpha[:, 1:] < 0.0
            alpha[:, 1:] = np.where(neg, -alpha[:, 1:], alpha[:, 1:])
            phi = np.where(neg, phi + math.pi, phi)
        if n >= 2 and self.bp.lock_guard.any():
            phi, omega = self._lock_guard(phi, alpha, omega)
        if fl["clamp_omega"]:
            omega = np.minimum(np.maximum(omega, nb["omega_min"]), nb["omega_max"])
            amax = nb["amplitude_max"][:, None]
            alpha[:, 1:] = np.minimum(np.maximum(alpha[:, 1:], -amax), amax)
            phi = np.where(np.abs(phi) > TWO_PI, np.fmod(phi, TWO_PI), phi)
        if fl["restart_on_stop"]:
            locked = self.walking & (g > 0.9) & (p_w < LOCKED_FRACTION * alpha[:, 1])
            self.omega_locked = np.where(
                locked,
                self.omega_locked + dt / LOCKED_OMEGA_TAU * (omega - self.omega_locked),
                self.omega_locked,
            )
            stop = ~locked & was_walking & ~self.walking & self.locked_once
            self.locked_once = (self.locked_once | locked) & ~stop
            omega = np.where(stop, self.omega_locked, omega)
            self.gate = np.where(stop, 0.0, self.gate)
            phi = np.where(stop[:, None], 0.0, phi)
            alpha[:, 1:] = np.where(stop[:, None], 0.0, alpha[:, 1:])
        self.phi = phi
        self.omega = omega
        if fl["relative_w"]:
            p_w = p_w * nb["w_amplitude_ref"] / np.maximum(np.abs(alpha[:, 1]), AMPLITUDE_FLOOR)
        return qhat, qpred, p, p_w, g

    def _lock_guard(
        self, phi: np.ndarray, alpha: np.ndarray, omega: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Re-seat rows whose oscillator j >= 2 outweighs the first (see oscillators.py)."""
        nb = self.bp.numbers
        n_row = self.bp.n
        j = np.arange(2, self.n_max + 1)  # candidate harmonics, columns 2..N of alpha
        amp = alpha[:, 2:]
        cond = (
            (amp > (nb["lock_ratio"] * alpha[:, 1])[:, None])
            & (amp > nb["lock_min_amplitude"][:, None])
            & (j[None, :] * omega[:, None] <= nb["omega_max"][:, None])
            & (j[None, :] <= n_row[:, None])
            & self.bp.lock_guard[:, None]
        )
        lock = cond.any(axis=1)
        if not lock.any():
            return phi, omega
        # the first largest amplitude among the candidates, as the scalar loop picks it
        jl = j[np.argmax(np.where(cond, amp, -np.inf), axis=1)]  # (B,)
        jl = np.where(lock, jl, 1)
        omega = np.where(lock, jl * omega, omega)
        src = jl[:, None] * self.harmonic[None, :].astype(np.int64)  # oscillator j*i
        ok = src <= n_row[:, None]
        idx = np.minimum(src - 1, self.n_max - 1)
        src_phi = np.take_along_axis(phi, idx, axis=1)
        src_alpha = np.take_along_axis(alpha[:, 1:], idx, axis=1)
        base = src_phi[:, :1]  # the new fundamental: the old oscillator j
        re_phi = np.where(ok, src_phi, self.harmonic[None, :] * base)
        re_alpha = np.where(ok, src_alpha, 0.0)
        phi = np.where(lock[:, None], re_phi, phi)
        alpha[:, 1:] = np.where(lock[:, None], re_alpha, alpha[:, 1:])
        self.relocks += lock
        return phi, omega
