"""What the live session summary costs the web side (app/session.py), by trial length.

Records a short walk on the simulator (headless `exoassist run --record`, 1 kHz), then
builds trials of the given lengths from it (its rows repeated with `t` running on, as
the recorder would have written them) and times, per length:

  first look      LiveSummary.refresh() on the whole file (a browser opened mid-trial)
  next look       refresh() after 2 s more of rows (what every refresh costs)
  at stop         the final summary as the clinic makes it: the live reader takes the
                  last 0.5 s of rows (LiveSession.final)
  from the file   summarize_file() on the closed file (the path without a live reader)

and the share of one core the live summary then takes (next look / its pause, the
pause being at least 2 s and at least nine times the look).

Usage: .venv/bin/python bench/bench_session.py [--minutes 1 5 10]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from app.session import MAX_SHARE, REFRESH_S, LiveSummary  # noqa: E402
from app.summary import summarize_file  # noqa: E402


def record(out: Path, seconds: float) -> tuple[bytes, list[bytes]]:
    subprocess.run(
        [sys.executable, "-m", "app.cli", "run", "--duration", str(seconds), "--record",
         str(out), "-q"],
        cwd=ROOT, check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    lines = out.read_bytes().splitlines(keepends=True)
    return lines[0], lines[1:]


def shifted(rows: list[bytes], dt_total: float, k: int) -> list[bytes]:
    """The rows again, `k` times the base length later (t is the first cell)."""
    out = []
    for row in rows:
        t, _, rest = row.partition(b",")
        out.append(f"{float(t) + k * dt_total:.6f}".encode() + b"," + rest)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, nargs="+", default=[1.0, 5.0, 10.0])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base_s = 20.0
        header, rows = record(Path(tmp) / "base.csv", base_s)
        rate = len(rows) / base_s
        print(f"base recording: {len(rows)} rows, {rate:.0f} Hz")
        for minutes in args.minutes:
            path = Path(tmp) / f"trial-{minutes:g}min.csv"
            copies = max(1, round(minutes * 60 / base_s))
            with path.open("wb") as f:
                f.write(header)
                for k in range(copies):
                    f.writelines(shifted(rows, base_s, k))
            live = LiveSummary(path)
            t0 = time.perf_counter()
            live.refresh()
            first = time.perf_counter() - t0
            more = shifted(rows[: round(2 * rate)], base_s, copies)
            with path.open("ab") as f:
                f.writelines(more)
            t0 = time.perf_counter()
            s = live.refresh()
            nxt = time.perf_counter() - t0
            with path.open("ab") as f:
                f.writelines(shifted(rows[: round(0.5 * rate)], base_s, copies + 1))
            t0 = time.perf_counter()
            live.refresh(complete=True)
            final = time.perf_counter() - t0
            t0 = time.perf_counter()
            summarize_file(path)
            whole = time.perf_counter() - t0
            pause = max(REFRESH_S, nxt * (1 - MAX_SHARE) / MAX_SHARE)
            size = path.stat().st_size / 1e6
            print(
                f"{minutes:5.1f} min ({size:6.0f} MB, {s.strides} strides): first look "
                f"{first:6.2f} s, next look {nxt:5.2f} s, at stop {final:5.2f} s, from the "
                f"file {whole:6.2f} s; "
                f"live share of a core {nxt / (nxt + pause):.1%}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
