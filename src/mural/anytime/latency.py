"""The latency model of one detector on one device: what calibration measured and fitted.

Per resolution (MURAL, "Dynamic Resolution Scheduling"): the PFE time as a quadratic in the
number of input points; each sparse conv's time as a quadratic in its input active count
(both fitted with Huber's loss, :func:`fit_quadratic`);
dense and post-processing as their 99th percentiles (the dense one also per cropped BEV width);
the end-to-end p99 (the static scheduler's WCET) and minimum. Voxel models add a lookup table
of measured stage times, rows = calibration samples, columns = resolutions (the same samples
at every resolution).

On disk: JSON with a schema version, times in milliseconds (keys end in ``_ms``). In the
library: seconds. :func:`load_latency` refuses a file for another model, another resolution
list or another schema, and a stale one (weights changed since calibration, or a slot trained
that was synthesized, or the other way round) unless forced.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize
import torch
from torch import nn

from mural.anytime.emulate import LayerCounts
from mural.atomic import atomic_write_json
from mural.types import STAGES, GridSpec, Resolution, StageTimes

SCHEMA_VERSION = 1
#: A quadratic has three coefficients: fewer samples cannot fit one.
MIN_FIT_SAMPLES = 3
#: Huber's threshold in robust standard deviations of the residuals (95% efficiency on
#: Gaussian noise, the usual choice).
HUBER_K = 1.345


class LatencyFileError(ValueError):
    """A latency file that cannot be used for the model or resolutions asked for."""


class StaleLatencyError(LatencyFileError):
    """A latency file measured on other weights of the same model (pass force=True to use)."""


class FitError(ValueError):
    """Too few or unusable samples for a fit."""


# --------------------------------------------------------------------------- fits


@dataclass(frozen=True)
class Quadratic:
    """``seconds = c2 x^2 + c1 x + c0`` fitted on ``num_samples`` points with x in [x_min, x_max]."""

    coeffs: tuple[float, float, float]
    residual_rms: float
    residual_max: float  # largest |measured - fitted|
    num_samples: int
    x_min: float
    x_max: float
    loss: str = "huber"  # of the fit: "huber" (fit_quadratic), "linear" (least squares)

    def __call__(self, x: float) -> float:
        c2, c1, c0 = self.coeffs
        return max(0.0, (c2 * x + c1) * x + c0)

    def min_over(self, lo: float, hi: float) -> float:
        """The smallest value on ``[lo, hi]``: at an end, or at the vertex of a convex fit."""
        c2, c1, _ = self.coeffs
        xs = [lo, max(lo, hi)]
        if c2 > 0 and lo < -c1 / (2 * c2) < hi:
            xs.append(-c1 / (2 * c2))
        return min(self(x) for x in xs)

    def to_json(self) -> dict[str, Any]:
        return {
            "coeffs_ms": [1e3 * c for c in self.coeffs],
            "residual_rms_ms": 1e3 * self.residual_rms,
            "residual_max_ms": 1e3 * self.residual_max,
            "num_samples": self.num_samples,
            "x_min": self.x_min,
            "x_max": self.x_max,
            "loss": self.loss,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Quadratic:
        c = [float(v) * 1e-3 for v in d["coeffs_ms"]]
        if len(c) != 3:
            raise ValueError(f"coeffs_ms needs 3 numbers, got {len(c)}")
        return Quadratic(
            (c[0], c[1], c[2]),
            float(d["residual_rms_ms"]) * 1e-3,
            float(d["residual_max_ms"]) * 1e-3,
            int(d["num_samples"]),
            float(d["x_min"]),
            float(d["x_max"]),
            str(d.get("loss", "linear")),  # files from before the robust fit: least squares
        )


def fit_quadratic(
    x: Sequence[float], seconds: Sequence[float], what: str, *, robust: bool = True
) -> Quadratic:
    """Quadratic of ``seconds`` against ``x``: Huber-robust (``robust=True``) or least squares.

    Least squares fits the mean, and on a shared host the mean is pulled up by the few samples
    that another program interrupted: the fit then stands above the typical time of nearly
    every frame (``benchmarks/latency.py`` compares the two on the same samples). Huber's loss
    counts residuals beyond ``HUBER_K`` robust standard deviations linearly, so those samples
    no longer set the curve; what a slow frame costs is the runtime margin's business, not
    the fit's.

    With fewer than three distinct x values (a layer whose count never varied) the degree drops
    to what the data can determine, so the fit is a constant or a line rather than singular.
    """
    xa = np.asarray(x, dtype=np.float64)
    ya = np.asarray(seconds, dtype=np.float64)
    if xa.shape != ya.shape or xa.ndim != 1:
        raise FitError(f"{what}: x and times differ in shape: {xa.shape} vs {ya.shape}")
    if len(xa) < MIN_FIT_SAMPLES:
        raise FitError(
            f"{what}: a quadratic fit needs at least {MIN_FIT_SAMPLES} samples, got {len(xa)}; "
            f"calibrate with num_samples >= {MIN_FIT_SAMPLES}"
        )
    if not (np.isfinite(xa).all() and np.isfinite(ya).all()):
        raise FitError(f"{what}: samples contain NaN or inf")
    deg = min(2, len(np.unique(xa)) - 1)
    c = np.polyfit(xa, ya, deg) if deg > 0 else np.array([ya.mean()])
    if robust:
        c = _huber_refit(xa, ya, c)
    coeffs = np.concatenate([np.zeros(2 - deg), c])
    res = ya - np.polyval(coeffs, xa)
    return Quadratic(
        (float(coeffs[0]), float(coeffs[1]), float(coeffs[2])),
        float(np.sqrt(np.mean(res**2))),
        float(np.abs(res).max()),
        int(len(xa)),
        float(xa.min()),
        float(xa.max()),
        "huber" if robust else "linear",
    )


def _huber_refit(x: np.ndarray, y: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Polynomial coefficients (highest first, as ``np.polyfit``) minimising Huber's loss,
    started from the least-squares ``start``; the residuals' scale is their MAD."""
    r = y - np.polyval(start, x)
    scale = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    if scale <= 0.0:  # at least half the samples on the curve: nothing to down-weight
        return start
    s = float(np.abs(x).max()) or 1.0  # fit in x / s: coefficients of similar size
    powers = np.arange(len(start) - 1, -1, -1)
    u = x / s
    design = u[:, None] ** powers[None, :]
    fit = scipy.optimize.least_squares(lambda p: design @ p - y, start * s**powers,
                                       loss="huber", f_scale=HUBER_K * scale)
    return fit.x / s**powers


# --------------------------------------------------------------------------- per resolution


@dataclass(frozen=True)
class LayerFit:
    name: str
    fit: Quadratic


@dataclass
class ResolutionLatency:
    """Everything measured and fitted at one resolution."""

    resolution: Resolution
    pfe: Quadratic  # x = input points
    layers: tuple[LayerFit, ...]  # x = the layer's input active count; in execution order
    stage_p99: StageTimes
    e2e_p99: float  # the WCET the static scheduler uses
    e2e_min: float
    num_samples: int
    dense_p99_by_width: dict[int, float] = field(default_factory=dict)  # BEV columns -> s
    # The sparse stage beyond its convs (tensor setup, BN, ReLU, to_dense: ~15% here), in the
    # first layer's input count; None without a sparse CNN.
    sparse_other: Quadratic | None = None
    # Dense and post p99 on the dense-CNN optimisation's path (full width, attribute convs
    # at heatmap peaks, which moves them from dense into post); None when not calibrated.
    dco_dense_p99: float | None = None
    dco_post_p99: float | None = None
    # p99 over the calibration samples of measured end-to-end / MURAL's prediction for that
    # sample: how much headroom this machine needed (RuntimeOptions.time_margin); None: unknown
    e2e_overrun_ratio_p99: float | None = None

    @property
    def dense_p99(self) -> float:
        return self.stage_p99.dense

    @property
    def post_p99(self) -> float:
        return self.stage_p99.post

    def dense_time(self, width: int, full_width: int, dco: bool = False) -> float:
        """Predicted dense seconds on ``width`` BEV columns: the calibrated per-width p99s,
        linearly interpolated, the full map's p99 at ``full_width``. With ``dco`` (and a DCO
        calibration), scaled by the DCO path's share of the full dense time: the attribute
        convs it skips scale with the width like the rest."""
        table = {w: t for w, t in self.dense_p99_by_width.items() if 0 < w < full_width}
        table[full_width] = self.dense_p99
        ws = np.array(sorted(table), dtype=np.float64)
        ts = np.array([table[int(w)] for w in ws])
        t = float(np.interp(min(width, full_width), ws, ts))
        if dco and self.dco_dense_p99 is not None and self.dense_p99 > 0:
            t *= self.dco_dense_p99 / self.dense_p99
        return t

    def post_time(self, dco: bool = False) -> float:
        """Predicted post seconds (the DCO path's, with attribute convs, when asked and known)."""
        return self.dco_post_p99 if dco and self.dco_post_p99 is not None else self.post_p99

    def patches_pay(self, width: int, full_width: int) -> bool:
        """Whether the attribute convs at heatmap peaks (DCO) are predicted to make dense +
        post faster on ``width`` columns than the full attribute maps. On a small or
        narrow map the patch gathering can cost more than the convs it saves (PillarNet at
        0.4 and 0.615 m in the calibration of 2026-12-15, before a task's branches ran as
        one), so the runtime takes the patch path only where this calibration says it pays;
        without a DCO calibration it cannot tell and keeps the patch path."""
        if self.dco_dense_p99 is None or self.dco_post_p99 is None:
            return True
        patches = self.dense_time(width, full_width, dco=True) + self.post_time(dco=True)
        return patches < self.dense_time(width, full_width) + self.post_time()

    def back_time(self, width: int, full_width: int, patches: bool) -> tuple[float, float]:
        """Predicted (dense, post) seconds on ``width`` columns, on the patch path or not."""
        return self.dense_time(width, full_width, dco=patches), self.post_time(dco=patches)

    def planned_back_time(self, width: int, full_width: int, dco: bool) -> tuple[float, float]:
        """:meth:`back_time` on the path the runtime plans: with ``dco``, patches where they
        pay (:meth:`patches_pay`), else the full attribute maps."""
        return self.back_time(width, full_width, dco and self.patches_pay(width, full_width))

    def sparse_time(self, counts: Sequence[LayerCounts]) -> float:
        """Sum of the per-layer quadratics at ``counts`` (one per layer, matched by name)."""
        by_name = {c.name: c for c in counts}
        missing = [lf.name for lf in self.layers if lf.name not in by_name]
        if missing:
            raise ValueError(
                f"resolution {self.resolution.name}: no counts for sparse layers {missing}"
            )
        return self.sparse_time_from_inputs([by_name[lf.name].num_in for lf in self.layers])

    def sparse_time_at_least(self, low: Sequence[LayerCounts], cells: dict[str, int]) -> float:
        """A lower bound of :meth:`sparse_time` for any counts of at least ``low``'s inputs
        and at most ``cells`` (by layer name): each fit's minimum between the two."""
        by_name = {c.name: c.num_in for c in low}
        if not self.layers:
            return self.stage_p99.sparse
        ranges = [(by_name.get(lf.name, 0), cells[lf.name]) for lf in self.layers]
        t = sum(lf.fit.min_over(*r) for lf, r in zip(self.layers, ranges, strict=True))
        return t + (self.sparse_other.min_over(*ranges[0]) if self.sparse_other is not None else 0.0)

    def largest_inputs(self) -> list[float]:
        """Each sparse layer's largest input count among the calibration samples."""
        return [lf.fit.x_max for lf in self.layers]

    def sparse_time_from_inputs(self, inputs: Sequence[float]) -> float:
        """Sparse-stage seconds from each layer's input count, in :attr:`layers` order."""
        if len(inputs) != len(self.layers):
            raise ValueError(f"{len(inputs)} counts for {len(self.layers)} sparse layers")
        if not self.layers:
            return self.stage_p99.sparse
        t = sum(lf.fit(x) for lf, x in zip(self.layers, inputs, strict=True))
        return t + (self.sparse_other(inputs[0]) if self.sparse_other is not None else 0.0)

    def to_json(self) -> dict[str, Any]:
        return {
            "resolution": resolution_to_json(self.resolution),
            "num_samples": self.num_samples,
            "pfe": self.pfe.to_json(),
            "sparse_layers": [{"name": lf.name, **lf.fit.to_json()} for lf in self.layers],
            "sparse_other": self.sparse_other.to_json() if self.sparse_other else None,
            **{f"{s}_p99_ms": 1e3 * getattr(self.stage_p99, s) for s in STAGES},
            "dense_p99_by_width_ms": {str(w): 1e3 * t for w, t in self.dense_p99_by_width.items()},
            "e2e_p99_ms": 1e3 * self.e2e_p99,
            "e2e_min_ms": 1e3 * self.e2e_min,
            "dco_dense_p99_ms": _ms_or_none(self.dco_dense_p99),
            "dco_post_p99_ms": _ms_or_none(self.dco_post_p99),
            "e2e_overrun_ratio_p99": self.e2e_overrun_ratio_p99,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> ResolutionLatency:
        return ResolutionLatency(
            resolution=resolution_from_json(d["resolution"]),
            pfe=Quadratic.from_json(d["pfe"]),
            layers=tuple(
                LayerFit(str(x["name"]), Quadratic.from_json(x)) for x in d["sparse_layers"]
            ),
            stage_p99=StageTimes(**{s: float(d[f"{s}_p99_ms"]) * 1e-3 for s in STAGES}),
            e2e_p99=float(d["e2e_p99_ms"]) * 1e-3,
            e2e_min=float(d["e2e_min_ms"]) * 1e-3,
            num_samples=int(d["num_samples"]),
            dense_p99_by_width={
                int(w): float(t) * 1e-3 for w, t in d.get("dense_p99_by_width_ms", {}).items()
            },
            sparse_other=Quadratic.from_json(d["sparse_other"]) if d.get("sparse_other") else None,
            dco_dense_p99=_s_or_none(d.get("dco_dense_p99_ms")),
            dco_post_p99=_s_or_none(d.get("dco_post_p99_ms")),
            e2e_overrun_ratio_p99=(None if d.get("e2e_overrun_ratio_p99") is None
                                    else float(d["e2e_overrun_ratio_p99"])),
        )


def _ms_or_none(seconds: float | None) -> float | None:
    return None if seconds is None else 1e3 * seconds


def _s_or_none(ms: object) -> float | None:
    return None if ms is None else float(ms) * 1e-3  # type: ignore[arg-type]


def resolution_to_json(r: Resolution) -> dict[str, Any]:
    return {
        "pillar_size": r.pillar_size,
        "grid": {
            "point_range": list(r.grid.point_range),
            "cell_size": list(r.grid.cell_size),
            "shape": list(r.grid.shape),
        },
        "synthesized": r.synthesized,
    }


def resolution_from_json(d: dict[str, Any]) -> Resolution:
    g = d["grid"]
    grid = GridSpec(tuple(g["point_range"]), tuple(g["cell_size"]))  # type: ignore[arg-type]
    return Resolution(grid, bool(d["synthesized"]))


@functools.lru_cache(maxsize=1024)
def resolution_key(r: Resolution) -> tuple[Any, ...]:
    """What identifies a resolution's latency across files: its grid. Not its BN slot kind:
    a trained and a synthesized slot at one grid run the same layers on the same cells, and
    differ in weights only (which :func:`load_latency` checks apart). Memoised (resolutions
    are frozen): the scheduler looks entries up per candidate, every frame."""
    g = r.grid
    return (
        g.shape,
        tuple(round(v, 6) for v in g.point_range),
        tuple(round(v, 9) for v in g.cell_size),
    )


def _describe(rs: Sequence[Resolution]) -> str:
    return ", ".join(
        f"{r.name} m ({r.grid.shape[0]}x{r.grid.shape[1]}{', synthesized' if r.synthesized else ''})"
        for r in rs
    )


# --------------------------------------------------------------------------- lookup table


@dataclass
class LookupTable:
    """Measured stage times: ``rows[i][j]`` is sample i at resolution ``columns[j]``."""

    columns: tuple[str, ...]  # resolution names, in the latency model's order
    rows: list[list[StageTimes]]

    def __post_init__(self) -> None:
        for i, row in enumerate(self.rows):
            if len(row) != len(self.columns):
                raise ValueError(
                    f"lookup table row {i} has {len(row)} entries for {len(self.columns)} columns"
                )

    def column(self, name: str) -> int:
        try:
            return self.columns.index(name)
        except ValueError:
            raise KeyError(f"lookup table has no resolution {name}; it has {self.columns}") from None

    def totals(self, col: int) -> np.ndarray:
        return np.array([row[col].total for row in self.rows])

    def to_json(self) -> dict[str, Any]:
        return {
            "columns": list(self.columns),
            **{
                f"{s}_ms": [[1e3 * getattr(t, s) for t in row] for row in self.rows]
                for s in STAGES
            },
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> LookupTable:
        cols = tuple(str(c) for c in d["columns"])
        tables = [d[f"{s}_ms"] for s in STAGES]
        rows = [
            [
                StageTimes(*(float(tables[k][i][j]) * 1e-3 for k in range(len(STAGES))))
                for j in range(len(cols))
            ]
            for i in range(len(tables[0]))
        ]
        return LookupTable(cols, rows)


# --------------------------------------------------------------------------- the model


@dataclass
class LatencyModel:
    model_name: str
    arch: str
    model_hash: str
    device: str
    torch_threads: int
    entries: list[ResolutionLatency]
    lookup: LookupTable | None = None
    created: str = ""
    schema_version: int = SCHEMA_VERSION
    mural_version: str = ""  # of the code that measured it ("" in files from before 0.1.0)
    passes: int = 1  # calibration passes whose minimum gave the dense and post times
    # how the passes were merged (calibrate.PASS_MERGE); "" for one pass, and in files of
    # several from before it was recorded, whose PFE and sparse times were the first pass's
    pass_merge: str = ""

    @property
    def resolutions(self) -> list[Resolution]:
        return [e.resolution for e in self.entries]

    def entry(self, resolution: Resolution) -> ResolutionLatency:
        key = resolution_key(resolution)
        for e in self.entries:
            if resolution_key(e.resolution) == key:
                return e
        raise KeyError(
            f"no latency entry for resolution {resolution.name} m; the file has "
            f"{_describe(self.resolutions)}"
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "schema_version": self.schema_version,
            "model": {"name": self.model_name, "arch": self.arch, "hash": self.model_hash},
            "device": self.device,
            "torch_threads": self.torch_threads,
            "created": self.created,
            "mural_version": self.mural_version,
            "passes": self.passes,
            "pass_merge": self.pass_merge,
            "resolutions": [e.to_json() for e in self.entries],
            "lookup_table": self.lookup.to_json() if self.lookup is not None else None,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> LatencyModel:
        lut = d.get("lookup_table")
        return LatencyModel(
            model_name=str(d["model"]["name"]),
            arch=str(d["model"]["arch"]),
            model_hash=str(d["model"]["hash"]),
            device=str(d["device"]),
            torch_threads=int(d["torch_threads"]),
            entries=[ResolutionLatency.from_json(e) for e in d["resolutions"]],
            lookup=LookupTable.from_json(lut) if lut is not None else None,
            created=str(d.get("created", "")),
            schema_version=int(d["schema_version"]),
            mural_version=str(d.get("mural_version", "")),
            passes=int(d.get("passes", 1)),  # files from before passes were single-pass
            pass_merge=str(d.get("pass_merge", "")),
        )


# --------------------------------------------------------------------------- identity


def model_hash(model: nn.Module) -> str:
    """sha256 over the state dict's tensors (key, dtype, shape, bytes), in key order."""
    h = hashlib.sha256()
    state = model.state_dict()
    for key in sorted(state):
        t = state[key].detach().cpu().contiguous()
        h.update(f"{key}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def device_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(device)}"
    return f"cpu: {platform.processor() or platform.machine()} ({os.cpu_count()} cores)"


def model_resolutions(model: nn.Module) -> list[Resolution]:
    """The model's resolutions: its ``resolutions`` attribute where it has one (models with
    synthesized BN slots), else the config's trained pillar sizes."""
    listed = getattr(model, "resolutions", None)
    if listed is not None and all(isinstance(r, Resolution) for r in listed):
        return list(listed)
    config = model.config  # type: ignore[attr-defined]
    return [Resolution(config.grid_for(s)) for s in config.pillar_sizes]


def now_iso() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


# --------------------------------------------------------------------------- files


def save_latency(path: str | Path, latency: LatencyModel) -> Path:
    return atomic_write_json(path, latency.to_json())


def load_latency(
    path: str | Path,
    model: nn.Module | None = None,
    resolutions: Sequence[Resolution] | None = None,
    *,
    force: bool = False,
) -> LatencyModel:
    """Read a latency file and check it fits ``model`` (name, arch, weights) and
    ``resolutions`` (default: :func:`model_resolutions` of the model), in that order.

    A file for another model or resolution list raises :class:`LatencyFileError`; one for the
    same model with other weights raises :class:`StaleLatencyError` unless ``force``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise LatencyFileError(f"{path}: no such latency file; run `mural calibrate`") from None
    except (OSError, json.JSONDecodeError) as err:
        raise LatencyFileError(f"{path}: not a readable JSON latency file ({err})") from err
    version = data.get("schema_version") if isinstance(data, dict) else None
    if version != SCHEMA_VERSION:
        raise LatencyFileError(
            f"{path}: schema_version {version!r}, this mural reads {SCHEMA_VERSION}; "
            "recalibrate with `mural calibrate`"
        )
    try:
        latency = LatencyModel.from_json(data)
    except (KeyError, TypeError, ValueError) as err:
        raise LatencyFileError(f"{path}: malformed latency file: {type(err).__name__}: {err}") from err
    if model is not None:
        _check_model(path, latency, model, force)
        if resolutions is None:
            resolutions = model_resolutions(model)
    if resolutions is not None:
        _check_resolutions(path, latency, resolutions, force)
    return latency


def _check_model(path: Path, latency: LatencyModel, model: nn.Module, force: bool) -> None:
    config = model.config  # type: ignore[attr-defined]
    if (latency.model_name, latency.arch) != (config.name, config.arch):
        raise LatencyFileError(
            f"{path}: measured for model {latency.model_name!r} ({latency.arch}), not for "
            f"{config.name!r} ({config.arch})"
        )
    digest = model_hash(model)
    if latency.model_hash != digest and not force:
        raise StaleLatencyError(
            f"{path}: stale: measured on other weights of {config.name!r} (hash "
            f"{latency.model_hash[:12]}, model {digest[:12]}); recalibrate, or pass force=True "
            "to use it anyway"
        )


def _check_resolutions(
    path: Path, latency: LatencyModel, resolutions: Sequence[Resolution], force: bool
) -> None:
    have = {resolution_key(r): r for r in latency.resolutions}
    want = {resolution_key(r): r for r in resolutions}
    if sorted(have) != sorted(want):
        raise LatencyFileError(
            f"{path}: measured for resolutions [{_describe(latency.resolutions)}], the model "
            f"runs [{_describe(resolutions)}]; recalibrate"
        )
    # Same grids, other slot kinds (e.g. a slot since trained): other weights, same cost.
    kinds = [k for k in want if want[k].synthesized != have[k].synthesized]
    if kinds and not force:
        differ = ", ".join(
            f"{want[k].name} m {_slot_kind(have[k])} in the file, {_slot_kind(want[k])} in the model"
            for k in kinds
        )
        raise StaleLatencyError(
            f"{path}: BatchNorm slots differ ({differ}); recalibrate, or pass force=True to "
            "use it anyway (a grid's cost does not depend on its slot kind)"
        )


def _slot_kind(r: Resolution) -> str:
    return "synthesized" if r.synthesized else "trained"


def percentile(values: Sequence[float], q: float) -> float:
    a = np.asarray(values, dtype=np.float64)
    if not len(a):
        return math.nan
    return float(np.percentile(a, q))
