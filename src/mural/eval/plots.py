"""Figures and tables of the deadline benchmark, from its results.json dict.

- ``accuracy_vs_deadline.png``: normalised mAP (mAP / the finest fixed model's mAP with no
  deadline) against the deadline, one line per method (the paper's main figure);
- ``selection_rates.png``: per deadline, a stacked bar of how often MURAL ran each resolution;
- ``ablation.md``: normalised mAP of SS, DS, DS-APS, DS-APS-DCO, DS-APS-DCO-FRC at three
  deadlines (those that ran);
- ``miss_rates.md``: miss rate (%) of every method at every deadline.

PNGs through matplotlib's Agg backend; every file written atomically.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mural.anytime.runtime import ABLATION
from mural.atomic import atomic_write_bytes, atomic_write_text


def _normalised(value: float | None, reference: float | None) -> float:
    if value is None or reference is None or not reference > 0:
        return math.nan
    return 100.0 * value / reference


def _ref(results: dict[str, Any]) -> float | None:
    return (results.get("reference") or {}).get("mean_ap")


def _save(fig: Any, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())


def _figure() -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(6.0, 4.0))


def accuracy_figure(results: dict[str, Any], path: str | Path) -> Path:
    fig, ax = _figure()
    ref = _ref(results)
    for m in results["methods"]:
        xs = [p["deadline_s"] * 1e3 for p in m["points"]]
        ys = [_normalised(p["mean_ap"], ref) for p in m["points"]]
        ax.plot(xs, ys, marker="o", label=m["method"])
    ax.set_xlabel("deadline (ms)")
    ax.set_ylabel("normalized mAP (%)")
    ref_name = (results.get("reference") or {}).get("method", "finest fixed")
    ax.set_title(f"accuracy vs deadline ({results.get('timing', '')}; 100 = {ref_name}, "
                 "no deadline)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    try:
        return _save(fig, Path(path))
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def selection_figure(results: dict[str, Any], path: str | Path, method: str = "mural") -> Path:
    """Stacked resolution-selection rates of ``method`` (default MURAL; else the first
    method that chose among several resolutions)."""
    runs = {m["method"]: m for m in results["methods"]}
    run = runs.get(method) or next(
        (m for m in results["methods"] if any(len(p["selection"]) > 1 for p in m["points"])),
        results["methods"][0],
    )
    names = sorted({r for p in run["points"] for r in p["selection"]}, key=float)
    fig, ax = _figure()
    xs = [f"{p['deadline_s'] * 1e3:g}" for p in run["points"]]
    bottom = [0.0] * len(xs)
    for name in names:
        h = [100.0 * p["selection"].get(name, 0.0) for p in run["points"]]
        ax.bar(xs, h, bottom=bottom, label=f"{name} m")
        bottom = [b + v for b, v in zip(bottom, h, strict=True)]
    ax.set_xlabel("deadline (ms)")
    ax.set_ylabel("frames (%)")
    ax.set_title(f"resolution selection rates: {run['method']}", fontsize=9)
    ax.legend(fontsize=8, title="pillar size")
    try:
        return _save(fig, Path(path))
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def _fmt(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.1f}"


def pick_three(deadlines_ms: Sequence[float]) -> list[float]:
    """The tightest, middle and loosest deadline (fewer when fewer ran)."""
    ds = sorted(set(deadlines_ms))
    if len(ds) <= 3:
        return ds
    return [ds[0], ds[len(ds) // 2], ds[-1]]


_ABLATED = ("scheduler", "use_synthesized", "dense_opt", "forecasting", "predictor")


def _variant_run(results: dict[str, Any], variant: str) -> dict[str, Any] | None:
    """The method run under ``variant``'s name, else one whose options are the variant's
    (the full runtime, run as "mural", is the last row)."""
    want = ABLATION[variant].to_dict()
    for m in results["methods"]:
        if m["method"] == variant:
            return m
    for m in results["methods"]:
        opts = m.get("options") or {}
        if opts and all(opts.get(k) == want[k] for k in _ABLATED):
            return m
    return None


def ablation_table(results: dict[str, Any], deadlines_ms: Sequence[float] | None = None) -> str:
    """Markdown: normalised mAP (%) of the ablation variants at three deadlines."""
    runs = {v: _variant_run(results, v) for v in ABLATION}
    runs = {v: r for v, r in runs.items() if r is not None}
    variants = list(runs)
    if not variants:
        return "No ablation variants (SS, DS, DS-APS, DS-APS-DCO, DS-APS-DCO-FRC) were run.\n"
    chosen = list(deadlines_ms) if deadlines_ms else pick_three(results["deadlines_ms"])
    ref = _ref(results)
    lines = ["| variant | " + " | ".join(f"{d:g} ms" for d in chosen) + " |",
             "|---|" + "---:|" * len(chosen)]
    for v in variants:
        by_d = {round(p["deadline_s"] * 1e3, 6): p for p in runs[v]["points"]}
        cells = [_fmt(_normalised(by_d[round(d, 6)]["mean_ap"], ref))
                 if round(d, 6) in by_d else "n/a" for d in chosen]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    return ("Normalized mAP (%) of MURAL variants (100 = finest fixed model, no deadline).\n\n"
            + "\n".join(lines) + "\n")


def miss_rate_table(results: dict[str, Any]) -> str:
    """Markdown: miss rate (%) per method and deadline."""
    ds = results["deadlines_ms"]
    lines = ["| method | " + " | ".join(f"{d:g} ms" for d in ds) + " |",
             "|---|" + "---:|" * len(ds)]
    for m in results["methods"]:
        by_d = {round(p["deadline_s"] * 1e3, 6): p for p in m["points"]}
        cells = [_fmt(100.0 * by_d[round(d, 6)]["miss_rate"]) if round(d, 6) in by_d else "n/a"
                 for d in ds]
        lines.append(f"| {m['method']} | " + " | ".join(cells) + " |")
    return "Deadline miss rate (%).\n\n" + "\n".join(lines) + "\n"


def write_outputs(results: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """All four outputs into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    return [
        accuracy_figure(results, out / "accuracy_vs_deadline.png"),
        selection_figure(results, out / "selection_rates.png"),
        atomic_write_text(out / "ablation.md", ablation_table(results)),
        atomic_write_text(out / "miss_rates.md", miss_rate_table(results)),
    ]
