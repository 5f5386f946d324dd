"""The per-cycle recording: one definition for the loop, replay and tools.

A recording is two files:

- `REC.csv`: a header line, then one row per control cycle. Columns: `t`, then for each
  leg in order (`right` before `left`) `q`, `q_motor`, `qhat`, `qpred`, `p`, `w`,
  `omega`, `alpha0` … `alphaN`, `tau_t`, `tau_a`, `tau`, `assist`, each with the leg
  suffix (`q_right`, …). Floats are written with 9 decimals (1 nrad, 1 nNm, 1 ns), the
  assistance toggle as 0/1; a value that is not finite or beyond ±9999.999999999 is
  written in `%.9g` (`nan`, `inf`, `1e+05`).
- `REC.meta.json` (`sidecar_path(REC.csv)`): the configuration, subject, start time,
  software version, every parameter change (t, wall, key, old, new, source), faults and
  whether the recording was closed cleanly. It is always replaced atomically.

A path ending in `.gz` (`REC.csv.gz`, sidecar `REC.meta.json`) holds the same CSV
compressed with gzip, for long trials: about 2.7 times smaller (bench/RESULTS.md), and
read as it is by pandas (`pd.read_csv("REC.csv.gz")`) and `gzip -dc`.

`RecordingWriter` is built for the control loop: `append()` costs about a microsecond
(it queues references to the cycle's `JointOutput`s); rows are formatted and written by
`flush()` — from a background thread every `flush_interval` (default 0.5 s) or by the
caller — with one `os.write` per block of whole lines, so after a SIGKILL the CSV holds
every row up to the last flush and never a partial line (a power cut may still cut the
last line; `read_recording` drops it). A compressed recording keeps the same guarantee
because each block is one complete gzip member (gzip allows a file of several, read as
one stream): after a kill the file is whole members, every row up to the last flush; a
member cut by a power cut is dropped by `read_recording` with the rows it held (tools
that do not know this, pandas among them, stop there with an error). With `atomic=True`
(replay, exports) both files are written to temporary names and renamed at `close()`;
`abort()` or an exception in a `with` block removes them, so nothing partial is left
behind.

The package's modules: `schema.py` (columns, names, format), `csvformat.py` (the fast
CSV text), `files.py` (atomic files, a kill's leftovers), `writer.py`
(`RecordingWriter`), `reader.py` (`read_recording` and its parts). Their public names
are the package's, imported from here.
"""

from controller.recording.csvformat import format_rows
from controller.recording.files import (
    json_text,
    pid_alive,
    remove_orphans,
    remove_stale_temps,
    temp_prefix,
    write_json_atomic,
    write_temp,
    write_text_atomic,
)
from controller.recording.reader import (
    gunzip_members,
    header_names,
    leg_view,
    load_numeric,
    read_header,
    read_meta,
    read_recording,
)
from controller.recording.schema import (
    FILE_MODE,
    FLAG_SIGNALS,
    FORMAT,
    FORMAT_VERSION,
    SIGNALS_HEAD,
    SIGNALS_TAIL,
    RecordingError,
    columns,
    is_compressed,
    leg_signals,
    parse_columns,
    sidecar_path,
    software_version,
    trace_path,
)
from controller.recording.writer import RecordingWriter

__all__ = [
    "FILE_MODE",
    "FLAG_SIGNALS",
    "FORMAT",
    "FORMAT_VERSION",
    "SIGNALS_HEAD",
    "SIGNALS_TAIL",
    "RecordingError",
    "RecordingWriter",
    "columns",
    "format_rows",
    "gunzip_members",
    "header_names",
    "is_compressed",
    "json_text",
    "leg_signals",
    "leg_view",
    "load_numeric",
    "parse_columns",
    "pid_alive",
    "read_header",
    "read_meta",
    "read_recording",
    "remove_orphans",
    "remove_stale_temps",
    "sidecar_path",
    "software_version",
    "temp_prefix",
    "trace_path",
    "write_json_atomic",
    "write_temp",
    "write_text_atomic",
]  # fmt: skip
