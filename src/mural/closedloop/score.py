"""The detection score a box needs to reach the tracker: one value, or one per class.

A single threshold trades a late first detection of a half-hidden hazard against false and
misplaced boxes that stop the ego; per-class values let the classes whose errors strand the
ego (in the simulator, the detector calls double-parked vans "car" and turns their boxes
across the lane) keep a higher bar while the others get a lower one. Written as text
``DEFAULT[,CLASS=SCORE...]``, e.g. ``0.3,car=0.4``; :meth:`ScoreThreshold.describe` gives a
plain number where there is no per-class value, so run records of a single threshold read
the same as before per-class values existed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


class ScoreThresholdError(ValueError):
    """A threshold text or value that cannot be used."""


def parse_score(text: str, what: str) -> float:
    """``text`` as a score in [0, 1]; :class:`ScoreThresholdError` naming ``what`` otherwise."""
    try:
        value = float(text)
    except ValueError:
        raise ScoreThresholdError(f"{what}: expected a score in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise ScoreThresholdError(f"{what}: a score must be in [0, 1], got {value:g}")
    return value


@dataclass(frozen=True)
class ScoreThreshold:
    default: float
    per_class: tuple[tuple[str, float], ...] = ()  # sorted by class name

    def __post_init__(self) -> None:
        parse_score(str(self.default), "score threshold")
        for name, value in self.per_class:
            parse_score(str(value), f"score threshold of {name!r}")
        object.__setattr__(self, "per_class", tuple(sorted(self.per_class)))

    @classmethod
    def parse(cls, text: str | float | ScoreThreshold) -> ScoreThreshold:
        """``0.4``, ``"0.4"`` or ``"0.3,car=0.4,truck=0.35"``."""
        if isinstance(text, ScoreThreshold):
            return text
        if isinstance(text, int | float):
            return cls(parse_score(str(text), "score threshold"))
        default, *rest = [p.strip() for p in str(text).split(",")]
        per_class: dict[str, float] = {}
        for part in rest:
            name, eq, value = (p.strip() for p in part.partition("="))
            if not eq or not name:
                raise ScoreThresholdError(
                    f"score threshold {text!r}: {part!r} is not CLASS=SCORE (e.g. car=0.4)")
            if name in per_class:
                raise ScoreThresholdError(f"score threshold {text!r}: {name!r} given twice")
            per_class[name] = parse_score(value, f"score threshold of {name!r}")
        return cls(parse_score(default, "score threshold"), tuple(per_class.items()))

    def check_classes(self, class_names: Sequence[str]) -> None:
        """Raise naming any per-class entry the detector has no class for."""
        unknown = [n for n, _ in self.per_class if n not in class_names]
        if unknown:
            raise ScoreThresholdError(f"score threshold for {', '.join(unknown)}: the detector's "
                                      f"classes are {', '.join(class_names)}")

    def keep(self, names: Sequence[str], scores: np.ndarray) -> np.ndarray:
        """Which detections (class name, score) pass."""
        table = dict(self.per_class)
        bars = np.array([table.get(n, self.default) for n in names], dtype=np.float64)
        return np.asarray(scores, np.float64) >= bars

    def strictness(self) -> tuple[float, float]:
        """Orders thresholds by how much they drop: the default first, then the mean of the
        per-class values (for ties that go to the stricter one)."""
        values = [v for _, v in self.per_class] or [self.default]
        return self.default, float(np.mean(values))

    def describe(self) -> float | str:
        if not self.per_class:
            return self.default
        return ",".join([f"{self.default:g}", *(f"{n}={v:g}" for n, v in self.per_class)])

    def __str__(self) -> str:
        described = self.describe()
        return described if isinstance(described, str) else f"{described:g}"
