"""The paper's BN-parameter figure: channel-wise means of every BatchNorm parameter against
the grid area, one line per layer, synthesized resolutions marked '*'."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from mural.anytime.synthesis import BN_PARAMS, BNParameterMeans
from mural.atomic import atomic_write

TITLES = {
    "weight": "weight (scale)",
    "bias": "bias (shift)",
    "running_mean": "running mean",
    "running_var": "running variance",
}


def pick_layers(layers: Sequence[str], max_layers: int) -> list[str]:
    """At most ``max_layers`` layers spread evenly from the first to the last."""
    if max_layers < 1:
        raise ValueError(f"max_layers must be at least 1, got {max_layers}")
    if len(layers) <= max_layers:
        return list(layers)
    idx = np.unique(np.linspace(0, len(layers) - 1, max_layers).round().astype(int))
    return [layers[i] for i in idx]


def _tick_label(means: BNParameterMeans, i: int) -> str:
    r = means.resolutions[i]
    return f"{r.grid[0]}x{r.grid[1]}" + ("*" if r.synthesized else "")


def plot_bn_parameters(
    means: BNParameterMeans,
    out_path: str | Path,
    layers: Sequence[str] | None = None,
    max_layers: int = 6,
) -> Path:
    """Write the 4-panel figure (weight, bias, running mean, running variance) as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = list(layers) if layers is not None else pick_layers(means.layers, max_layers)
    unknown = [n for n in chosen if n not in means.layers]
    if unknown:
        raise ValueError(f"plot_bn_parameters: no BatchNorm layer named {unknown[0]!r}")
    order = np.argsort(means.areas)
    areas = means.areas[order]
    synth = np.array([means.resolutions[i].synthesized for i in order])
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for ax, param in zip(axes.flat, BN_PARAMS, strict=True):
        for name in chosen:
            row = means.values[param][means.layers.index(name)][order]
            (line,) = ax.plot(areas, row, "-", label=name)
            ax.plot(areas[~synth], row[~synth], "o", color=line.get_color())
            ax.plot(areas[synth], row[synth], "*", color=line.get_color(), markersize=11)
        ax.set_title(TITLES[param])
        ax.set_xlabel("grid area (BEV cells)")
        ax.set_xticks(areas, [_tick_label(means, i) for i in order], rotation=45, fontsize=7)
    _legend(fig, axes.flat[0])
    fig.suptitle("Channel-wise means of BatchNorm parameters (* = synthesized)")
    fig.tight_layout(rect=(0, 0, 0.8, 0.96))
    out = Path(out_path)
    atomic_write(out, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)
    return out


def _legend(fig, ax) -> None:
    from matplotlib.lines import Line2D

    handles, labels = ax.get_legend_handles_labels()
    handles += [Line2D([], [], ls="", marker="o", color="k"),
                Line2D([], [], ls="", marker="*", color="k", markersize=11)]  # fmt: skip
    labels += ["trained", "synthesized *"]
    fig.legend(handles, labels, loc="center right", fontsize=8)
