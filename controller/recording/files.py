"""Atomic files: JSON written whole under a temporary name, then renamed; a kill's
leftovers found by their owner's pid and removed at the next start."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import re
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.recording.schema import FILE_MODE, sidecar_path, trace_path

log = logging.getLogger("exoassist.recording")


def _json_default(obj: Any) -> Any:
    if hasattr(obj, "model_dump"):
        return obj.model_dump(mode="json")
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, frozenset, tuple)):
        return list(obj)
    return repr(obj)


def _finite_json(obj: Any) -> Any:
    """NaN/inf are not JSON: store them as None."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_json(v) for v in obj]
    return obj


def json_text(data: Any) -> str:
    """JSON of plain data, pydantic models and numpy values; NaN/inf become null."""
    return json.dumps(_finite_json(json.loads(json.dumps(data, default=_json_default))), indent=2)


def temp_prefix(path: Path) -> str:
    """The name prefix of a temporary file next to `path` (for mkstemp, suffix ".tmp"):
    it holds the writer's pid, so that remove_stale_temps() knows whose it was."""
    return f".{path.name}.{os.getpid()}."


_TEMP_NAME = re.compile(r"\..+\.(\d+)\.[^.]+\.tmp")


def remove_stale_temps(directory: Path) -> list[Path]:
    """Remove the temporary files (temp_prefix) in `directory` whose writer process is
    gone: what a kill left between the write and the rename. Returns them."""
    return remove_orphans(directory, _TEMP_NAME)


def remove_orphans(directory: Path, owned: re.Pattern[str]) -> list[Path]:
    """Remove the files of `directory` whose whole name matches `owned`, with the owning
    process's pid as its first group, where that process is gone; returns them. Files
    of live owners stay, whoever they are; nothing happens where `directory` is not."""
    removed: list[Path] = []
    try:
        names = os.listdir(directory)
    except OSError:
        return removed
    for name in names:
        m = owned.fullmatch(name)
        if m is None or pid_alive(int(m.group(1))):
            continue
        try:
            os.unlink(directory / name)
        except FileNotFoundError:
            continue  # another starting process took it first
        except OSError as exc:
            log.warning("stale file %s: %s", directory / name, exc.strerror)
            continue
        removed.append(directory / name)
    return removed


def pid_alive(pid: int) -> bool:
    """Whether a process with this pid exists (of any user)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def write_temp(path: Path, text: str) -> Path:
    """`text` in a fsynced temporary file next to `path` (for os.replace)."""
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path), suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, FILE_MODE)
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return Path(tmp)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` to a temporary file in the same folder, fsync, then os.replace: a
    reader (or a kill) never finds half a file."""
    path = Path(path)
    tmp = write_temp(path, text)
    try:
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def write_json_atomic(path: str | Path, data: Any) -> Path:
    """Write JSON atomically (write_text_atomic)."""
    return write_text_atomic(path, json_text(data))


class OutputPathError(ValueError):
    """An output path a command must not write; the message names it and why."""


def check_output_paths(outputs: Sequence[Path], inputs: Sequence[Path] = ()) -> None:
    """Refuse, before any work, an output that lies in a folder that does not exist, is
    a folder, is named twice, or would replace an input or a file that belongs to one
    (its sidecar, its CAN trace). `outputs` lists every file the command writes, the
    sidecars it writes included."""
    protected: dict[Path, str] = {}
    for inp in inputs:
        for path, what in (
            (trace_path(inp), f"the CAN trace of {inp}"),
            (sidecar_path(inp), f"the sidecar of {inp}"),
            (inp, f"the input {inp}"),
        ):
            protected[path.resolve()] = what
    seen: dict[Path, Path] = {}
    for out in outputs:
        resolved = out.resolve()
        if resolved in protected:
            raise OutputPathError(f"{out}: the output would overwrite {protected[resolved]}")
        if resolved in seen:
            raise OutputPathError(f"{out}: the outputs collide (also written as {seen[resolved]})")
        seen[resolved] = out
        if not out.parent.is_dir():
            raise OutputPathError(f"{out}: folder {out.parent} does not exist")
        if out.is_dir():
            raise OutputPathError(f"{out}: is a folder")
