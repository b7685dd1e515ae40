"""The multi-resolution detector: a slot table of resolutions and one call to switch them.

A multi-resolution :class:`~mural.models.detector.Detector` carries ``detector.resolutions``,
a list of :class:`~mural.types.Resolution` in slot order: the trained ones first (the
config's ``pillar_sizes``, finest first), then any synthesized ones in the order they were
added. Slot ``i`` of every :class:`~mural.models.norm.ResolutionAwareBatchNorm` belongs to
``detector.resolutions[i]``. A detector with plain (shared) BatchNorm may carry a table too;
switching then changes only the grid.

:func:`set_resolution` switches the whole model at once: the encoder grid
(``detector.set_grid``), the BatchNorm slot and, through ``detector.grid``, the head decoding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from torch import nn

from mural.models.config import ModelConfig
from mural.models.norm import (
    is_resolution_aware,
    make_resolution_aware,
    num_slots,
    resolution_norms,
    shared_slot_count,
)
from mural.types import Resolution


class ResolutionError(ValueError):
    """A resolution the model does not hold, or a slot table that does not fit the model."""


def trained_resolutions(config: ModelConfig) -> list[Resolution]:
    """One trained slot per pillar size of ``config``, in the config's order."""
    return [Resolution(config.grid_for(s)) for s in config.pillar_sizes]


def resolutions_of(detector: nn.Module) -> list[Resolution]:
    """The detector's slot table (the config's trained sizes when it has none)."""
    table = getattr(detector, "resolutions", None)
    if table is None:
        return trained_resolutions(detector.config)
    return list(table)


def make_multires(
    detector: nn.Module,
    resolutions: Sequence[Resolution] | None = None,
    resolution_aware_bn: bool = True,
) -> nn.Module:
    """Give ``detector`` a slot table and, unless ``resolution_aware_bn`` is False (the
    shared-BN ablation), one BatchNorm slot per resolution. In place; returns ``detector``."""
    table = list(resolutions) if resolutions is not None else trained_resolutions(detector.config)
    _check_table(detector, table)
    if resolution_aware_bn:
        make_resolution_aware(detector, len(table))
    elif is_resolution_aware(detector) and num_slots(detector) != len(table):
        raise ResolutionError(
            f"the detector has {num_slots(detector)} BatchNorm slots, the table {len(table)}"
        )
    detector.resolutions = table
    set_resolution(detector, table[0])
    return detector


def _check_table(detector: nn.Module, table: Sequence[Resolution]) -> None:
    if not table:
        raise ResolutionError("a multi-resolution detector needs at least one resolution")
    sizes = [r.pillar_size for r in table]
    for i, size in enumerate(sizes):
        if any(math.isclose(size, other, rel_tol=1e-6) for other in sizes[:i]):
            raise ResolutionError(f"pillar size {size:g} m appears twice in {_names(table)}")
    for r in table:
        r.grid.check_stride(detector.total_stride)  # GridError names the nearest valid sizes


def _names(table: Sequence[Resolution]) -> str:
    return "[" + ", ".join(r.name + ("*" if r.synthesized else "") for r in table) + "]"


def resolution_index(detector: nn.Module, resolution: float | Resolution) -> int:
    """The slot of ``resolution`` (a pillar size in metres or a Resolution)."""
    table = resolutions_of(detector)
    size = resolution.pillar_size if isinstance(resolution, Resolution) else float(resolution)
    for i, r in enumerate(table):
        if math.isclose(r.pillar_size, size, rel_tol=1e-6):
            return i
    raise ResolutionError(
        f"the model holds no resolution with pillar size {size:g} m; it holds "
        f"{_names(table)} (* = synthesized)"
    )


def set_resolution(detector: nn.Module, resolution: float | Resolution) -> Resolution:
    """Run ``detector`` at ``resolution`` from now on; returns the slot's Resolution."""
    index = resolution_index(detector, resolution)
    chosen = resolutions_of(detector)[index]
    norms = [m for _, m in resolution_norms(detector)]  # one walk a call: this runs per frame
    if norms:
        have = shared_slot_count(norms)
        if index >= have:
            raise ResolutionError(
                f"resolution {chosen.name} is slot {index}, but the BatchNorms hold {have} slots"
            )
        for m in norms:
            m.set_resolution(index)
    detector.set_grid(chosen.grid)
    return chosen


def slot_named(detector: nn.Module, pillar_size: float) -> Resolution | None:
    """The slot named like ``pillar_size`` (to the mm, as slots are named, so 0.333 finds
    the 0.3333 m slot), or None."""
    return next((r for r in resolutions_of(detector) if r.name == f"{pillar_size:.3f}"), None)


def run_at(detector: nn.Module, pillar_size: float) -> None:
    """Run at ``pillar_size``: through its slot when the model holds that resolution, else on
    the grid alone, keeping the current BatchNorm slot (a size the model never saw: the
    paper's pillar-size mismatch experiment)."""
    slot = slot_named(detector, pillar_size)
    if slot is not None:
        set_resolution(detector, slot)  # the slot's own size: 0.333 would match no slot exactly
    else:
        detector.set_grid(detector.config.grid_for(pillar_size))
