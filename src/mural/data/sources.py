"""Open any supported data source by path, and summarise what it holds.

Recognised, in this order:

- a nuScenes-layout folder: it has a ``v1.0-*`` subfolder of tables (the version is picked
  automatically when there is exactly one; else pass ``version``). A ``v1.0-*`` folder itself
  is taken to mean its parent;
- a folder of ``*.bin`` / ``*.pcd.bin`` files (frames without annotations);
- a single ``.bin`` or ``.pcd.bin`` file.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from mural.data.kitti import BinFileSource, BinFolderSource
from mural.data.nuscenes import NuScenesSource, find_versions
from mural.types import Frame


class SourceError(ValueError):
    """A path that is no known data source."""


@runtime_checkable
class FrameSource(Protocol):
    """A sized, indexable, iterable collection of Frames."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...

    def __getitem__(self, i: int) -> Frame: ...


def source_kind(path: Path) -> str:
    """``"nuscenes"``, ``"bin_folder"`` or ``"bin_file"``; :class:`SourceError` otherwise."""
    if path.is_file():
        if path.suffix == ".bin":
            return "bin_file"
        raise SourceError(f"{path}: not a point file (expected .bin or .pcd.bin)")
    if not path.is_dir():
        raise SourceError(f"{path}: no such file or folder")
    if find_versions(path):
        return "nuscenes"
    if any(p.is_file() and p.suffix == ".bin" for p in path.iterdir()):
        return "bin_folder"
    raise SourceError(
        f"{path}: not a known data source: no v1.0-* table folder (nuScenes layout) and no "
        ".bin files in it"
    )


def open_source(
    path: str | Path,
    split: str | None = None,
    sweeps: int = 10,
    *,
    version: str | None = None,
    columns: int | None = None,
) -> FrameSource:
    """Open ``path`` as a FrameSource.

    ``split`` (nuScenes only): a split name or None for every scene. ``sweeps``: sweeps merged
    per nuScenes keyframe, the keyframe included. ``columns`` (plain ``.bin`` files only): 4 or
    5 floats a point, or None to infer it from the file sizes (:mod:`mural.data.kitti`).
    """
    if columns not in (None, 4, 5):
        raise SourceError(f"columns must be 4 or 5 (or left out to infer), got {columns}")
    path = Path(path)
    if path.is_dir() and path.name.startswith("v1.0-") and (path / "scene.json").exists():
        path, version = path.parent, version or path.name
    kind = source_kind(path)
    if kind == "nuscenes":
        if columns is not None:
            raise SourceError(f"{path}: columns={columns} given, but a nuScenes folder's point "
                              "files always have 5 columns; leave it out")
        return NuScenesSource(path, version, split or "all", sweeps)
    if split is not None:
        raise SourceError(f"{path}: split {split!r} given, but .bin files have no splits")
    if kind == "bin_folder":
        return BinFolderSource(path, columns)
    return BinFileSource(path, columns)


@dataclass
class DataSummary:
    """Counts over a source's frames."""

    frames: int
    scenes: int
    annotated_frames: int
    points_mean: float
    points_min: int
    points_max: int
    boxes_per_class: dict[str, int] = field(default_factory=dict)

    @property
    def boxes(self) -> int:
        return sum(self.boxes_per_class.values())

    def format_table(self) -> str:
        rows = [
            ("frames", str(self.frames)),
            ("scenes", str(self.scenes)),
            ("annotated frames", str(self.annotated_frames)),
            ("points per frame (mean)", f"{self.points_mean:.1f}"),
            ("points per frame (min)", str(self.points_min)),
            ("points per frame (max)", str(self.points_max)),
            ("boxes", str(self.boxes)),
        ]
        rows += [(f"  {name}", str(n)) for name, n in sorted(self.boxes_per_class.items())]
        width = max(len(k) for k, _ in rows)
        return "\n".join(f"{k:<{width}}  {v:>10}" for k, v in rows)


def summarize(frames: Iterable[Frame]) -> DataSummary:
    """Frame, scene, point and box counts of ``frames`` (a FrameSource or any iterable)."""
    counts: list[int] = []
    scenes: set[str] = set()
    per_class: dict[str, int] = {}
    annotated = 0
    for frame in frames:
        counts.append(frame.cloud.num_points)
        scenes.add(frame.scene)
        annotated += frame.has_annotations
        for name in frame.boxes.names:
            per_class[name] = per_class.get(name, 0) + 1
    arr = np.asarray(counts, np.int64)
    return DataSummary(
        frames=len(counts),
        scenes=len(scenes),
        annotated_frames=annotated,
        points_mean=float(arr.mean()) if len(arr) else 0.0,
        points_min=int(arr.min()) if len(arr) else 0,
        points_max=int(arr.max()) if len(arr) else 0,
        boxes_per_class=per_class,
    )
