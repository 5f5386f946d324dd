"""What CAN tracing costs the 1 kHz path, and how fast replay-can replays (printed, no
assertions).

1. µs per DriveNetwork.cycle (2 hips, simulated drives and plants, `virtual` bus,
   synchronous pump) without a trace, with the session trace (hardware.can.trace, BLF)
   and with the session trace plus a trial trace (a recording running), and for
   comparison the session trace written inline in the control thread (as before
   frames.TraceWriter): wall time per cycle (mean, p99, max) and the control thread's
   own CPU time (mean, max). Inline, the max is the cycle in which python-can's BLF
   writer compresses and writes a container (every 128 KiB of frames).
2. replay-can: SYNCs replayed per second (controller/canopen/replay.py) on the trace
   of part 1.

    .venv/bin/python bench/bench_trace.py [--cycles 5000]
"""

from __future__ import annotations

import argparse
import gc
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can

from controller.canopen.frames import close_writer, write_frame
from controller.canopen.replay import replay_trace
from controller.config import Params, apply_patch
from controller.sim.channel import SimulatedBus


class InlineWriter:
    """The session trace written in the control thread (before TraceWriter)."""

    def __init__(self, writer: can.Listener) -> None:
        self.writer = writer
        self.error = None

    def put(self, msg: can.Message) -> None:
        write_frame(self.writer, msg)

    def close(self) -> None:
        close_writer(self.writer)


def cycles(
    params: Params, n: int, trial: Path | None = None, inline: bool = False
) -> tuple[list[float], list[float]]:
    with SimulatedBus(params, channel=f"bench-{uuid.uuid4()}") as sim:
        net = sim.master_network()
        if inline:
            net.trace.close()
            net.trace = net._io.writer = InlineWriter(can.Logger(params.hardware.can.trace))
        net.bring_up()
        gc.collect()  # a full collection now, not in one variant's measured cycles by chance
        if trial is not None:
            trace = net.open_trial_trace(trial)
            assert trace is not None
            net.attach_trial_trace(trace)
        out, cpu = [], []
        clock, thread_clock = time.perf_counter, time.thread_time
        for i in range(n):
            tau = 0.1 if i % 200 < 100 else -0.1
            t0, c0 = clock(), thread_clock()
            net.cycle({"hip_right": tau, "hip_left": -tau})
            out.append((clock() - t0) * 1e6)
            cpu.append((thread_clock() - c0) * 1e6)
        if trial is not None:
            detached = net.detach_trial_trace()
            assert detached is not None
            detached.close()
        net.close()
    return out, cpu


def show(name: str, times: tuple[list[float], list[float]]) -> None:
    us, cpu = times
    s = sorted(us)
    p99 = s[int(0.99 * (len(s) - 1))]
    print(
        f"{name:24s} wall mean {statistics.fmean(us):6.1f} p99 {p99:7.1f} max {s[-1]:8.1f} µs"
        f" | control thread CPU mean {statistics.fmean(cpu):6.1f} max {max(cpu):7.1f} µs"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Params()
        session = Path(tmp) / "session.blf"
        traced = apply_patch(base, {"hardware": {"can": {"trace": str(session)}}})
        show("no trace", cycles(base, args.cycles))
        show("session trace", cycles(traced, args.cycles))
        show("session + trial trace", cycles(traced, args.cycles, Path(tmp) / "trial.blf"))
        show("session trace, inline", cycles(traced, args.cycles, inline=True))
        size = session.stat().st_size
        print(f"session trace: {size / 1024:.0f} KiB for {args.cycles} cycles "
              f"({size / args.cycles:.1f} bytes per cycle)")  # fmt: skip
        t0 = time.perf_counter()
        result = replay_trace(session, base)
        took = time.perf_counter() - t0
        rate = f"{result.syncs / took:,.0f} SYNCs/s, {result.frames / took:,.0f} frames/s"
        print(f"replay-can: {result.syncs} SYNCs, {result.frames} frames in {took:.2f} s ({rate})")


if __name__ == "__main__":
    main()
