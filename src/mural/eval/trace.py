"""Per-frame JSONL traces of the anytime runtime: one JSON object per line, per frame.

A trace is a log, not a result: lines are appended and flushed as frames finish, so a run
that dies halfway leaves every finished frame on disk (an atomic write at the end would lose
them all). A reader should ignore a truncated last line.

Fields (times in ms): token, scene, timestamp, method, deadline_ms, resolution (pillar size
name or null), synthesized, reason, predicted (per stage + total, or null), measured (per
stage + total), latency_ms (scheduling included), overhead_ms, met, ran, used ("own": this
frame's output; "standin": the buffered or forecast on-time output), num_detections (of the
output used), forecasts_used, crop_width, full_width, region_drop, tiles (VALO).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from mural.anytime.runtime import Result

REQUIRED_FIELDS: tuple[str, ...] = (
    "token", "scene", "deadline_ms", "resolution", "reason", "predicted", "measured", "met",
    "num_detections", "forecasts_used",
)


def _finite(x: float) -> float | None:
    return x if math.isfinite(x) else None


def trace_record(token: str, scene: str, timestamp: float, method: str, result: Result,
                 used: str, num_detections: int) -> dict[str, Any]:
    """The trace line of one frame."""
    res = result.resolution
    pred = result.predicted
    return {
        "token": token,
        "scene": scene,
        "timestamp": timestamp,
        "method": method,
        "deadline_ms": 1e3 * result.deadline,
        "resolution": res.name if res is not None else None,
        "synthesized": res.synthesized if res is not None else None,
        "reason": result.reason,
        "predicted": pred.as_ms() if pred is not None else None,
        "measured": result.times.as_ms(),
        "latency_ms": _finite(1e3 * result.latency),
        "overhead_ms": _finite(1e3 * result.overhead),
        "met": bool(result.deadline_met),
        "ran": bool(result.ran),
        "used": used,
        "num_detections": int(num_detections),
        "forecasts_used": int(result.forecasts_used),
        "crop_width": result.crop_width,
        "full_width": result.full_width,
        "region_drop": int(result.region_drop),
        "tiles": list(result.tiles),
    }


class TraceWriter:
    """Appends one line per frame to ``path`` and flushes it (``mode="w"`` starts afresh)."""

    def __init__(self, path: str | Path, mode: str = "w") -> None:
        if mode not in ("w", "a"):
            raise ValueError(f"TraceWriter: mode must be 'w' or 'a', got {mode!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] | None = self.path.open(mode)
        self.lines = 0

    def write(self, record: dict[str, Any]) -> None:
        if self._file is None:
            raise ValueError(f"{self.path}: trace already closed")
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        self.lines += 1

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def read_trace(path: str | Path) -> list[dict[str, Any]]:
    """Every complete line of a trace (a truncated last line is skipped)."""
    out = []
    for line in Path(path).read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out
