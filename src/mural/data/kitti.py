"""KITTI-style ``.bin`` point files: raw little-endian float32 rows, no header.

Two layouts are read and written:

- ``N x 4``: x, y, z, intensity (KITTI).
- ``N x 5``: in a nuScenes ``*.pcd.bin`` the fifth column is the ring index; in a plain ``*.bin``
  it is taken to be ``time_lag`` (the layout of :class:`mural.types.PointCloud`, which is what
  :func:`write_bin` writes for a PointCloud).

Column inference (``columns=None``): a ``*.pcd.bin`` file has 5 columns (the nuScenes layout).
Otherwise the byte size decides: divisible by 16 bytes only means 4 columns, by 20 only means
5; divisible by both (80 bytes) is ambiguous and defaults to 4, as KITTI does, with an
:class:`AmbiguousColumnsWarning` that says to pass ``columns=5`` (``--columns 5``) for such
files. A folder is inferred once for all its plain ``.bin`` files (the column count that fits
every file, 4 when both fit, again with the warning), so one file's size cannot flip its layout.
A size that is not a whole number of 4-byte floats is reported as a truncated file.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mural.atomic import atomic_write_bytes
from mural.types import Frame, PointCloud

FLOAT_BYTES = 4
NUSCENES_SUFFIX = ".pcd.bin"
#: A trailing 16-digit number in a file name is a microsecond timestamp (nuScenes naming).
_US_TIMESTAMP = re.compile(r"(\d{16})$")


class BinFileError(ValueError):
    """A ``.bin`` point file that cannot be read as float32 rows of 4 or 5 columns."""


class AmbiguousColumnsWarning(UserWarning):
    """A plain ``.bin`` whose size fits 4 and 5 columns alike, read as 4."""


def _warn_ambiguous(subject: str) -> None:
    warnings.warn(
        f"{subject} fits both 4 and 5 float32 columns, so it is read as 4 (x, y, z, intensity, "
        "as KITTI); if its rows have a fifth value, pass columns=5 (--columns 5)",
        AmbiguousColumnsWarning, stacklevel=3,
    )


def is_nuscenes_bin(path: str | Path) -> bool:
    return str(path).endswith(NUSCENES_SUFFIX)


def _check_columns(columns: int, path: Path) -> None:
    if columns not in (4, 5):
        raise BinFileError(f"{path}: columns must be 4 or 5, got {columns}")


def fitting_columns(path: Path, size: int) -> tuple[int, ...]:
    """The column counts (4, 5) whose float32 rows tile ``size`` bytes exactly."""
    if size % FLOAT_BYTES:
        raise BinFileError(
            f"{path}: {size} bytes is not a whole number of float32 values (4 bytes each); "
            "the file is truncated or not a float32 point file"
        )
    return tuple(c for c in (4, 5) if size % (FLOAT_BYTES * c) == 0)


def infer_columns(path: str | Path, size: int | None = None) -> int:
    """Column count of one file by the rule in the module docstring."""
    path = Path(path)
    size = path.stat().st_size if size is None else size
    fits = fitting_columns(path, size)
    if is_nuscenes_bin(path):
        if 5 not in fits:
            raise BinFileError(
                f"{path}: {size} bytes is not a whole number of 5-column float32 rows "
                f"(20 bytes each) as a nuScenes .pcd.bin must be; the file is truncated"
            )
        return 5
    if not fits:
        raise BinFileError(
            f"{path}: {size} bytes fits neither 4 nor 5 float32 columns (16 or 20 bytes a "
            "row); the file is truncated or has another layout"
        )
    if len(fits) == 2 and size:  # an empty file has no rows to misread
        _warn_ambiguous(f"{path}: its size ({size} bytes)")
    return 4 if 4 in fits else 5


def read_bin(path: str | Path, columns: int | None = None) -> np.ndarray:
    """Read an N x ``columns`` float32 array; ``columns=None`` infers 4 or 5 (module docstring)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such point file")
    size = path.stat().st_size
    if columns is None:
        columns = infer_columns(path, size)
    _check_columns(columns, path)
    if columns not in fitting_columns(path, size):
        raise BinFileError(
            f"{path}: {size} bytes is not a whole number of {columns}-column float32 rows "
            f"({FLOAT_BYTES * columns} bytes each): truncated, or the wrong column count"
        )
    return np.fromfile(path, dtype="<f4").reshape(-1, columns)


def write_bin(path: str | Path, points: np.ndarray) -> Path:
    """Write N x 4 or N x 5 points as float32, atomically (temp file, then rename)."""
    path = Path(path)
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] not in (4, 5):
        raise BinFileError(f"{path}: points must have shape (N, 4) or (N, 5), got {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number):
        raise BinFileError(f"{path}: points must be numeric, got dtype {arr.dtype}")
    return atomic_write_bytes(path, np.ascontiguousarray(arr, dtype="<f4").tobytes())


def _stem(path: Path) -> str:
    name = path.name
    return name[: -len(NUSCENES_SUFFIX)] if is_nuscenes_bin(path) else path.stem


def _timestamp(path: Path, fallback: float) -> float:
    match = _US_TIMESTAMP.search(_stem(path))
    return int(match.group(1)) * 1e-6 if match else fallback


def load_bin_frame(
    path: str | Path,
    columns: int | None = None,
    *,
    scene: str | None = None,
    index: int = 0,
    timestamp: float | None = None,
) -> Frame:
    """One file as an unannotated Frame with an identity pose.

    A nuScenes ``.pcd.bin`` is a single sweep: its ring column is replaced by ``time_lag = 0``.
    The timestamp is the file name's trailing 16-digit microsecond number when it has one, else
    ``timestamp`` (default 0).
    """
    path = Path(path)
    arr = read_bin(path, columns)
    if arr.shape[1] == 5 and is_nuscenes_bin(path):
        arr = arr.copy()
        arr[:, 4] = 0.0
    cloud = PointCloud.from_array(arr, source=str(path))
    return Frame(
        token=_stem(path),
        scene=scene if scene is not None else _stem(path),
        timestamp=_timestamp(path, 0.0 if timestamp is None else timestamp),
        cloud=cloud,
        ego_pose=np.eye(4),
        index_in_scene=index,
    )


def load_pcd_bin(path: str | Path) -> Frame:
    """A nuScenes LIDAR_TOP ``.pcd.bin`` (x, y, z, intensity, ring) as a single-sweep Frame."""
    return load_bin_frame(path, 5)


def folder_columns(files: Sequence[Path]) -> dict[Path, int]:
    """Columns of each file, inferring plain ``.bin`` files once for the whole folder."""
    sizes = {f: f.stat().st_size for f in files if not is_nuscenes_bin(f)}
    plain = list(sizes)
    common = {4, 5}
    for f, size in sizes.items():
        fits = set(fitting_columns(f, size))
        if not fits:
            raise BinFileError(
                f"{f}: {size} bytes fits neither 4 nor 5 float32 columns; "
                "the file is truncated or has another layout"
            )
        common &= fits
    if plain and not common:
        raise BinFileError(
            f"{plain[0].parent}: the .bin files do not share one column count (some fit only 4 "
            "columns, others only 5); pass columns explicitly"
        )
    if len(common) == 2 and any(sizes.values()):
        _warn_ambiguous(f"{plain[0].parent}: the size of every .bin file")
    plain_cols = 4 if 4 in common else 5
    return {f: 5 if is_nuscenes_bin(f) else plain_cols for f in files}


@dataclass
class BinFolderSource:
    """Every ``*.bin`` file of a folder (sorted by name) as one unannotated scene.

    Frames have identity poses; timestamps come from 16-digit microsecond file-name suffixes
    when present, else ``index * frame_period``.
    """

    folder: Path
    columns: int | None = None
    frame_period: float = 0.1

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        if not self.folder.is_dir():
            raise FileNotFoundError(f"{self.folder}: not a folder")
        self.files = sorted(p for p in self.folder.iterdir() if p.is_file() and p.suffix == ".bin")
        if not self.files:
            raise BinFileError(f"{self.folder}: no .bin files in this folder")
        if self.columns is None:
            self._columns = folder_columns(self.files)
        else:
            self._columns = {f: self.columns for f in self.files}

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> Frame:
        f = self.files[i]
        return load_bin_frame(
            f, self._columns[f], scene=self.folder.name, index=i, timestamp=i * self.frame_period
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]


@dataclass
class BinFileSource:
    """A single ``.bin`` / ``.pcd.bin`` file as a one-frame source."""

    path: Path
    columns: int | None = None

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such point file")

    def __len__(self) -> int:
        return 1

    def __getitem__(self, i: int) -> Frame:
        if i not in (0, -1):
            raise IndexError(f"{self.path}: a single-file source has one frame, asked for {i}")
        return load_bin_frame(self.path, self.columns)

    def __iter__(self) -> Iterator[Frame]:
        yield self[0]
