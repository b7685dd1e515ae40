"""The one-cycle learning-rate and momentum schedule of OpenPCDet's ``adam_onecycle``.

OpenPCDet (``pcdet/utils/train_utils/optimization/learning_schedules_fastai.py``, ``OneCycle``)
steps the schedule once per iteration, before the forward pass, with the 0-based iteration
index ``s`` of ``T`` in all:

- learning rate: cosine from ``lr_max / div_factor`` up to ``lr_max`` over the first
  ``int(pct_start * T)`` iterations, then cosine down to ``lr_max / div_factor / 1e4`` at ``T``;
- momentum (Adam's beta1): cosine from ``moms[0]`` (0.95) down to ``moms[1]`` (0.85) over the
  first phase, then back up to ``moms[0]``.

``torch.optim.lr_scheduler.OneCycleLR(cycle_momentum=True)`` uses the same cosine and the same
end points on AdamW's betas, but places the phase boundaries one iteration earlier (it reaches
``lr_max`` at ``pct_start * T - 1`` and the floor at ``T - 1``) and refuses to step past ``T``.
This module reproduces OpenPCDet instead, and is a pure function of the iteration index, so
resuming a run only needs the index (no scheduler state to save).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

FINAL_DIV = 1e4  # OpenPCDet's floor: the initial LR divided by 1e4


def annealing_cos(start: float, end: float, pct: float) -> float:
    """Cosine from ``start`` (pct 0) to ``end`` (pct 1)."""
    return end + (start - end) / 2.0 * (math.cos(math.pi * pct) + 1.0)


@dataclass(frozen=True)
class OneCycle:
    """LR and beta1 for each iteration of a ``total_steps``-iteration run."""

    total_steps: int
    lr_max: float
    div_factor: float = 10.0
    pct_start: float = 0.4
    moms: tuple[float, float] = (0.95, 0.85)

    def __post_init__(self) -> None:
        if self.total_steps < 1:
            raise ValueError(f"OneCycle: total_steps must be >= 1, got {self.total_steps}")
        if not self.lr_max > 0:
            raise ValueError(f"OneCycle: lr_max must be positive, got {self.lr_max}")
        if not self.div_factor > 0:
            raise ValueError(f"OneCycle: div_factor must be positive, got {self.div_factor}")
        if not 0.0 < self.pct_start < 1.0:
            raise ValueError(f"OneCycle: pct_start must be in (0, 1), got {self.pct_start}")

    @property
    def low_lr(self) -> float:
        return self.lr_max / self.div_factor

    @property
    def _boundary(self) -> int:
        return int(self.pct_start * self.total_steps)

    def _phase(self, step: int) -> tuple[bool, float]:
        """(in the warm-up phase, progress within the phase in [0, 1])."""
        if step < 0:
            raise ValueError(f"OneCycle: step must be >= 0, got {step}")
        step = min(step, self.total_steps)
        b = self._boundary
        if step < b:
            return True, step / b
        # a run shorter than 1 / pct_start iterations has no warm-up phase (b == 0)
        return False, (step - b) / max(1, self.total_steps - b)

    def lr_at(self, step: int) -> float:
        up, pct = self._phase(step)
        if up:
            return annealing_cos(self.low_lr, self.lr_max, pct)
        return annealing_cos(self.lr_max, self.low_lr / FINAL_DIV, pct)

    def momentum_at(self, step: int) -> float:
        up, pct = self._phase(step)
        hi, lo = self.moms
        return annealing_cos(hi, lo, pct) if up else annealing_cos(lo, hi, pct)

    def apply(self, optimizer: torch.optim.Optimizer, step: int) -> tuple[float, float]:
        """Set every param group's ``lr`` and beta1 for iteration ``step``; return both."""
        lr, mom = self.lr_at(step), self.momentum_at(step)
        for group in optimizer.param_groups:
            group["lr"] = lr
            if "betas" in group:
                group["betas"] = (mom, group["betas"][1])
            elif "momentum" in group:
                group["momentum"] = mom
        return lr, mom
