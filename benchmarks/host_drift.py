"""Did the host's speed change while a measured benchmark ran? A probe frame timed in blocks.

A calibrate-then-validate benchmark reads a host that slows down (or speeds up) between the
two as prediction error: the fits are of one host and the frames of another. So it times one
fixed frame at one resolution in a short block before calibration, between calibration and
validation and after validation, and compares the blocks' medians. A run whose blocks differ
by more than the tolerance measured the host, not the predictor: the benchmark still writes
its JSON (nothing measured is thrown away) but marks it, says so and exits non-zero, and
``report.py`` prints the mark beside its table.

Block medians, not single runs: one preempted run must not condemn a good run, and a block of
15 runs of a 200 ms frame costs 3 s against a calibration's 15 minutes.

Beside each block, and over each long phase of the benchmark (calibration, the val drive), it
records the CPU steal share: of all the VM's CPU time in that interval, the part the
hypervisor ran other guests on (``/proc/stat``'s steal column; None where the kernel keeps
none). Steal is the one kind of host interference a guest can see directly; a drift with
little steal came from what it cannot (neighbours on the shared caches and memory bus, the
host's clock speed).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from torch import nn

from mural.anytime.heap import keep_freed_memory
from mural.anytime.timing import apply_resolution, run_timed
from mural.types import PointCloud, Resolution

DEFAULT_TOLERANCE = 0.05  # the quiet host's block medians agree within 1-3 % (thread_jitter.py)
DEFAULT_RUNS = 15
PROC_STAT = Path("/proc/stat")


def cpu_jiffies(stat: Path = PROC_STAT) -> tuple[int, int] | None:
    """(steal, total) CPU time of all cores since boot, in jiffies; None where unreadable."""
    try:
        fields = stat.read_text().split("\n", 1)[0].split()
        values = [int(v) for v in fields[1:]]
    except (OSError, ValueError):
        return None
    # cpu user nice system idle iowait irq softirq steal [guest guest_nice]: guest time is
    # already counted in user, so the total stops at steal
    if fields[:1] != ["cpu"] or len(values) < 8:
        return None
    return values[7], sum(values[:8])


class StealMeter:
    """The CPU steal share of the time since it was made: see the module doc."""

    def __init__(self, stat: Path = PROC_STAT) -> None:
        self.stat = stat
        self.start = cpu_jiffies(stat)

    def share(self) -> float | None:
        end = cpu_jiffies(self.stat)
        if self.start is None or end is None or end[1] <= self.start[1]:
            return None
        return (end[0] - self.start[0]) / (end[1] - self.start[1])


def _percent(share: float | None) -> str:
    return "steal n/a" if share is None else f"steal {100 * share:.1f}%"


@dataclass
class ProbeBlock:
    label: str  # where in the benchmark it ran, e.g. "before calibration"
    at: str  # UTC time
    median_ms: float
    runs_ms: list[float]
    steal_share: float | None = None  # of the VM's CPU time during the block (None: unknown)


@dataclass
class HostDrift:
    """Probe blocks of one benchmark run and the verdict on them."""

    resolution: str
    tolerance: float = DEFAULT_TOLERANCE
    blocks: list[ProbeBlock] = field(default_factory=list)
    phase_steal: dict[str, float | None] = field(default_factory=dict)  # phase -> steal share

    @property
    def drift(self) -> float:
        """Slowest block median over the fastest, minus 1 (0 with fewer than two blocks)."""
        meds = [b.median_ms for b in self.blocks]
        return max(meds) / min(meds) - 1.0 if len(meds) > 1 else 0.0

    @property
    def ok(self) -> bool:
        return self.drift <= self.tolerance

    def verdict(self, consequence: str = "the errors measure the host, not the predictor") -> str:
        meds = ", ".join(f"{b.label} {b.median_ms:.1f} ms ({_percent(b.steal_share)})"
                         for b in self.blocks)
        phases = "".join(f"; {_percent(v)} over {k}" for k, v in self.phase_steal.items())
        if self.ok:
            return f"host steady: probe medians {meds} (drift {100 * self.drift:.1f}%){phases}"
        return (f"host drifted {100 * self.drift:.1f}% (tolerance {100 * self.tolerance:.0f}%): "
                f"probe medians {meds}{phases}; {consequence}. Rerun on a quiet machine (check "
                "with benchmarks/thread_jitter.py first)")

    def to_json(self) -> dict:
        return {"resolution": self.resolution, "tolerance": self.tolerance,
                "drift": self.drift, "ok": self.ok, "blocks": [asdict(b) for b in self.blocks],
                "phase_steal": self.phase_steal}


def probe(model: nn.Module, cloud: PointCloud, resolution: Resolution, label: str,
          runs: int = DEFAULT_RUNS) -> ProbeBlock:
    """Time ``cloud`` end to end ``runs`` times at ``resolution`` (after one untimed run), under
    the malloc policy of calibration and measured timing. The model is left at ``resolution``."""
    # The block before calibration would otherwise time another malloc policy than the blocks
    # after it (calibration sets it), and compare the two as the host's drift.
    keep_freed_memory()
    apply_resolution(model, resolution)
    run_timed(model, cloud)  # the first run after a switch is slower
    steal = StealMeter()
    ms = [1e3 * run_timed(model, cloud).times.total for _ in range(runs)]
    return ProbeBlock(label, time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()),
                      statistics.median(ms), ms, steal.share())
