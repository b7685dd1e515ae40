"""Calibration: measure a detector at every resolution and fit its :class:`LatencyModel`.

For each of ``num_samples`` samples a calibration cloud is derived from a data frame with the
load varied (1 to 3 jittered copies of the cloud concatenated, the xy range cropped to a random
fraction of the model's), and that same cloud is run at every resolution, recording stage
times and each sparse conv's active counts and time. From those: the PFE quadratic in points,
a quadratic per sparse layer in its input count, the stage p99s, the end-to-end p99 and
minimum, the dense p99 per cropped BEV width (on the first few samples), the dense and post
p99 on the dense-CNN optimisation's path (attribute convs at heatmap peaks), and for voxel models
the lookup table (rows = samples, columns = resolutions).

Outputs, all in ``out_path``'s folder: the JSON; ``STEM.samples.jsonl`` with the raw samples,
appended one line per (sample, resolution) as they are measured, so a restart with
``resume=True`` skips what is done; and ``STEM_fits/`` with one PNG per fit.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from statistics import median
from typing import Any

import numpy as np
import torch
from torch import nn

import mural
from mural.anytime.dense_opt import dense_stage, post_stage
from mural.anytime.heap import keep_freed_memory
from mural.anytime.latency import (
    MIN_FIT_SAMPLES,
    FitError,
    LatencyFileError,
    LatencyModel,
    LayerFit,
    LookupTable,
    Quadratic,
    ResolutionLatency,
    device_description,
    fit_quadratic,
    load_latency,
    model_hash,
    model_resolutions,
    now_iso,
    percentile,
    save_latency,
)
from mural.anytime.timing import (
    LayerTiming,
    apply_resolution,
    model_device,
    run_timed,
    synchronizer,
)
from mural.atomic import atomic_write
from mural.types import STAGES, Frame, PointCloud, Resolution, StageTimes

#: Voxel models get a lookup table (their max-pool emulation is 3-D and too costly at run time).
VOXEL_ARCHS = ("centerpoint",)


class CalibrationError(ValueError):
    """Calibration inputs or a resume file that cannot be used."""


@dataclass(frozen=True)
class LoadVariation:
    """How calibration clouds vary the load (deterministic per seed and sample index)."""

    max_copies: int = 3  # concatenate 1..max_copies copies of the cloud
    jitter: float = 0.02  # metres, std of the xyz noise on the extra copies
    min_crop: float = 0.3  # keep |x|, |y| within a fraction in [min_crop, 1] of the range

    def to_json(self) -> dict[str, Any]:
        return {"max_copies": self.max_copies, "jitter": self.jitter, "min_crop": self.min_crop}


@dataclass(frozen=True)
class Sample:
    """One calibration cloud run at one resolution (a line of the JSONL)."""

    sample: int
    resolution: str
    num_points: int
    times: StageTimes
    layers: tuple[LayerTiming, ...]
    dense_by_width: dict[int, float] = field(default_factory=dict)  # BEV columns -> s
    dco: tuple[float, float] | None = None  # (dense, post) s on the dense-CNN optimisation's path
    repeat: int = 0  # the calibration pass that measured it

    def to_json(self) -> dict[str, Any]:
        return {
            "sample": self.sample,
            "resolution": self.resolution,
            "num_points": self.num_points,
            **self.times.as_ms(),
            "layers": [[t.name, t.num_in, t.num_out, 1e3 * t.seconds] for t in self.layers],
            "dense_by_width_ms": {str(w): 1e3 * s for w, s in self.dense_by_width.items()},
            "dco_ms": None if self.dco is None else [1e3 * t for t in self.dco],
            "repeat": self.repeat,
        }

    @staticmethod
    def from_json(d: dict[str, Any]) -> Sample:
        return Sample(
            int(d["sample"]),
            str(d["resolution"]),
            int(d["num_points"]),
            StageTimes(**{s: float(d[f"{s}_ms"]) * 1e-3 for s in STAGES}),
            tuple(LayerTiming(str(n), int(a), int(b), float(t) * 1e-3) for n, a, b, t in d["layers"]),
            {int(w): float(t) * 1e-3 for w, t in d.get("dense_by_width_ms", {}).items()},
            None if d.get("dco_ms") is None else (float(d["dco_ms"][0]) * 1e-3,
                                                  float(d["dco_ms"][1]) * 1e-3),
            int(d.get("repeat", 0)),
        )


# --------------------------------------------------------------------------- load variation


def _cloud_of(item: Frame | PointCloud) -> PointCloud:
    if isinstance(item, PointCloud):
        return item
    if isinstance(item, Frame):
        return item.cloud
    raise CalibrationError(f"frames must hold Frame or PointCloud items, got {type(item).__name__}")


def sample_cloud(
    frames: Sequence[Frame | PointCloud],
    index: int,
    num_samples: int,
    point_range: Sequence[float],
    seed: int = 0,
    variation: LoadVariation = LoadVariation(),
) -> PointCloud:
    """The calibration cloud of sample ``index``: same inputs, same cloud."""
    n = len(frames)
    frame = index * n // num_samples if n >= num_samples else index % n  # spread over the data
    base = _cloud_of(frames[frame]).points
    rng = np.random.default_rng([seed, index])
    copies = [base]
    for _ in range(int(rng.integers(1, variation.max_copies + 1)) - 1):
        c = base.copy()
        c[:, :3] += rng.normal(0.0, variation.jitter, (len(c), 3)).astype(np.float32)
        copies.append(c)
    pts = np.concatenate(copies)
    frac = rng.uniform(variation.min_crop, 1.0)
    cx, cy = (point_range[0] + point_range[3]) / 2, (point_range[1] + point_range[4]) / 2
    hx, hy = frac * (point_range[3] - point_range[0]) / 2, frac * (point_range[4] - point_range[1]) / 2
    keep = (np.abs(pts[:, 0] - cx) < hx) & (np.abs(pts[:, 1] - cy) < hy)
    return PointCloud(np.ascontiguousarray(pts[keep]))


# --------------------------------------------------------------------------- measuring


def _dense_widths(model: nn.Module, bev_width: int, count: int) -> list[int]:
    """BEV widths to time the dense stage at: whole slices (the dense CNN's input stride)."""
    step = max(1, int(getattr(getattr(model, "bev", None), "input_stride", 1)))
    slices = bev_width // step
    picks = np.linspace(slices, max(1, slices // 4), num=max(1, count))
    return sorted({int(round(k)) * step for k in picks if int(round(k)) >= 1}, reverse=True)


@torch.no_grad()
def _time_dense_widths(model: nn.Module, bev: torch.Tensor, widths: Sequence[int]) -> dict[int, float]:
    """Dense-stage seconds on ``bev`` cropped to each width, centred (as region dropping
    crops equally from the left and right)."""
    sync = synchronizer(bev.device)
    out: dict[int, float] = {}
    for w in widths:
        lo = (bev.shape[-1] - w) // 2
        crop = bev[..., lo : lo + w].contiguous()
        sync()
        t0 = time.perf_counter()
        model.run_dense(crop)
        sync()
        out[w] = time.perf_counter() - t0
    return out


@torch.no_grad()
def _time_dco(model: nn.Module, bev: torch.Tensor) -> tuple[float, float]:
    """Dense and post seconds on the dense-CNN optimisation's path at the full width (the
    runtime's DCO moves the attribute convs from the dense stage into post)."""
    sync = synchronizer(bev.device)
    sync()
    t0 = time.perf_counter()
    out = dense_stage(model, bev, crop=False, sparse_attributes=True)  # type: ignore[arg-type]
    sync()
    t1 = time.perf_counter()
    post_stage(model, out)  # type: ignore[arg-type]
    sync()
    return t1 - t0, time.perf_counter() - t1


def _measure(
    model: nn.Module, cloud: PointCloud, res: Resolution, index: int, dense_widths: int,
    dco: bool,
) -> Sample:
    run = run_timed(model, cloud, per_layer=True, keep_bev=dense_widths > 0 or dco)
    widths: dict[int, float] = {}
    if run.bev is not None and dense_widths > 0:
        picks = _dense_widths(model, run.bev.shape[-1], dense_widths)
        widths = _time_dense_widths(model, run.bev, picks)
    dco_times = _time_dco(model, run.bev) if dco and run.bev is not None else None
    return Sample(index, res.name, cloud.num_points, run.times, run.layers, widths, dco_times)


# --------------------------------------------------------------------------- resume file


def samples_path(out_path: Path) -> Path:
    return out_path.with_name(out_path.stem + ".samples.jsonl")


def fits_folder(out_path: Path) -> Path:
    return out_path.parent / f"{out_path.stem}_fits"


def _header(model: nn.Module, resolutions: Sequence[Resolution], seed: int,
            variation: LoadVariation) -> dict[str, Any]:
    return {
        "header": {
            "model_hash": model_hash(model),
            "resolutions": [r.name for r in resolutions],
            "seed": seed,
            "variation": variation.to_json(),
            "device": device_description(model_device(model)),
        }
    }


def _read_resume(path: Path, header: dict[str, Any]) -> list[Sample]:
    """Samples already measured in ``path``; a torn last line (a crash mid-write) is cut."""
    text = path.read_text()
    if not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
        path.write_text(text)
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        return []
    first, samples = _parse_samples(path, lines)
    if first != header:
        diff = [k for k in header["header"] if first.get("header", {}).get(k) != header["header"][k]]
        raise CalibrationError(
            f"{path}: samples were measured with another {', '.join(diff) or 'header'}; "
            "calibrate with resume=False (--no-resume) to start over"
        )
    return samples


def _parse_samples(path: Path, lines: Sequence[str]) -> tuple[dict[str, Any], list[Sample]]:
    try:
        return json.loads(lines[0]), [Sample.from_json(json.loads(ln)) for ln in lines[1:]]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise CalibrationError(
            f"{path}: unreadable calibration samples ({err}); calibrate again with "
            "resume=False (--no-resume)") from err


def read_samples(out_path: str | Path) -> list[Sample]:
    """The raw samples (every pass) that calibrating to ``out_path`` measured, to fit again."""
    path = samples_path(Path(out_path))
    if not path.exists():
        raise CalibrationError(f"{path}: no calibration samples beside {out_path}")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    return _parse_samples(path, lines)[1] if lines else []


# --------------------------------------------------------------------------- calibrate


def calibrate(
    model: nn.Module,
    resolutions: Sequence[Resolution] | None,
    frames: Sequence[Frame | PointCloud],
    num_samples: int = 200,
    out_path: str | Path = "latency.json",
    *,
    progress: bool = True,
    resume: bool = True,
    seed: int = 0,
    warmup: int = 2,
    dense_widths: int = 4,
    dense_width_samples: int = 10,
    dco: bool = True,
    plots: bool = True,
    variation: LoadVariation = LoadVariation(),
    passes: int = 1,
    after_cloud: Callable[[], None] | None = None,
) -> LatencyModel:
    """Measure ``model`` at every resolution and write the latency model to ``out_path``.

    ``resolutions`` default to :func:`model_resolutions`. ``dense_widths`` crop widths are
    timed on the first ``dense_width_samples`` samples; with ``dco`` every sample also times
    the dense-CNN optimisation's dense and post stages. With ``passes`` > 1 every sample is
    measured again in later passes over all of them; its dense and post times (all their
    variants) are the minimum over the passes, its PFE and sparse-layer times the median
    (:func:`merge_passes`). The model is
    left in eval mode at its first resolution. ``after_cloud`` is called each time a sample
    cloud has run at every resolution (``benchmarks/latency.py --interleave`` times its
    validation frames there, so that the fits and the frames they are judged on share the
    host's speed of the moment).
    """
    from tqdm import tqdm

    keep_freed_memory()  # the runtime's malloc policy, so that its frames time as these
    res = list(resolutions) if resolutions is not None else model_resolutions(model)
    _check_request(passes, num_samples, len(frames), len(res))
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    model.eval()
    header = _header(model, res, seed, variation)
    jsonl = samples_path(out_path)
    samples = _read_resume(jsonl, header) if resume and jsonl.exists() else []
    done = {(s.repeat, s.sample, s.resolution) for s in samples}
    config = model.config  # type: ignore[attr-defined]
    todo = [(k, i, r) for k in range(passes) for i in range(num_samples) for r in res
            if (k, i, r.name) not in done]
    finished = None if plots else _already_finished(out_path, model, res, num_samples, passes,
                                                    bool(todo), resume and not jsonl.exists())
    if finished is not None:  # nothing new: the file stands as written (its "created" too)
        apply_resolution(model, res[0])
        return finished
    if not samples:
        jsonl.write_text(json.dumps(header) + "\n")

    def cloud_of(i: int) -> PointCloud:
        return sample_cloud(frames, i, num_samples, config.point_range, seed, variation)

    if todo and warmup > 0:
        _warm_up(model, res, cloud_of(0), warmup)
    total = passes * num_samples * len(res)
    bar = tqdm(total=total, initial=total - len(todo), disable=not progress, desc="calibrate",
               unit="run")
    with bar, jsonl.open("a") as f:
        for k, i, cloud, group in _by_cloud(todo, after_cloud, cloud_of):
            for r in group:
                apply_resolution(model, r)
                widths = dense_widths if i < dense_width_samples else 0
                s = replace(_measure(model, cloud, r, i, widths, dco), repeat=k)
                f.write(json.dumps(s.to_json()) + "\n")
                f.flush()  # a killed calibration resumes from the last whole line
                samples.append(s)
                bar.update(1)
    apply_resolution(model, res[0])
    wanted = merge_passes([s for s in samples if s.sample < num_samples and s.repeat < passes])
    latency = fit_merged(model, res, wanted, passes)
    save_latency(out_path, latency)
    if plots:
        write_fit_plots(latency, wanted, fits_folder(out_path))
    return latency


def _already_finished(out_path: Path, model: nn.Module, res: list[Resolution], num_samples: int,
                      passes: int, todo: bool, samples_gone: bool) -> LatencyModel | None:
    """The latency file at ``out_path`` where it stands finished for this request, else None."""
    finished = None if todo else _finished(out_path, model, res, passes=passes)
    if finished is None and samples_gone:
        # the raw samples were deleted (they are not committed); a finished file of as many
        # samples still stands, rather than minutes of measuring again
        finished = _finished(out_path, model, res, num_samples, passes)
    return finished


def _check_request(passes: int, num_samples: int, num_frames: int, num_resolutions: int) -> None:
    if passes < 1:
        raise CalibrationError(f"passes={passes}: at least one calibration pass is needed")
    if num_samples < MIN_FIT_SAMPLES:
        raise CalibrationError(
            f"num_samples={num_samples}: the quadratic fits need at least {MIN_FIT_SAMPLES} "
            "samples per resolution"
        )
    if num_frames == 0:
        raise CalibrationError("no frames to calibrate on")
    if num_resolutions == 0:
        raise CalibrationError("no resolutions to calibrate")


def _by_cloud(todo: Sequence[tuple[int, int, Resolution]], after_cloud: Callable[[], None] | None,
              cloud_of: Callable[[int], PointCloud],
              ) -> Iterator[tuple[int, int, PointCloud, list[Resolution]]]:
    """``todo`` (pass, sample, resolution) grouped by sample cloud, each cloud made once;
    ``after_cloud`` runs once every resolution of a cloud has been measured."""
    for (k, i), group in itertools.groupby(todo, key=lambda t: (t[0], t[1])):
        yield k, i, cloud_of(i), [r for _, _, r in group]
        if after_cloud is not None:
            after_cloud()


def _finished(path: Path, model: nn.Module, res: Sequence[Resolution],
              num_samples: int | None = None, passes: int = 1) -> LatencyModel | None:
    """The latency file a finished run of ``passes`` wrote, if it is there, merged them by
    this code's rule and fits ``model`` and ``res`` (and, where ``num_samples`` is given,
    was fitted on that many samples per resolution with this process's torch thread count)."""
    if not path.exists():
        return None
    try:
        latency = load_latency(path, model, res)
    except LatencyFileError:
        return None
    if latency.passes != passes:
        return None
    if passes > 1 and latency.pass_merge != PASS_MERGE:
        # merged by another rule (files from before 2026-12-20 took PFE and sparse from the
        # first pass): refit from the samples, or measure again where they are gone
        return None
    if num_samples is None:
        return latency
    same = (latency.torch_threads == torch.get_num_threads()
            and all(e.num_samples == num_samples for e in latency.entries))
    return latency if same else None


#: How :func:`merge_passes` combines passes, as benchmark outputs record it (files without
#: the record: dense and post the minimum, PFE and sparse the first pass's).
PASS_MERGE = "dense and post: each sample's minimum over them; PFE and sparse: the median"


def fit_merged(model: nn.Module, res: Sequence[Resolution], merged: Sequence[Sample],
               passes: int) -> LatencyModel:
    """The latency model of samples :func:`merge_passes` merged from ``passes`` passes,
    recording the passes and (for more than one) the merge rule."""
    return replace(fit_latency(model, res, merged), passes=passes,
                   pass_merge=PASS_MERGE if passes > 1 else "")


def merge_passes(samples: Sequence[Sample]) -> list[Sample]:
    """One sample per (sample, resolution): the first pass's, with its dense and post times
    (full width, per crop width, and on the dense-CNN optimisation's path) the minimum over
    the passes that measured it, and its PFE and sparse-layer times the median.

    Why the minimum for dense and post: those stages run the same convolutions whatever the
    cloud (at one crop width), so their spread across samples on a shared host is mostly
    other programs taking the cores; their p99, the scheduler's bound, is then set by one or
    two interrupted samples (15 ms above the typical dense time at PillarNet's 0.25 m,
    2026-12-17). Passes run minutes apart, so a burst of load rarely hits one sample in both.

    Why the median for PFE and the sparse layers: their fits predict a frame's typical time,
    so the minimum would be optimistic; but the first pass alone carries whatever phase the
    host was in. In five three-pass PillarNet calibrations here (2026-12-20) the first pass's
    sparse time was more than 10% off the sample's median in 22-39% of the samples and more
    than 20% off in 4-30% (one run: 23-43% slower on its first 75 samples, the same on the
    rest). The median of three outvotes one pass's phase; of two it is their mean."""
    groups: dict[tuple[int, str], list[Sample]] = {}
    for s in samples:
        groups.setdefault((s.sample, s.resolution), []).append(s)
    return [_merged(group) for group in groups.values()]


def _merged(group: list[Sample]) -> Sample:
    first = min(group, key=lambda s: s.repeat)
    if len(group) == 1:
        return first
    times = replace(first.times, pfe=median(s.times.pfe for s in group),
                    sparse=median(s.times.sparse for s in group),
                    dense=min(s.times.dense for s in group),
                    post=min(s.times.post for s in group))
    layers = tuple(replace(layer, seconds=median(s.layers[i].seconds for s in group))
                   for i, layer in enumerate(first.layers))
    widths = {w: min(s.dense_by_width[w] for s in group if w in s.dense_by_width)
              for w in first.dense_by_width}
    dcos = [s.dco for s in group if s.dco is not None]
    dco = (min(d[0] for d in dcos), min(d[1] for d in dcos)) if dcos else None
    return replace(first, times=times, layers=layers, dense_by_width=widths, dco=dco)


def _warm_up(model: nn.Module, res: Sequence[Resolution], cloud: PointCloud, n: int) -> None:
    for r in res:
        apply_resolution(model, r)
        for _ in range(n):
            run_timed(model, cloud, per_layer=True)


# --------------------------------------------------------------------------- fitting


def fit_latency(
    model: nn.Module, resolutions: Sequence[Resolution], samples: Sequence[Sample], *,
    robust: bool = True,
) -> LatencyModel:
    """Fit the latency model from raw samples (see the module docstring); ``robust=False``
    fits the quadratics by least squares (:func:`fit_quadratic`), for comparison."""
    config = model.config  # type: ignore[attr-defined]
    entries = [_fit_resolution(r, [s for s in samples if s.resolution == r.name], robust)
               for r in resolutions]
    lookup = _lookup_table(resolutions, samples) if config.arch in VOXEL_ARCHS else None
    return LatencyModel(
        model_name=config.name,
        arch=config.arch,
        model_hash=model_hash(model),
        device=device_description(model_device(model)),
        torch_threads=torch.get_num_threads(),
        entries=entries,
        lookup=lookup,
        created=now_iso(),
        mural_version=mural.__version__,
    )


def _fit_resolution(res: Resolution, samples: Sequence[Sample], robust: bool) -> ResolutionLatency:
    if len(samples) < MIN_FIT_SAMPLES:
        raise FitError(
            f"resolution {res.name} m: {len(samples)} samples; the fits need at least "
            f"{MIN_FIT_SAMPLES}"
        )
    pfe = fit_quadratic([s.num_points for s in samples], [s.times.pfe for s in samples],
                        f"{res.name} m PFE", robust=robust)
    layers = tuple(LayerFit(name, fit) for name, fit in _layer_fits(res, samples, robust))
    ran = [s for s in samples if s.layers]
    other = None
    if layers and len(ran) >= MIN_FIT_SAMPLES:
        other = fit_quadratic(
            [s.layers[0].num_in for s in ran],
            [max(0.0, s.times.sparse - sum(t.seconds for t in s.layers)) for s in ran],
            f"{res.name} m sparse stage outside its convs", robust=robust,
        )
    totals = [s.times.total for s in samples]
    p99 = StageTimes(**{st: percentile([getattr(s.times, st) for s in samples], 99) for st in STAGES})
    widths: dict[int, list[float]] = {}
    for s in samples:
        for w, t in s.dense_by_width.items():
            widths.setdefault(w, []).append(t)
    entry = ResolutionLatency(
        resolution=res,
        pfe=pfe,
        layers=layers,
        stage_p99=p99,
        e2e_p99=percentile(totals, 99),
        e2e_min=float(min(totals)),
        num_samples=len(samples),
        dense_p99_by_width={w: percentile(ts, 99) for w, ts in sorted(widths.items(), reverse=True)},
        sparse_other=other,
        **_dco_p99(samples),
    )
    entry.e2e_overrun_ratio_p99 = _overrun_ratio_p99(entry, samples)
    return entry


def _overrun_ratio_p99(entry: ResolutionLatency, samples: Sequence[Sample]) -> float | None:
    """p99 of measured / predicted end-to-end, the prediction being MURAL's for each sample
    (PFE fit at its points, sparse fits at its real counts, dense and post p99)."""
    ratios = []
    for s in samples:
        counts = {t.name: t.num_in for t in s.layers}
        if entry.layers and all(lf.name in counts for lf in entry.layers):
            sparse = entry.sparse_time_from_inputs([counts[lf.name] for lf in entry.layers])
        else:  # no sparse CNN (PointPillars), or a sample whose sparse stage was skipped
            sparse = entry.stage_p99.sparse
        predicted = entry.pfe(s.num_points) + sparse + entry.dense_p99 + entry.post_p99
        if predicted > 0:
            ratios.append(s.times.total / predicted)
    return percentile(ratios, 99) if ratios else None


def _dco_p99(samples: Sequence[Sample]) -> dict[str, float]:
    timed = [s.dco for s in samples if s.dco is not None]
    if len(timed) < MIN_FIT_SAMPLES:
        return {}  # calibrated without the DCO path (or an older samples file)
    return {"dco_dense_p99": percentile([t[0] for t in timed], 99),
            "dco_post_p99": percentile([t[1] for t in timed], 99)}


def _layer_fits(res: Resolution, samples: Sequence[Sample], robust: bool,
                ) -> list[tuple[str, Quadratic]]:
    """One fit per sparse layer, in execution order (samples whose sparse stage was skipped,
    an empty cloud, contribute nothing)."""
    names: list[str] = []
    xs: dict[str, list[float]] = {}
    ts: dict[str, list[float]] = {}
    for s in samples:
        for t in s.layers:
            if t.name not in xs:
                names.append(t.name)
                xs[t.name], ts[t.name] = [], []
            xs[t.name].append(t.num_in)
            ts[t.name].append(t.seconds)
    return [(n, fit_quadratic(xs[n], ts[n], f"{res.name} m sparse layer {n}", robust=robust))
            for n in names]


def _lookup_table(resolutions: Sequence[Resolution], samples: Sequence[Sample]) -> LookupTable:
    by_key = {(s.sample, s.resolution): s.times for s in samples}
    names = [r.name for r in resolutions]
    ids = sorted({s.sample for s in samples})
    rows = [[by_key[(i, n)] for n in names] for i in ids if all((i, n) in by_key for n in names)]
    return LookupTable(tuple(names), rows)


# --------------------------------------------------------------------------- plots


def write_fit_plots(latency: LatencyModel, samples: Sequence[Sample], folder: Path) -> list[Path]:
    """One PNG per fit: PFE, each sparse layer, and an end-to-end histogram per resolution."""
    from matplotlib.figure import Figure  # no pyplot: no global backend state

    folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig: Any, name: str) -> None:
        path = folder / name
        atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=80))
        written.append(path)

    for e in latency.entries:
        mine = [s for s in samples if s.resolution == e.resolution.name]
        r = e.resolution.name
        save(_fit_figure(Figure(figsize=(4, 3)), [s.num_points for s in mine],
                         [s.times.pfe for s in mine], e.pfe, f"{r} m PFE", "input points"),
             f"{r}_pfe.png")
        for lf in e.layers:
            pts = [(t.num_in, t.seconds) for s in mine for t in s.layers if t.name == lf.name]
            save(_fit_figure(Figure(figsize=(4, 3)), [p[0] for p in pts], [p[1] for p in pts],
                             lf.fit, f"{r} m {lf.name}", "input active sites"),
                 f"{r}_sparse_{lf.name}.png")
        if e.sparse_other is not None and e.layers:
            ran = [s for s in mine if s.layers]
            save(_fit_figure(Figure(figsize=(4, 3)), [s.layers[0].num_in for s in ran],
                             [s.times.sparse - sum(t.seconds for t in s.layers) for s in ran],
                             e.sparse_other, f"{r} m sparse outside convs", "input active sites"),
                 f"{r}_sparse_other.png")
        fig = Figure(figsize=(4, 3))
        ax = fig.add_subplot()
        ax.hist([1e3 * s.times.total for s in mine], bins=20)
        ax.axvline(1e3 * e.e2e_p99, color="r", label="p99")
        ax.set(title=f"{r} m end to end", xlabel="ms", ylabel="samples")
        ax.legend()
        fig.tight_layout()
        save(fig, f"{r}_e2e_hist.png")
    return written


def _fit_figure(fig: Any, x: Sequence[float], y: Sequence[float], fit: Quadratic,
                title: str, xlabel: str) -> Any:
    ax = fig.add_subplot()
    ax.scatter(x, [1e3 * v for v in y], s=6)
    if len(x):
        grid = np.linspace(min(x), max(x), 50)
        ax.plot(grid, [1e3 * fit(g) for g in grid], color="r",
                label=f"quadratic ({fit.loss} loss), rms {1e3 * fit.residual_rms:.2f} ms")
        ax.legend(fontsize=7)
    ax.set(title=title, xlabel=xlabel, ylabel="ms")
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- CLI entry


def calibrate_checkpoint(
    checkpoint: str | Path,
    data: str | Path,
    out: str | Path,
    samples: int = 200,
    *,
    split: str | None = None,
    device: str = "cpu",
    progress: bool = True,
    resume: bool = True,
    passes: int = 2,
    columns: int | None = None,
) -> LatencyModel:
    """``mural calibrate CKPT --data D --out latency.json [--samples N] [--passes K]``."""
    from mural.data.sources import open_source
    from mural.models.checkpoint import build_from_checkpoint

    model = build_from_checkpoint(checkpoint, device)
    frames = open_source(data, split, columns=columns)
    return calibrate(model, None, frames, samples, out, progress=progress, resume=resume,
                     passes=passes)
