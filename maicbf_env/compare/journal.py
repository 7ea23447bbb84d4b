"""The sweep's journal ``OUT/cells.jsonl``: one fsynced line per finished cell, read back on start
(an interrupted sweep resumes; a torn last line is skipped)."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np


def read_journal(path: Path) -> dict[str, dict]:
    """key -> last record of ``cells.jsonl``; a torn last line (a kill mid-write) is skipped."""
    done: dict[str, dict] = {}
    if not path.exists():
        return done
    with open(path, "rb") as f:
        for raw in f:
            try:
                rec = json.loads(raw.decode("utf-8"))
            except (ValueError, UnicodeDecodeError):
                continue
            if isinstance(rec, dict) and "key" in rec and "row" in rec:
                done[rec["key"]] = rec
    return done


def append_line(path: Path, line: str) -> None:
    """Append one line to the journal and fsync before returning: a kill loses at most that line."""
    if "\n" in line:
        raise ValueError("append_line takes a single line")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab") as f:
        f.write(line.encode("utf-8") + b"\n")
        f.flush()
        os.fsync(f.fileno())


def _end_torn_line(path: Path) -> None:
    """A kill mid-append leaves a line without its newline: end it, so the next record starts clean."""
    if path.exists() and path.stat().st_size:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
        if torn:
            with open(path, "ab") as f:
                f.write(b"\n")
                f.flush()
                os.fsync(f.fileno())


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.bool_):
        return bool(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _clean(v):
    """JSON has no inf/nan: write them as null-free strings the CSV also uses."""
    if isinstance(v, float) and not math.isfinite(v):
        return "inf" if v > 0 else ("-inf" if v < 0 else "nan")
    return v


def _record_line(rec: dict) -> str:
    slim = {k: v for k, v in rec.items() if k not in ("frames", "step_ms")}
    slim["row"] = {k: _clean(v) for k, v in rec["row"].items()}
    return json.dumps(slim, default=_json_default, sort_keys=True, allow_nan=False)
