"""The closed-loop report: the paper's two tables (dense urban: median completion time and
false-positive rate; dynamic hazards: collisions and average latency) side by side, a JSON of
the same numbers, and a picture strip of one run.

Input: run records as :func:`run_record` writes them (one JSON per run), so the report can be
rebuilt from a folder of finished runs without running anything.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mural.atomic import atomic_write, atomic_write_json, atomic_write_text
from mural.closedloop.anatomy import anatomies, verdict_counts
from mural.closedloop.methods import MURAL_METHODS

FINEST_TOLERANCE = 0.15  # the target: MURAL's median time within 15 % of the finest fixed one


def _fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def _pillar(method: str) -> float | None:
    if method.startswith("fixed:"):
        try:
            return float(method.partition(":")[2])
        except ValueError:
            return None
    return None


def method_order(methods: Sequence[str]) -> list[str]:
    """MURAL first, then fixed resolutions finest first, then oracles fastest first, then the
    rest."""
    def key(m: str) -> tuple[int, float, str]:
        if m in MURAL_METHODS:
            return 0, 0.0, m
        p = _pillar(m)
        if p is not None:
            return 1, p, m
        if m.startswith("oracle"):
            ms = m.partition(":")[2]
            return 2, float(ms) if ms.replace(".", "", 1).isdigit() else 50.0, m
        return 3, 0.0, m
    return sorted(set(methods), key=key)


def _frames_latency(runs: Sequence[dict[str, Any]]) -> float | None:
    lat = [f["latency_ms"] for r in runs for f in r.get("trace", {}).get("frames", [])]
    if lat:
        return float(np.mean(lat))
    vals = [r["metrics"]["mean_latency_ms"] for r in runs if r["metrics"]["mean_latency_ms"]]
    return float(np.mean(vals)) if vals else None


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Per method: the dense-urban row, the hazard row, and the checks against the targets."""
    by_method: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_method.setdefault(r["metrics"]["method"], []).append(r)
    rows = {}
    for m in method_order(list(by_method)):
        runs = by_method[m]
        dense = [r for r in runs if r["metrics"]["kind"] == "dense"]
        hazard = [r for r in runs if r["metrics"]["kind"] == "hazard"]
        rows[m] = {"dense": _dense_row(dense), "hazard": _hazard_row(hazard),
                   "mean_latency_ms": _frames_latency(runs)}
    return {"methods": rows, "checks": target_checks(rows),
            "collisions": [a.to_dict() for a in anatomies(list(records))]}


def _dense_row(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    if not runs:
        return {"runs": 0}
    ms = [r["metrics"] for r in runs]
    # a run that never reached the goal counts with its time limit: a stall is slow, not absent
    times = [m["completion_time"] if m["completed"] else m["sim_time"] for m in ms]
    dets, fps = sum(m["detections"] for m in ms), sum(m["false_positives"] for m in ms)
    return {
        "runs": len(ms), "completed": sum(m["completed"] for m in ms),
        "median_time_s": float(statistics.median(times)),
        "fp_rate": fps / dets if dets else None, "detections": dets, "false_positives": fps,
        "collisions": sum(m["collided"] for m in ms),
        "mean_latency_ms": _frames_latency(runs),
        "resolution_share": _shares(ms),
    }


def _hazard_row(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    if not runs:
        return {"runs": 0}
    ms = [m["metrics"] for m in runs]
    per: dict[str, list[int]] = {}
    for m in ms:
        c = per.setdefault(m["scenario"], [0, 0])
        c[0] += int(m["collided"])
        c[1] += 1
    return {"runs": len(ms), "collisions": sum(m["collided"] for m in ms),
            # runs that neither collided nor finished: stopped for phantoms, maybe before
            # the hazard even started (then "safe" only by never meeting it)
            "stalls": sum(not m["collided"] and not m["completed"] for m in ms),
            "hazard_not_met": sum(not m.get("hazard_triggered", True) for m in ms),
            "per_scenario": {k: {"collisions": v[0], "runs": v[1]} for k, v in sorted(per.items())},
            "mean_latency_ms": _frames_latency(runs), "resolution_share": _shares(ms)}


def _shares(ms: Sequence[dict[str, Any]]) -> dict[str, float]:
    counts: dict[str, float] = {}
    total = 0
    for m in ms:
        for r, share in m["resolution_share"].items():
            counts[r] = counts.get(r, 0.0) + share * m["frames"]
        total += m["frames"]
    return {r: c / total for r, c in sorted(counts.items())} if total else {}


def _mostly_completed(dense: dict[str, Any]) -> bool:
    """More than half the runs reached the goal: the median is a completion time."""
    return 2 * dense["completed"] > dense["runs"]


def target_checks(rows: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets, judged from the per-method rows of :func:`summarize`."""
    fixed = sorted((p, m) for m in rows if (p := _pillar(m)) is not None)
    out: dict[str, Any] = {}
    mural = rows.get("mural")
    if mural and mural["hazard"].get("runs"):
        out["mural_no_hazard_collision"] = mural["hazard"]["collisions"] == 0
        out["mural_met_every_hazard"] = mural["hazard"]["hazard_not_met"] == 0
    if mural and fixed and mural["dense"].get("runs") and rows[fixed[0][1]]["dense"].get("runs"):
        finest_row = rows[fixed[0][1]]["dense"]
        ratio = mural["dense"]["median_time_s"] / finest_row["median_time_s"]
        out["mural_over_finest_median_time"] = ratio
        # a stalled run counts with its time limit: when most of the finest baseline's runs
        # stalled its median is that limit, and the comparison says nothing (None); when most
        # of MURAL's did, its median is the limit too, which is no completion time (False)
        if not _mostly_completed(finest_row):
            out["mural_within_15pct_of_finest"] = None
        else:
            out["mural_within_15pct_of_finest"] = (_mostly_completed(mural["dense"])
                                                   and ratio <= 1 + FINEST_TOLERANCE)
    if fixed:
        finest_t = min(rows[m]["dense"].get("median_time_s", math.inf) for _, m in fixed)
        good = []
        for _, m in fixed:
            d, h = rows[m]["dense"], rows[m]["hazard"]
            safe = h.get("runs", 0) > 0 and h["collisions"] == 0 and h["hazard_not_met"] == 0
            quick = (d.get("runs", 0) > 0 and _mostly_completed(d)
                     and d["median_time_s"] <= (1 + FINEST_TOLERANCE) * finest_t)
            if safe and quick:
                good.append(m)
        out["fixed_good_at_both"] = good
        out["no_fixed_good_at_both"] = not good
        out.update(_finest_and_coarsest(rows, [m for _, m in fixed]))
        if mural and mural["hazard"].get("runs") and mural["dense"].get("runs"):
            out["fixed_at_least_as_good_as_mural"] = [
                m for _, m in fixed if _at_least_as_good(rows[m], mural)]
    return out


def _finest_and_coarsest(rows: dict[str, Any], fixed: list[str]) -> dict[str, bool]:
    """The issue's spelled-out form of "no fixed size is good at both": the finest fixed size
    collides in the hazards, and the coarsest stalls or is more than 15% slower than the
    finest in dense urban. ``no_fixed_good_at_both`` asks it of every fixed size."""
    if len(fixed) < 2:
        return {}
    out: dict[str, bool] = {}
    fine, coarse = rows[fixed[0]], rows[fixed[-1]]
    if fine["hazard"].get("runs"):
        out["finest_fixed_collides"] = fine["hazard"]["collisions"] > 0
    fd, cd = fine["dense"], coarse["dense"]
    if fd.get("runs") and cd.get("runs") and _mostly_completed(fd):
        out["coarsest_fixed_stalls_or_slow"] = (
            not _mostly_completed(cd)
            or cd["median_time_s"] > (1 + FINEST_TOLERANCE) * fd["median_time_s"])
    return out


def _at_least_as_good(row: dict[str, Any], mural: dict[str, Any]) -> bool:
    """No more hazard collisions, as many dense runs completed, a median no slower: while
    every method collides, ``fixed_good_at_both`` is empty for any model, and this says
    whether MURAL still beats each fixed size somewhere."""
    d, h, md, mh = row["dense"], row["hazard"], mural["dense"], mural["hazard"]
    if not (d.get("runs") and h.get("runs")):
        return False
    return (h["collisions"] <= mh["collisions"] and d["completed"] >= md["completed"]
            and d["median_time_s"] <= md["median_time_s"])


# ---------------------------------------------------------------- tables


def _verdict(value: object) -> str:
    return "undecided (the finest baseline stalled in most runs)" if value is None else str(value)


def tables_markdown(summary: dict[str, Any]) -> str:
    rows = summary["methods"]
    lines = ["| Method | Median time (s) | FP rate (%) | Completed | Collisions (hazards) | "
             "Hazard stalls | Hazard latency (ms) | Mean latency (ms) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for m, r in rows.items():
        d, h = r["dense"], r["hazard"]
        fp = None if d.get("fp_rate") is None else 100 * d["fp_rate"]
        done = f"{d['completed']}/{d['runs']}" if d.get("runs") else "-"
        coll = f"{h['collisions']}/{h['runs']}" if h.get("runs") else "-"
        stall = f"{h['stalls']}/{h['runs']}" if h.get("runs") else "-"
        lines.append(f"| {m} | {_fmt(d.get('median_time_s'), '.2f')} | {_fmt(fp)} | {done} | "
                     f"{coll} | {stall} | {_fmt(h.get('mean_latency_ms'))} | "
                     f"{_fmt(r['mean_latency_ms'])} |")
    out = ["## Closed loop: dense urban (left) and dynamic hazards (right)", "", *lines, ""]
    scen = sorted({s for r in rows.values() for s in r["hazard"].get("per_scenario", {})})
    if scen:
        out += ["Collisions per hazard scenario:", "",
                "| Method | " + " | ".join(scen) + " |", "|---|" + "---:|" * len(scen)]
        for m, r in rows.items():
            per = r["hazard"].get("per_scenario", {})
            cells = [f"{per[s]['collisions']}/{per[s]['runs']}" if s in per else "-" for s in scen]
            out.append(f"| {m} | " + " | ".join(cells) + " |")
        out.append("")
    out += _collisions_markdown(summary.get("collisions", []))
    checks = summary["checks"]
    if checks:
        out += ["Targets:", ""] + [f"- {k}: {_verdict(v)}" for k, v in checks.items()] + [""]
    return "\n".join(out)


def _brake(brake: float | None, left: float | None) -> str:
    return "-" if brake is None or left is None else f"{brake:.1f} / {left:.1f}"


def collision_rows(collisions: Sequence[dict[str, Any]]) -> list[str]:
    """A markdown table of :mod:`mural.closedloop.anatomy` chains, one row each."""
    out = ["| Method | Scenario | Seed | Start | Visible | Detected | Delivered (size) | "
           "Confirmed | Stop | Hit (m/s) | Brake / left at delivery (m) | at confirmation (m) | "
           "Verdict | Read until the stop as |",
           "|---|---|---:|---:|---:|---:|---|---:|---:|---|---|---|---|---|"]
    for a in collisions:
        size = f" ({a['resolution']})" if a["resolution"] else ""
        out.append(f"| {a['method']} | {a['scenario']} | {a['seed']} | "
                   f"{a['started_at']:.2f} | {_fmt(a['visible_at'], '.2f')} | "
                   f"{_fmt(a['detected_at'], '.2f')} | {_fmt(a['delivered_at'], '.2f')}{size} | "
                   f"{_fmt(a['confirmed_at'], '.2f')} | {_fmt(a['stop_at'], '.2f')} | "
                   f"{a['collision_at']:.2f} ({a['collision_speed']:.1f}) | "
                   f"{_brake(a['braking_at_delivery'], a['left_at_delivery'])} | "
                   f"{_brake(a['braking_at_confirmation'], a['left_at_confirmation'])} | "
                   f"{a['verdict']} | {a.get('read_as') or '-'} |")
    return out


def _collisions_markdown(collisions: Sequence[dict[str, Any]]) -> list[str]:
    """Each hazard collision's chain and the verdicts counted per method (none: no lines)."""
    if not collisions:
        return []
    out = ["Hazard collisions link by link (s of sim time; brake / left: the metres a full "
           "brake from that link needs, and what the ego drove from it to the hit; "
           "mural.closedloop.anatomy):", "", *collision_rows(collisions), ""]
    for m, counts in verdict_counts(list(collisions)).items():
        out.append(f"- {m}: " + ", ".join(f"{n} {v}" for v, n in counts.items() if n))
    return out + [""]


def write_report(records: Sequence[dict[str, Any]], out_dir: str | Path,
                 extra: dict[str, Any] | None = None, strip: dict[str, Any] | None = None,
                 prefix: str = "closed_loop") -> dict[str, Path]:
    """``prefix.json`` (numbers), ``prefix.md`` (tables), ``prefix_strip.png`` (one run)."""
    out = Path(out_dir)
    summary = summarize(records)
    paths = {
        "json": atomic_write_json(out / f"{prefix}.json", {**(extra or {}), **summary}),
        "markdown": atomic_write_text(out / f"{prefix}.md", tables_markdown(summary)),
    }
    if strip is not None:
        paths["strip"] = plot_strip(strip, out / f"{prefix}_strip.png")
    if summary["collisions"]:
        paths["collisions"] = plot_collisions(summary["collisions"],
                                              out / f"{prefix}_collisions.png")
    return paths


# ---------------------------------------------------------------- picture strip


def _rect(ax: Any, b: Sequence[float], **kw: Any) -> None:
    from mural.closedloop.collision import corners

    c = corners(*b)
    ax.fill(c[:, 0], c[:, 1], **kw)


def plot_strip(record: dict[str, Any], path: str | Path, panels: int = 5) -> Path:
    """BEV panels of one run (ego red, truth grey, detections coloured, newest sweep's points)
    with the frame's time, speed, deadline, resolution and latency; below, per frame: the
    deadline and the latency over time, coloured by the chosen resolution."""
    from matplotlib.figure import Figure

    trace, m = record["trace"], record["metrics"]
    snaps = trace["snapshots"]
    frames = trace["frames"]
    fig = Figure(figsize=(3.4 * max(1, min(panels, len(snaps))), 7.2))
    n = max(1, min(panels, len(snaps)))
    pick = np.linspace(0, len(snaps) - 1, n).round().astype(int) if snaps else []
    for i, k in enumerate(pick):
        ax = fig.add_subplot(2, n, i + 1)
        _bev_panel(ax, snaps[k], frames[snaps[k]["frame"]] if snaps[k]["frame"] < len(frames) else None)
    ax = fig.add_subplot(2, 1, 2)
    _timeline(ax, frames)
    coll = f", collision with {m['collision_kind']}" if m["collided"] else ""
    done = f"done in {m['completion_time']:.1f} s" if m["completed"] else "not completed"
    fig.suptitle(f"{m['scenario']} seed {m['seed']}, {m['method']}: {done}{coll}", fontsize=10)
    fig.tight_layout()
    return atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=90))


#: (field, label, colour) of each link of a collision's chain, in order
_LINKS = (("detected_at", "detected", "tab:blue"), ("delivered_at", "delivered", "tab:cyan"),
          ("confirmed_at", "confirmed", "tab:green"), ("stop_at", "stop", "tab:orange"),
          ("collision_at", "hit", "tab:red"))


def plot_collisions(collisions: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """One row per hazard collision: its chain's links in seconds after the hazard started,
    the row labelled with method, scenario, seed and verdict."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.0, 1.2 + 0.28 * len(collisions)))
    ax = fig.add_subplot(1, 1, 1)
    labelled: set[str] = set()
    for row, a in enumerate(collisions):
        ax.plot([0.0, a["collision_at"] - a["started_at"]], [row, row], color="0.8", zorder=1)
        for key, label, color in _LINKS:
            if a[key] is not None:
                ax.scatter(a[key] - a["started_at"], row, color=color, s=18, zorder=2,
                           label=None if label in labelled else label)
                labelled.add(label)
    ax.set_yticks(range(len(collisions)),
                  [f"{a['method']} {a['scenario']} {a['seed']}: {a['verdict']}" for a in collisions],
                  fontsize=6)
    ax.invert_yaxis()
    ax.set_xlabel("s after the hazard started")
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=90, bbox_inches="tight"))


def _bev_panel(ax: Any, snap: dict[str, Any], frame: dict[str, Any] | None) -> None:
    ex, ey = snap["ego"][0], snap["ego"][1]
    pts = np.asarray(snap["points"]).reshape(-1, 2)
    if len(pts):
        ax.scatter(pts[:, 0], pts[:, 1], s=0.3, c="0.6", linewidths=0)
    for b in snap["truth"]:
        if abs(b[0] - ex) < 40 and abs(b[1] - ey) < 30:
            _rect(ax, b, fill=False, edgecolor="0.35", linewidth=0.6)
    _rect(ax, snap["ego"], color="tab:red", alpha=0.8)
    title = f"t={snap['time']:.2f} s"
    if frame is not None:
        for b, name in zip(frame["boxes"], frame["names"], strict=True):
            color = "tab:orange" if name == "pedestrian" else "tab:blue"
            _rect(ax, b, fill=False, edgecolor=color, linewidth=1.0)
        title += (f"\nv={frame['speed']:.1f} m/s, d={frame['deadline_ms']:.0f} ms\n"
                  f"res {frame['resolution']}, lat {frame['latency_ms']:.0f} ms")
    ax.set_xlim(ex - 10, ex + 35)
    ax.set_ylim(ey - 15, ey + 15)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=6)


def _timeline(ax: Any, frames: Sequence[dict[str, Any]]) -> None:
    if not frames:
        ax.text(0.5, 0.5, "no frames", ha="center")
        return
    t = [f["t_start"] for f in frames]
    ax.plot(t, [f["deadline_ms"] for f in frames], color="k", linewidth=1, label="deadline")
    res = sorted({f["resolution"] for f in frames})
    cmap = {r: c for r, c in zip(res, ("tab:green", "tab:orange", "tab:purple", "tab:brown",
                                        "tab:pink", "tab:olive", "tab:cyan"), strict=False)}
    for r in res:
        sel = [f for f in frames if f["resolution"] == r]
        ax.scatter([f["t_start"] for f in sel], [f["latency_ms"] for f in sel], s=8,
                   color=cmap.get(r, "tab:gray"), label=f"latency, {r}")
    ax2 = ax.twinx()
    ax2.plot(t, [f["speed"] for f in frames], color="tab:red", linewidth=0.8, alpha=0.6)
    ax2.set_ylabel("speed (m/s)", color="tab:red", fontsize=8)
    ax.set(xlabel="sim time (s)", ylabel="ms")
    ax.legend(fontsize=7, loc="upper left")
