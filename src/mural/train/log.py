"""Reading a run's per-step training log (``log.jsonl``, written by the trainer).

A resumed run repeats the steps after its last checkpoint, so a step may be logged more than
once: its last record counts. Only the last line may be torn (a run killed mid-write).
"""

from __future__ import annotations

import json
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any


class TrainingLogError(ValueError):
    """A log that is missing or not a sequence of step records."""


@dataclass(frozen=True)
class TrainingLog:
    steps: int
    step_seconds: tuple[float, ...]  # each step's own time, in step order (pauses excluded)
    elapsed_seconds: float  # first to last logged step, pauses included

    @property
    def train_seconds(self) -> float:
        """The steps' own times summed: whatever else shared the machine is in them."""
        return float(sum(self.step_seconds))

    @property
    def median_step_seconds(self) -> float:
        return float(statistics.median(self.step_seconds)) if self.step_seconds else 0.0

    @property
    def seconds_at_median_step(self) -> float:
        """Steps x the median step: the run's cost without its slowest steps, which on a
        shared machine are other jobs' doing."""
        return self.steps * self.median_step_seconds


def read_training_log(path: str | Path) -> TrainingLog:
    path = Path(path)
    if not path.is_file():
        raise TrainingLogError(f"{path}: training log not found")
    by_step: dict[int, dict[str, Any]] = {}
    lines = path.read_text().splitlines()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            by_step[int(rec["step"])] = rec
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            if n < len(lines):
                raise TrainingLogError(f"{path}: line {n} is not a step record") from None
    if not by_step:
        raise TrainingLogError(f"{path}: no step records")
    recs = [by_step[s] for s in sorted(by_step)]
    times = [float(r["time"]) for r in recs if "time" in r]
    return TrainingLog(
        steps=max(by_step),
        step_seconds=tuple(float(r.get("seconds", 0.0)) for r in recs),
        elapsed_seconds=(max(times) - min(times)) if times else 0.0,
    )
