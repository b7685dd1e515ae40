"""Time the two sparse conv backends side by side at the grid sizes the detectors use.

Each case times, in one process and interleaved repetition by repetition (these machines are
shared and noisy), the forward pass (kernel map build included: maps are per frame) and the
forward + backward pass of one layer, for ``spconv`` (single-threaded inside its calls) and
``native`` (torch threads), and for 2-D cases a dense torch conv2d over the whole grid as a
yardstick. Medians are written to benchmarks/results/sparse_conv.json (atomically) with the
machine, the commit and the time, and printed as a table with the ratio native / spconv.

    PYTHONPATH=src .venv/bin/python benchmarks/sparse_conv.py [--repeats 7] [--threads 2]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from mural.atomic import atomic_write_json
from mural.ops import sparse as sp
from mural.ops.sparse import SparseTensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from provenance import git_commit  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "sparse_conv.json"


@dataclass(frozen=True)
class Case:
    name: str
    shape: tuple[int, ...]
    active: int
    c_in: int
    c_out: int
    subm: bool


@dataclass
class Timing:
    case: str
    shape: list[int]
    active: int
    out_active: int
    c_in: int
    c_out: int
    op: str
    fwd_ms: dict[str, float]
    fwd_bwd_ms: dict[str, float]


def cases() -> list[Case]:
    out = []
    # Pillar grids: ~15k of 65k cells at 256^2, a higher fraction at coarser pillars.
    for side, active in ((256, 15000), (200, 10000), (128, 5000)):
        for c in (32, 64):
            for subm in (True, False):
                op = "subm3x3" if subm else "conv3x3s2"
                out.append(Case(f"bev{side}_c{c}_{op}", (side, side), active, c, c, subm))
    out.append(Case("vox41x256x256_subm16", (41, 256, 256), 40000, 16, 16, True))
    out.append(Case("vox41x256x256_conv16to32s2", (41, 256, 256), 40000, 16, 32, False))
    return out


def lidar_like_sites(shape: tuple[int, ...], active: int, seed: int) -> torch.Tensor:
    """(active, 1 + D) int32 sites: clustered blobs, denser near the sensor (grid centre)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 1, *[max(2, s // 8) for s in shape], generator=g)
    mode = "bilinear" if len(shape) == 2 else "trilinear"
    field = F.interpolate(coarse, size=shape, mode=mode, align_corners=False)[0, 0]
    axes = torch.meshgrid(*[torch.linspace(-1, 1, s) for s in shape[-2:]], indexing="ij")
    radial = 1.0 - 0.5 * torch.sqrt(axes[0] ** 2 + axes[1] ** 2)
    score = field * radial + 0.25 * torch.rand(shape, generator=g)
    if len(shape) == 3:  # voxels: most returns near the ground (low z index)
        score = score - 0.02 * torch.arange(shape[0]).view(-1, 1, 1)
    top = score.flatten().topk(active).indices
    coords = torch.stack(torch.unravel_index(top, shape), dim=1)
    coords = coords[torch.argsort(top)]
    batch = torch.zeros(active, 1, dtype=torch.int64)
    return torch.cat([batch, coords], dim=1).to(torch.int32).contiguous()


def make_conv(case: Case, backend: str) -> sp.SparseConvNd:
    torch.manual_seed(0)
    nd = len(case.shape)
    if case.subm:
        cls = sp.SubMConv2d if nd == 2 else sp.SubMConv3d
        return cls(case.c_in, case.c_out, 3, padding=1, backend=backend)
    cls = sp.SparseConv2d if nd == 2 else sp.SparseConv3d
    return cls(case.c_in, case.c_out, 3, stride=2, padding=1, backend=backend)


def forward(conv: sp.SparseConvNd, x: SparseTensor) -> Callable[[], object]:
    def run() -> object:
        with torch.no_grad():
            return conv(x)

    return run


def forward_backward(conv: sp.SparseConvNd, x: SparseTensor) -> Callable[[], object]:
    def run() -> object:
        feats = x.features.detach().requires_grad_(True)
        out = conv(x.replace_features(feats))
        out.features.sum().backward()
        return out

    return run


def dense_forward(case: Case, x: SparseTensor, conv: sp.SparseConvNd) -> Callable[[], object]:
    dense = x.to_dense()
    w = conv.weight.detach().movedim(-1, 1).contiguous()
    stride = 1 if case.subm else 2

    def run() -> object:
        with torch.no_grad():
            return F.conv2d(dense, w, stride=stride, padding=1)

    return run


def timed(fn: Callable[[], object]) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def measure(case: Case, backends: list[str], repeats: int) -> Timing:
    sites = lidar_like_sites(case.shape, case.active, seed=case.active)
    feats = torch.randn(case.active, case.c_in, generator=torch.Generator().manual_seed(1))
    x = SparseTensor.create(feats, sites, case.shape, 1)
    convs = {b: make_conv(case, b) for b in backends}
    runs: dict[str, dict[str, Callable[[], object]]] = {"fwd": {}, "fwd_bwd": {}}
    for b, conv in convs.items():
        runs["fwd"][b] = forward(conv, x)
        runs["fwd_bwd"][b] = forward_backward(conv, x)
    if len(case.shape) == 2:
        runs["fwd"]["dense_torch"] = dense_forward(case, x, convs[backends[0]])
    samples: dict[str, dict[str, list[float]]] = {k: {b: [] for b in v} for k, v in runs.items()}
    for fns in runs.values():  # warm-up: allocator, spconv's first-call setup
        for fn in fns.values():
            fn()
    for _ in range(repeats):  # interleaved so load spikes hit every backend alike
        for kind, fns in runs.items():
            for b, fn in fns.items():
                samples[kind][b].append(timed(fn))
    out_active = forward(convs[backends[0]], x)().num_active  # type: ignore[attr-defined]

    def med(kind: str) -> dict[str, float]:
        return {b: 1e3 * statistics.median(v) for b, v in samples[kind].items()}

    return Timing(
        case.name,
        list(case.shape),
        case.active,
        out_active,
        case.c_in,
        case.c_out,
        "subm" if case.subm else "strided",
        med("fwd"),
        med("fwd_bwd"),
    )


def machine() -> dict[str, object]:
    info: dict[str, object] = {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }
    try:
        import spconv

        info["spconv"] = spconv.__version__
    except ImportError:
        info["spconv"] = None
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        info["cpu_model"] = names[0] if names else None
    except OSError:
        pass
    return info


def print_table(rows: list[Timing]) -> None:
    head = (
        f"{'case':30s} {'in':>6s} {'out':>6s} | {'fwd spconv':>10s} {'native':>8s} "
        f"{'dense':>7s} {'nat/sp':>6s} | {'f+b spconv':>10s} {'native':>8s} {'nat/sp':>6s}"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        f, fb = r.fwd_ms, r.fwd_bwd_ms
        dense = f"{f['dense_torch']:7.1f}" if "dense_torch" in f else f"{'-':>7s}"
        sp_f, sp_fb = f.get("spconv", float("nan")), fb.get("spconv", float("nan"))
        print(
            f"{r.case:30s} {r.active:6d} {r.out_active:6d} | {sp_f:10.1f} {f['native']:8.1f} "
            f"{dense} {f['native'] / sp_f:6.2f} | {sp_fb:10.1f} {fb['native']:8.1f} "
            f"{fb['native'] / sp_fb:6.2f}"
        )
    print("times in ms (median); nat/sp > 1 means spconv is faster")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="timed repetitions per case")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (native backend)")
    ap.add_argument("--only", default="", help="run only cases whose name contains this")
    ap.add_argument("--out", type=Path, default=RESULTS, help="JSON output path")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.threads < 1:
        ap.error("--repeats and --threads must be >= 1")
    torch.set_num_threads(args.threads)
    backends = ["native"] + (["spconv"] if sp._spconv_available() else [])
    rows = [measure(c, backends, args.repeats) for c in cases() if args.only in c.name]
    print_table(rows)
    payload = {
        "benchmark": "sparse_conv",
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "commit": git_commit(),
        "machine": machine(),
        "repeats": args.repeats,
        "note": "medians in ms; forward includes the kernel map build; spconv runs on one "
        "thread inside its calls, native on torch_threads",
        "results": [asdict(r) for r in rows],
    }
    atomic_write_json(args.out, payload)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
