"""Resolution-aware batch norm: one BatchNorm per input resolution, all other weights shared.

Feature statistics change with the pillar size (the paper's "Multi-Resolution Training and
Inference", after RS-Nets), so every BatchNorm of a network is replaced by a
:class:`ResolutionAwareBatchNorm` holding one BatchNorm of the same kind per resolution slot.
The active slot is run-time state (:func:`set_resolution`), not part of the state dict.

State dict layout: a BatchNorm at ``a.b.bn`` becomes ``a.b.bn.slots.<i>.<param>`` for slot
``i`` (``weight``, ``bias``, ``running_mean``, ``running_var``, ``num_batches_tracked``).
Works on any ``nn.Module``: the recursion follows ``named_children``, so BatchNorms inside
``nn.Sequential``, ``nn.ModuleList``, ``nn.ModuleDict`` and custom blocks are all found.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

#: The BatchNorm kinds replaced; a slot is a deep copy, so it keeps the kind and settings.
BATCH_NORMS: tuple[type[nn.Module], ...] = (
    nn.BatchNorm1d,
    nn.BatchNorm2d,
    nn.BatchNorm3d,
    nn.SyncBatchNorm,
)


class ResolutionAwareBatchNorm(nn.Module):
    """``num_slots`` independent copies of one BatchNorm; ``forward`` uses the active one."""

    def __init__(self, bn: nn.Module, num_slots: int) -> None:
        super().__init__()
        if not isinstance(bn, BATCH_NORMS):
            raise TypeError(f"ResolutionAwareBatchNorm wraps a BatchNorm, got {type(bn).__name__}")
        _check_slot_count(num_slots)
        # deep copies carry the parameters and running statistics, so a pretrained
        # single-resolution network is a valid start for every slot
        self.slots = nn.ModuleList(copy.deepcopy(bn) for _ in range(num_slots))
        self.index = 0

    @property
    def num_slots(self) -> int:
        return len(self.slots)

    def set_resolution(self, index: int) -> None:
        if not isinstance(index, int) or isinstance(index, bool):
            raise TypeError(f"resolution slot index must be an int, got {index!r}")
        if not 0 <= index < self.num_slots:
            raise IndexError(
                f"resolution slot {index} out of range: this norm holds {self.num_slots} slots"
            )
        self.index = index

    @property
    def active(self) -> nn.Module:
        """The BatchNorm of the active slot."""
        return self.slots[self.index]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.active(x)

    def extra_repr(self) -> str:
        return f"num_slots={self.num_slots}, active={self.index}"


def _check_slot_count(num_slots: int) -> None:
    if not isinstance(num_slots, int) or isinstance(num_slots, bool) or num_slots < 1:
        raise ValueError(f"number of resolution slots must be a positive int, got {num_slots!r}")


def _slot_count(resolutions: int | list | tuple) -> int:
    count = len(resolutions) if isinstance(resolutions, list | tuple) else resolutions
    _check_slot_count(count)
    return count


def resolution_norms(module: nn.Module) -> list[tuple[str, ResolutionAwareBatchNorm]]:
    """Every resolution-aware norm of ``module`` with its name, in registration order."""
    found: list[tuple[str, ResolutionAwareBatchNorm]] = []
    _collect_norms(module, "", found)
    return found


def _collect_norms(module: nn.Module, prefix: str,
                   found: list[tuple[str, ResolutionAwareBatchNorm]]) -> None:
    # by hand rather than named_modules(): the runtime switches resolution every frame, and
    # named_modules() took 0.6 ms a call on PointPillars (600 modules), walking into every
    # norm's own BatchNorms too
    if isinstance(module, ResolutionAwareBatchNorm):
        found.append((prefix.rstrip("."), module))
        return
    for name, child in module._modules.items():
        if child is not None:
            _collect_norms(child, f"{prefix}{name}.", found)


def plain_batch_norms(module: nn.Module) -> list[str]:
    """Names of the BatchNorms of ``module`` that are not inside a resolution-aware norm."""
    found: list[str] = []
    _collect_plain(module, "", found)
    return found


def _collect_plain(module: nn.Module, prefix: str, found: list[str]) -> None:
    for name, child in module.named_children():
        full = f"{prefix}{name}"
        if isinstance(child, BATCH_NORMS):
            found.append(full)
        elif not isinstance(child, ResolutionAwareBatchNorm):
            _collect_plain(child, f"{full}.", found)


def is_resolution_aware(module: nn.Module) -> bool:
    return bool(resolution_norms(module))


def num_slots(module: nn.Module) -> int:
    """The slot count shared by every resolution-aware norm of ``module`` (0 if none)."""
    return shared_slot_count([m for _, m in resolution_norms(module)])


def shared_slot_count(norms: list[ResolutionAwareBatchNorm]) -> int:
    """The slot count ``norms`` share (0 if there are none); they must agree."""
    counts = {m.num_slots for m in norms}
    if len(counts) > 1:
        raise ValueError(
            f"resolution-aware norms disagree on the number of slots: {sorted(counts)}"
        )
    return counts.pop() if counts else 0


def make_resolution_aware(module: nn.Module, resolutions: int | list | tuple) -> nn.Module:
    """Replace every BatchNorm in ``module`` by a :class:`ResolutionAwareBatchNorm`, in place.

    ``resolutions`` is the slot count or a list with one entry per slot. Returns ``module``
    (a new norm when ``module`` is itself a BatchNorm). Applying it again with the same
    count changes nothing; with another count it raises ``ValueError``.
    """
    count = _slot_count(resolutions)
    if isinstance(module, BATCH_NORMS):
        return ResolutionAwareBatchNorm(module, count)
    have = num_slots(module)
    if have and have != count:
        raise ValueError(
            f"{type(module).__name__} is already resolution-aware with {have} slots; "
            f"cannot convert it again to {count}"
        )
    _replace(module, count)
    return module


def _replace(module: nn.Module, count: int) -> None:
    for name, child in list(module.named_children()):
        if isinstance(child, BATCH_NORMS):
            setattr(module, name, ResolutionAwareBatchNorm(child, count))
        elif not isinstance(child, ResolutionAwareBatchNorm):
            _replace(child, count)


def set_resolution(module: nn.Module, index: int) -> None:
    """Switch every resolution-aware norm of ``module`` to slot ``index``."""
    for _, norm in resolution_norms(module):
        norm.set_resolution(index)


def active_slot(module: nn.Module) -> int | None:
    """The active slot of ``module``'s norms (None when it has none)."""
    slots = {m.index for _, m in resolution_norms(module)}
    if len(slots) > 1:
        raise ValueError(f"resolution-aware norms are on different slots: {sorted(slots)}")
    return slots.pop() if slots else None
