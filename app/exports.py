"""A finished trial's derived files: the MCAP export and the report figure.

Each is made in a child process at low priority: matplotlib and the MCAP writer are
CPU-heavy Python, and in the web process they would hold the GIL against the threads
that serve the clinician. Both write atomically, so a kill leaves the old file or none;
the next start makes what is missing (Clinic's recovery).
"""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

log = logging.getLogger("exoassist.exports")
# the folder that holds the `app` package: the child processes import it from there
# when this is a source tree that is not installed
_IMPORT_ROOT = Path(__file__).resolve().parent.parent
TIMEOUT_S = 900.0

MCAP_CODE = (
    "import sys; from controller.mcap_export import export_mcap; "
    "export_mcap(sys.argv[1], sys.argv[2])"
)
REPORT_CODE = (
    "import sys; from app.report import draw_report; draw_report(sys.argv[1], sys.argv[2])"
)
_CODES = {"mcap": MCAP_CODE, "report_png": REPORT_CODE}


def export_targets(csv_path: Path) -> dict[str, Path]:
    """The derived files of a recording, by the trial's file kind."""
    stem = csv_path.name.removesuffix(".gz").removesuffix(".csv")
    return {
        "mcap": csv_path.with_name(stem + ".mcap"),
        "report_png": csv_path.with_name(stem + ".png"),
    }


def export_current(out: Path, csv_path: Path) -> bool:
    """`out` exists and is not older than the recording it was made from."""
    return out.exists() and out.stat().st_mtime >= csv_path.stat().st_mtime


def export(kind: str, csv_path: Path, out: Path) -> Path | None:
    """Make one derived file in a child process; its path, or None (logged) if it failed."""
    cmd = ["nice", "-n", "10", sys.executable, "-c", _CODES[kind], str(csv_path), str(out)]
    try:
        done = subprocess.run(
            cmd, capture_output=True, text=True, timeout=TIMEOUT_S, cwd=_IMPORT_ROOT
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        log.warning("%s of %s: %s", kind, csv_path.name, exc)
        return None
    if done.returncode != 0 or not out.exists():
        # the child's last line says why; its traceback is for --log-level debug
        why = (done.stderr.strip().splitlines() or [f"exit code {done.returncode}"])[-1]
        log.warning("%s of %s failed: %s", kind, csv_path.name, why)
        log.debug("%s of %s: %s", kind, csv_path.name, done.stderr[-4000:])
        return None
    return out
