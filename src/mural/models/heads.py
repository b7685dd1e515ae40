"""The CenterPoint detection head (Yin et al. 2021): class-grouped heatmaps and box attributes
on a dense BEV map, their training targets and losses, and decoding to :class:`Detections`.

Resolution is a run-time argument. The weights never depend on the grid: every method that
needs geometry (:meth:`CenterHead.targets`, :meth:`CenterHead.decode`,
:meth:`CenterHead.predict`) takes the ``grid`` (:class:`mural.types.GridSpec`, ``nx`` x
``ny`` cells) and the output ``stride`` ``S`` per call, and checks that the feature map is
``(B, C, ny / S, nx / S)``, indexed ``[b, c, y, x]``. A detector that switches pillar size just
passes the new grid; the head keeps no per-resolution state.

Inference can skip most of the attribute convolutions (the paper's dense-CNN optimisation):
:meth:`CenterHead.predict` with ``sparse_attributes=True`` computes the heatmaps on the whole
map and the attribute branches only on a small patch around each top-K peak
(:meth:`CenterHead.attributes_at`). In eval mode this equals the full computation exactly.

Every normalisation is a plain ``nn.BatchNorm2d`` inside an ``nn.Sequential`` and is always
called as a module, so a later pass can swap each one for a resolution-aware norm.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from mural.models.norm import ResolutionAwareBatchNorm
from mural.ops.nms import circle_nms, rotated_nms
from mural.types import Detections, GridSpec

#: CenterPoint's nuScenes class groups; each group gets its own heatmap and attribute branches.
DEFAULT_TASKS: tuple[tuple[str, ...], ...] = (
    ("car",),
    ("truck", "construction_vehicle"),
    ("bus", "trailer"),
    ("barrier",),
    ("motorcycle", "bicycle"),
    ("pedestrian", "traffic_cone"),
)

#: Circle-NMS centre distances in metres. CenterPoint's nuScenes config lists car 4, truck 12,
#: bus 10, trailer 12, construction_vehicle 12, pedestrian 0.175, motorcycle 0.85, bicycle 0.85,
#: traffic_cone 0.175, barrier 1, but its circle_nms compares those numbers with the *squared*
#: centre distance; these are their square roots, so suppression matches CenterPoint's (a 4 m
#: Euclidean car radius would also remove neighbours in a row of parked cars).
CIRCLE_NMS_DIST: dict[str, float] = {
    "car": 2.0,
    "truck": math.sqrt(12.0),
    "construction_vehicle": math.sqrt(12.0),
    "bus": math.sqrt(10.0),
    "trailer": math.sqrt(12.0),
    "barrier": 1.0,
    "motorcycle": math.sqrt(0.85),
    "bicycle": math.sqrt(0.85),
    "pedestrian": math.sqrt(0.175),
    "traffic_cone": math.sqrt(0.175),
}

#: Attribute branches and their channels, in the order of the regression tensor.
ATTRIBUTES: tuple[tuple[str, int], ...] = (("offset", 2), ("z", 1), ("size", 3), ("rot", 2))
VELOCITY: tuple[str, int] = ("vel", 2)

NMS_KINDS = ("circle", "rotated", "none")
_MAX_LOG_SIZE = 6.0  # exp(6) = 403 m: keeps early-training decodes finite


@dataclass(frozen=True)
class CenterHeadConfig:
    """Architecture, target, loss and decoding settings (CenterPoint nuScenes defaults)."""

    in_channels: int
    tasks: tuple[tuple[str, ...], ...] = DEFAULT_TASKS
    shared_channels: int = 64
    head_channels: int = 64
    with_velocity: bool = True
    heatmap_bias: float = -2.19
    max_objects: int = 500  # per task and sample; further boxes are dropped
    min_overlap: float = 0.1
    min_radius: int = 2
    code_weights: tuple[float, ...] | None = None  # None: 1 each, 0.2 for velocity
    # negative slope of the attribute branches' hidden activation; 0: ReLU (CenterPoint's)
    attribute_leak: float = 0.0
    reg_weight: float = 0.25
    heatmap_weight: float = 1.0
    topk: int = 500  # peaks per task and sample
    score_threshold: float = 0.1
    nms: str = "circle"
    circle_nms_dist: Mapping[str, float] = field(default_factory=lambda: dict(CIRCLE_NMS_DIST))
    rotated_nms_iou: float = 0.2
    max_per_task: int = 500
    max_detections: int = 500
    z_range: tuple[float, float] = (-10.0, 10.0)  # decoded centres outside are dropped

    def __post_init__(self) -> None:
        if self.in_channels < 1 or self.shared_channels < 1 or self.head_channels < 1:
            raise ValueError(
                f"CenterHeadConfig: channels must be positive, got in_channels="
                f"{self.in_channels}, shared_channels={self.shared_channels}, "
                f"head_channels={self.head_channels}"
            )
        names = [n for task in self.tasks for n in task]
        if not self.tasks or any(len(t) == 0 for t in self.tasks):
            raise ValueError(
                f"CenterHeadConfig.tasks: need non-empty class groups, got {self.tasks}"
            )
        if len(set(names)) != len(names):
            raise ValueError(f"CenterHeadConfig.tasks: a class appears twice in {self.tasks}")
        if self.nms not in NMS_KINDS:
            raise ValueError(f"CenterHeadConfig.nms must be one of {NMS_KINDS}, got {self.nms!r}")
        missing = [n for n in names if n not in self.circle_nms_dist]
        if self.nms == "circle" and missing:
            raise ValueError(f"CenterHeadConfig.circle_nms_dist has no distance for {missing}")
        if len(self.weights) != self.num_reg_channels:
            raise ValueError(
                f"CenterHeadConfig.code_weights: need {self.num_reg_channels} weights "
                f"(offset 2, z 1, size 3, rot 2{', vel 2' if self.with_velocity else ''}), "
                f"got {len(self.weights)}"
            )
        for key in ("max_objects", "topk", "max_per_task", "max_detections", "min_radius"):
            if getattr(self, key) < 0:
                raise ValueError(f"CenterHeadConfig.{key} must be >= 0, got {getattr(self, key)}")
        if not 0.0 <= self.attribute_leak < 1.0:
            raise ValueError(
                f"CenterHeadConfig.attribute_leak must be in [0, 1), got {self.attribute_leak}"
            )
        if not 0.0 < self.min_overlap < 1.0:
            raise ValueError(
                f"CenterHeadConfig.min_overlap must be in (0, 1), got {self.min_overlap}"
            )

    @property
    def attributes(self) -> tuple[tuple[str, int], ...]:
        return ATTRIBUTES + ((VELOCITY,) if self.with_velocity else ())

    @property
    def num_reg_channels(self) -> int:
        return sum(c for _, c in self.attributes)

    @property
    def weights(self) -> tuple[float, ...]:
        if self.code_weights is not None:
            return tuple(self.code_weights)
        return (1.0,) * 8 + ((0.2, 0.2) if self.with_velocity else ())

    @property
    def class_names(self) -> tuple[str, ...]:
        return tuple(n for task in self.tasks for n in task)


@dataclass(frozen=True)
class BevGeometry:
    """Where the cells of a stride-``S`` feature map lie in the ego frame."""

    height: int  # ny / S
    width: int  # nx / S
    xmin: float
    ymin: float
    xmax: float
    ymax: float
    cell_x: float  # metres per feature cell along x (S * dx)
    cell_y: float

    @staticmethod
    def from_grid(grid: GridSpec, stride: int) -> BevGeometry:
        grid.check_stride(stride)
        nx, ny, _ = grid.shape
        r = grid.point_range
        return BevGeometry(
            height=ny // stride,
            width=nx // stride,
            xmin=r[0],
            ymin=r[1],
            xmax=r[3],
            ymax=r[4],
            cell_x=grid.cell_size[0] * stride,
            cell_y=grid.cell_size[1] * stride,
        )

    def check(self, shape: Sequence[int], what: str) -> None:
        if tuple(shape[-2:]) != (self.height, self.width):
            raise ValueError(
                f"{what}: feature map is {tuple(shape[-2:])} (H, W) but the grid and stride give "
                f"({self.height}, {self.width}); pass the grid and stride the map was made with"
            )


@dataclass
class TaskOutput:
    """One class group's raw outputs: heatmap logits (B, C, H, W) and the attribute maps
    (B, R, H, W) with channels offset x/y, z, log l/w/h, sin yaw, cos yaw[, vx, vy]."""

    heatmap: torch.Tensor
    regression: torch.Tensor


@dataclass
class HeadOutput:
    shared: torch.Tensor  # (B, shared_channels, H, W), input of every branch
    tasks: list[TaskOutput]


@dataclass
class TaskTargets:
    heatmap: torch.Tensor  # (B, C, H, W) gaussians in [0, 1], exactly 1 at centre cells
    regression: torch.Tensor  # (B, max_objects, R), NaN where the ground truth has NaN
    indices: torch.Tensor  # (B, max_objects) long, y * W + x of the centre cell
    mask: torch.Tensor  # (B, max_objects) bool, which slots hold an object
    labels: torch.Tensor  # (B, max_objects) long, class index within the task


@dataclass
class HeadTargets:
    tasks: list[TaskTargets]


@dataclass
class HeadLosses:
    """Summed over tasks; ``total = heatmap_weight * heatmap + regression``, where regression
    already carries the code weights and ``reg_weight``."""

    heatmap: torch.Tensor
    regression: torch.Tensor
    total: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("heatmap", "regression", "total")}


def gaussian_radius(size_x: torch.Tensor, size_y: torch.Tensor, min_overlap: float) -> torch.Tensor:
    """CenterNet's radius (in cells) within which a shifted box keeps ``min_overlap`` IoU.

    The smallest root of the three corner cases of CornerNet/CenterNet, as CenterPoint uses it.
    """
    h, w = size_x, size_y
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt((b1**2 - 4 * c1).clamp(min=0))) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt((b2**2 - 16 * c2).clamp(min=0))) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt((b3**2 - 4 * a3 * c3).clamp(min=0))) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4) over sigmoid heatmaps,
    normalised by the number of centre cells (at least one)."""
    pred = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).to(pred.dtype)
    neg = 1.0 - pos
    pos_loss = torch.log(pred) * (1 - pred) ** 2 * pos
    neg_loss = torch.log(1 - pred) * pred**2 * (1 - target) ** 4 * neg
    return -(pos_loss.sum() + neg_loss.sum()) / pos.sum().clamp(min=1.0)


def regression_loss(
    pred: torch.Tensor, targets: TaskTargets, weights: torch.Tensor
) -> torch.Tensor:
    """Weighted L1 at the centre cells: per channel, summed over objects, divided by their
    number; NaN targets (e.g. unknown velocity) are left out."""
    b, r = pred.shape[:2]
    flat = pred.reshape(b, r, -1)
    gathered = torch.gather(flat, 2, targets.indices.unsqueeze(1).expand(b, r, -1))
    gathered = gathered.transpose(1, 2)  # (B, max_objects, R)
    tgt = targets.regression
    valid = targets.mask.unsqueeze(-1) & ~torch.isnan(tgt)
    diff = torch.where(valid, (gathered - torch.nan_to_num(tgt)).abs(), 0.0)
    per_channel = diff.sum(dim=(0, 1)) / (targets.mask.sum() + 1e-4)
    return (per_channel * weights).sum()


def _branch(cin: int, mid: int, cout: int, leak: float = 0.0) -> nn.Sequential:
    """conv-BN-activation-conv. With every hidden unit off around a cell a ReLU branch gives
    its output bias there and passes back no gradient; a ``leak`` (LeakyReLU) still does."""
    act = nn.ReLU(inplace=True) if leak == 0.0 else nn.LeakyReLU(leak, inplace=True)
    return nn.Sequential(
        nn.Conv2d(cin, mid, 3, padding=1, bias=False),
        nn.BatchNorm2d(mid),
        act,
        nn.Conv2d(mid, cout, 3, padding=1, bias=True),
    )


def _run_unpadded(branch: nn.Sequential, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Run a 3x3-conv branch on patches without padding, reproducing the full map's zero
    padding: before each conv after the first, cells outside the map are zeroed."""
    first = True
    for module in branch:
        if isinstance(module, nn.Conv2d):
            if not first:
                crop = (valid.shape[-1] - x.shape[-1]) // 2
                x = x * valid[..., crop : valid.shape[-2] - crop, crop : valid.shape[-1] - crop]
            x = F.conv2d(x, module.weight, module.bias, 1, 0, module.dilation, module.groups)
            first = False
        else:
            x = module(x)
    return x


def _layers(branches: Sequence[nn.Sequential]) -> list[list[nn.Module]]:
    """The branches' modules depth by depth, a resolution-aware BN as its active slot."""
    def plain(m: nn.Module) -> nn.Module:
        return m.active if isinstance(m, ResolutionAwareBatchNorm) else m

    return [[plain(m) for m in mods] for mods in zip(*branches, strict=True)]


def _fusable(branches: Sequence[nn.Sequential]) -> list[list[nn.Module]] | None:
    """The branches' layers (:func:`_layers`) where :func:`_run_fused` computes what the
    branches do one by one: the same layer kinds at every depth, plain convs of one geometry,
    BatchNorm in eval mode; else None."""
    if any(b.training for b in branches) or len({len(b) for b in branches}) != 1:
        return None
    layers = _layers(branches)
    for mods in layers:
        kinds = {type(m) for m in mods}
        if len(kinds) != 1 or kinds.pop() not in (nn.Conv2d, nn.BatchNorm2d, nn.ReLU, nn.LeakyReLU):
            return None
        if isinstance(mods[0], nn.LeakyReLU) and len({m.negative_slope for m in mods}) != 1:
            return None
        if isinstance(mods[0], nn.Conv2d) and (mods[0].groups != 1 or len(
                {(m.kernel_size, m.dilation, m.groups, m.bias is None) for m in mods}) != 1):
            return None
        if isinstance(mods[0], nn.BatchNorm2d) and not all(
                m.affine and m.running_var is not None for m in mods):
            return None
    return layers


def _block_diagonal(weights: Sequence[torch.Tensor]) -> torch.Tensor:
    """(sum out, sum in, k, k) with each branch's conv weight on the diagonal."""
    out = weights[0].new_zeros(sum(w.shape[0] for w in weights), sum(w.shape[1] for w in weights),
                               *weights[0].shape[2:])
    o = i = 0
    for w in weights:
        out[o : o + w.shape[0], i : i + w.shape[1]] = w
        o, i = o + w.shape[0], i + w.shape[1]
    return out


def _run_fused(layers: Sequence[Sequence[nn.Module]], x: torch.Tensor,
               valid: torch.Tensor) -> torch.Tensor:
    """All of a task's attribute branches on patches as one branch: the first convs read the
    same features, so their weights stack along the output channels; later convs each read
    their own branch's channels, so their weights sit on a block diagonal; BatchNorm (eval)
    is a per-channel scale and shift. One conv call per depth instead of one per branch and
    depth: on the patch path the calls, not the arithmetic, were much of the cost (60 small
    convs a frame for 6 tasks; PillarNet's post at 0.615 m went from 18.5 to 12.9 ms here)."""
    first = True
    for mods in layers:
        m0 = mods[0]
        if isinstance(m0, nn.Conv2d):
            if first:
                w = torch.cat([m.weight for m in mods])
            else:
                w = _block_diagonal([m.weight for m in mods])
                crop = (valid.shape[-1] - x.shape[-1]) // 2
                x = x * valid[..., crop : valid.shape[-2] - crop, crop : valid.shape[-1] - crop]
            bias = None if m0.bias is None else torch.cat([m.bias for m in mods])
            x = F.conv2d(x, w, bias, 1, 0, m0.dilation)
            first = False
        elif isinstance(m0, nn.BatchNorm2d):
            scale = torch.cat([m.weight * torch.rsqrt(m.running_var + m.eps) for m in mods])
            shift = torch.cat([m.bias for m in mods]) - torch.cat(
                [m.running_mean for m in mods]) * scale
            x = torch.addcmul(shift[:, None, None], x, scale[:, None, None])
        elif isinstance(m0, nn.LeakyReLU):
            x = F.leaky_relu(x, m0.negative_slope)
        else:
            x = F.relu(x)
    return x


class CenterHead(nn.Module):
    """CenterPoint head: shared 3x3 conv-BN-ReLU, then per class group a heatmap branch and
    attribute branches (offset, z, log size, sin/cos yaw, velocity), each conv-BN-ReLU-conv."""

    def __init__(self, config: CenterHeadConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.shared = nn.Sequential(
            nn.Conv2d(c.in_channels, c.shared_channels, 3, padding=1, bias=False),
            nn.BatchNorm2d(c.shared_channels),
            nn.ReLU(inplace=True),
        )
        self.heatmap_heads = nn.ModuleList(
            _branch(c.shared_channels, c.head_channels, len(t)) for t in c.tasks
        )
        self.attribute_heads = nn.ModuleList(
            nn.ModuleDict(
                {name: _branch(c.shared_channels, c.head_channels, ch, c.attribute_leak)
                 for name, ch in c.attributes}
            )
            for _ in c.tasks
        )
        self._init_weights()

    def _init_weights(self) -> None:
        for head in self.heatmap_heads:
            nn.init.constant_(head[-1].bias, self.config.heatmap_bias)
        for heads in self.attribute_heads:
            for module in heads.modules():
                if isinstance(module, nn.Conv2d):
                    nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
                    if module.bias is not None:
                        nn.init.zeros_(module.bias)

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.config.class_names

    @property
    def patch_radius(self) -> int:
        """L: 3x3 convs from the shared features to an attribute output; patches are 2L+1."""
        return sum(isinstance(m, nn.Conv2d) for m in next(iter(self.attribute_heads[0].values())))

    def labels_from_names(self, names: Sequence[str]) -> np.ndarray:
        """Class indices into :attr:`class_names`; -1 for names the head does not detect."""
        index = {n: i for i, n in enumerate(self.class_names)}
        return np.array([index.get(n, -1) for n in names], dtype=np.int64)

    # ----- forward ---------------------------------------------------------------------------

    def forward_shared(self, features: torch.Tensor) -> torch.Tensor:
        if features.ndim != 4 or features.shape[1] != self.config.in_channels:
            raise ValueError(
                f"CenterHead: expected features (B, {self.config.in_channels}, H, W), "
                f"got {tuple(features.shape)}"
            )
        return self.shared(features)

    def forward_heatmaps(self, shared: torch.Tensor) -> list[torch.Tensor]:
        return [head(shared) for head in self.heatmap_heads]

    def forward_attributes(self, shared: torch.Tensor) -> list[torch.Tensor]:
        return [
            torch.cat([h(shared) for h in heads.values()], dim=1) for heads in self.attribute_heads
        ]

    def forward(self, features: torch.Tensor) -> HeadOutput:
        shared = self.forward_shared(features)
        heatmaps = self.forward_heatmaps(shared)
        attributes = self.forward_attributes(shared)
        return HeadOutput(
            shared, [TaskOutput(h, a) for h, a in zip(heatmaps, attributes, strict=True)]
        )

    def attributes_at(self, shared: torch.Tensor, task: int, peaks: torch.Tensor) -> torch.Tensor:
        """(P, R) attribute outputs of ``task`` at P peak cells ``peaks`` (P, 3) = (b, y, x).

        Gathers a (2L+1)^2 patch of the shared features around each peak and convolves it
        without padding. Equal to ``forward_attributes(shared)[task][b, :, y, x]`` in eval mode
        (in train mode BatchNorm would use the patches' statistics instead of the map's).
        """
        if peaks.ndim != 2 or peaks.shape[1] != 3:
            raise ValueError(
                f"attributes_at: peaks must be (P, 3) as (b, y, x), got {tuple(peaks.shape)}"
            )
        heads = self.attribute_heads[task]
        if peaks.shape[0] == 0:
            return shared.new_zeros(0, self.config.num_reg_channels)
        radius = self.patch_radius
        _, _, h, w = shared.shape
        offsets = torch.arange(-radius, radius + 1, device=shared.device)
        b, y, x = peaks.long().unbind(dim=1)
        ys = y[:, None, None] + offsets[None, :, None]  # (P, K, 1)
        xs = x[:, None, None] + offsets[None, None, :]  # (P, 1, K)
        padded = F.pad(shared, (radius, radius, radius, radius))
        patches = padded[b[:, None, None], :, ys + radius, xs + radius].permute(0, 3, 1, 2)
        valid = ((ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)).unsqueeze(1).to(shared.dtype)
        branches = list(heads.values())
        layers = _fusable(branches)
        if layers is not None:
            return _run_fused(layers, patches, valid).flatten(1)
        outs = [_run_unpadded(branch, patches, valid) for branch in branches]
        return torch.cat(outs, dim=1).flatten(1)

    # ----- targets and losses ----------------------------------------------------------------

    def targets(
        self,
        gt_boxes: Sequence[np.ndarray | torch.Tensor],
        gt_labels: Sequence[np.ndarray | torch.Tensor],
        grid: GridSpec,
        stride: int,
        device: torch.device | str | None = None,
    ) -> HeadTargets:
        """Training targets for a batch: per sample, boxes (M, 9) and labels (M,) indexing
        :attr:`class_names` (-1 = ignore). Boxes whose centre falls outside the grid, or with a
        non-positive size, are skipped; past ``max_objects`` per task, later boxes are dropped."""
        if len(gt_boxes) != len(gt_labels):
            raise ValueError(
                f"targets: {len(gt_boxes)} box arrays but {len(gt_labels)} label arrays"
            )
        geo = BevGeometry.from_grid(grid, stride)
        dev = torch.device(device) if device is not None else self._device()
        samples = [
            self._sample_targets(*self._as_gt(b, lab, i, dev), geo)
            for i, (b, lab) in enumerate(zip(gt_boxes, gt_labels, strict=True))
        ]
        tasks = []
        for t in range(len(self.config.tasks)):
            parts = [s[t] for s in samples]
            tasks.append(TaskTargets(*(torch.stack(p, 0) for p in zip(*parts, strict=True))))
        return HeadTargets(tasks)

    def _device(self) -> torch.device:
        return next(self.parameters()).device

    def _as_gt(
        self,
        boxes: np.ndarray | torch.Tensor,
        labels: np.ndarray | torch.Tensor,
        i: int,
        device: torch.device,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b = torch.as_tensor(boxes, dtype=torch.float32, device=device)
        lab = torch.as_tensor(labels, dtype=torch.long, device=device)
        if b.ndim != 2 or b.shape[1] != 9:
            raise ValueError(f"targets: sample {i} boxes must be (M, 9), got {tuple(b.shape)}")
        if lab.shape != (b.shape[0],):
            raise ValueError(
                f"targets: sample {i} has {len(b)} boxes but labels {tuple(lab.shape)}"
            )
        if lab.numel() and int(lab.max()) >= len(self.class_names):
            raise ValueError(
                f"targets: sample {i} has label {int(lab.max())}; the head has "
                f"{len(self.class_names)} classes {self.class_names}"
            )
        return b, lab

    def _sample_targets(
        self, boxes: torch.Tensor, labels: torch.Tensor, geo: BevGeometry
    ) -> list[tuple[torch.Tensor, ...]]:
        c = self.config
        cx = (boxes[:, 0] - geo.xmin) / geo.cell_x
        cy = (boxes[:, 1] - geo.ymin) / geo.cell_y
        ok = (
            (labels >= 0)
            & (cx >= 0)
            & (cx < geo.width)
            & (cy >= 0)
            & (cy < geo.height)
            & (boxes[:, 3] > 0)
            & (boxes[:, 4] > 0)
            & (boxes[:, 5] > 0)
        )
        first = 0
        out = []
        for names in c.tasks:
            in_task = ok & (labels >= first) & (labels < first + len(names))
            idx = torch.nonzero(in_task).flatten()[: c.max_objects]
            out.append(
                self._task_targets(
                    boxes[idx], labels[idx] - first, cx[idx], cy[idx], len(names), geo
                )
            )
            first += len(names)
        return out

    def _task_targets(
        self,
        boxes: torch.Tensor,
        labels: torch.Tensor,
        cx: torch.Tensor,
        cy: torch.Tensor,
        num_classes: int,
        geo: BevGeometry,
    ) -> tuple[torch.Tensor, ...]:
        c, dev, m = self.config, boxes.device, len(boxes)
        heatmap = torch.zeros(num_classes, geo.height, geo.width, device=dev)
        ix, iy = cx.floor().long(), cy.floor().long()
        radius = gaussian_radius(boxes[:, 3] / geo.cell_x, boxes[:, 4] / geo.cell_y, c.min_overlap)
        radius = radius.floor().long().clamp(min=c.min_radius)
        _draw_gaussians(heatmap, labels, iy, ix, radius)
        reg = torch.zeros(c.max_objects, c.num_reg_channels, device=dev)
        cols = [
            cx - ix,
            cy - iy,
            boxes[:, 2],
            boxes[:, 3].log(),
            boxes[:, 4].log(),
            boxes[:, 5].log(),
            torch.sin(boxes[:, 6]),
            torch.cos(boxes[:, 6]),
        ]
        if c.with_velocity:
            cols += [boxes[:, 7], boxes[:, 8]]
        reg[:m] = torch.stack(cols, dim=1)
        indices = torch.zeros(c.max_objects, dtype=torch.long, device=dev)
        indices[:m] = iy * geo.width + ix
        mask = torch.zeros(c.max_objects, dtype=torch.bool, device=dev)
        mask[:m] = True
        task_labels = torch.zeros(c.max_objects, dtype=torch.long, device=dev)
        task_labels[:m] = labels
        return heatmap, reg, indices, mask, task_labels

    def loss(self, output: HeadOutput, targets: HeadTargets) -> HeadLosses:
        c = self.config
        if len(output.tasks) != len(targets.tasks):
            raise ValueError(
                f"loss: {len(output.tasks)} task outputs but {len(targets.tasks)} targets"
            )
        weights = output.shared.new_tensor(c.weights)
        hm_total = output.shared.new_zeros(())
        reg_total = output.shared.new_zeros(())
        for i, (out, tgt) in enumerate(zip(output.tasks, targets.tasks, strict=True)):
            if out.heatmap.shape != tgt.heatmap.shape:
                raise ValueError(
                    f"loss: task {i} heatmap is {tuple(out.heatmap.shape)} but its target is "
                    f"{tuple(tgt.heatmap.shape)}; were targets made with the same grid and stride?"
                )
            hm_total = hm_total + focal_loss(out.heatmap, tgt.heatmap)
            reg_total = reg_total + regression_loss(out.regression, tgt, weights)
        reg_total = reg_total * c.reg_weight
        return HeadLosses(hm_total, reg_total, c.heatmap_weight * hm_total + reg_total)

    # ----- decoding --------------------------------------------------------------------------

    @torch.no_grad()
    def decode(self, output: HeadOutput, grid: GridSpec, stride: int) -> list[Detections]:
        """Detections per batch element from full head outputs."""
        geo = BevGeometry.from_grid(grid, stride)
        geo.check(output.shared.shape, "decode")
        heatmaps = [t.heatmap for t in output.tasks]

        def gather(task: int, peaks: torch.Tensor) -> torch.Tensor:
            reg = output.tasks[task].regression
            return reg[peaks[:, 0], :, peaks[:, 1], peaks[:, 2]]

        return self._decode(heatmaps, gather, geo)

    @torch.no_grad()
    def predict(
        self, features: torch.Tensor, grid: GridSpec, stride: int, sparse_attributes: bool = False
    ) -> list[Detections]:
        """Inference: features -> Detections. With ``sparse_attributes`` the attribute branches
        run only on patches around the top-K heatmap peaks (use in eval mode)."""
        geo = BevGeometry.from_grid(grid, stride)
        geo.check(features.shape, "predict")
        shared = self.forward_shared(features)
        heatmaps = self.forward_heatmaps(shared)
        if sparse_attributes:
            return self._decode(heatmaps, lambda t, p: self.attributes_at(shared, t, p), geo)
        full = self.forward_attributes(shared)
        return self._decode(heatmaps, lambda t, p: full[t][p[:, 0], :, p[:, 1], p[:, 2]], geo)

    def _decode(
        self,
        heatmaps: list[torch.Tensor],
        attributes: Callable[[int, torch.Tensor], torch.Tensor],
        geo: BevGeometry,
    ) -> list[Detections]:
        batch = heatmaps[0].shape[0]
        per_sample: list[list[tuple[torch.Tensor, ...]]] = [[] for _ in range(batch)]
        first = 0
        for t, heatmap in enumerate(heatmaps):
            scores, classes, peaks = _top_peaks(heatmap, self.config.topk)
            # Attributes only for peaks above the score threshold: the rest are dropped anyway,
            # and on the patch path this is where most of the saving comes from.
            passing = scores.reshape(-1) >= self.config.score_threshold
            attrs = scores.new_zeros(passing.numel(), self.config.num_reg_channels)
            if passing.any():
                attrs[passing] = attributes(t, peaks.reshape(-1, 3)[passing]).to(attrs.dtype)
            attrs = attrs.reshape(batch, scores.shape[1], -1)
            for b in range(batch):
                boxes = self._boxes_from_attributes(attrs[b], peaks[b, :, 1], peaks[b, :, 2], geo)
                kept = self._filter_task(boxes, scores[b], classes[b] + first, geo)
                per_sample[b].append(kept)
            first += heatmap.shape[1]
        return [self._to_detections(parts) for parts in per_sample]

    def _boxes_from_attributes(
        self, attrs: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor, geo: BevGeometry
    ) -> torch.Tensor:
        x = (xs + attrs[:, 0]) * geo.cell_x + geo.xmin
        y = (ys + attrs[:, 1]) * geo.cell_y + geo.ymin
        size = attrs[:, 3:6].clamp(max=_MAX_LOG_SIZE).exp()
        yaw = torch.atan2(attrs[:, 6], attrs[:, 7])
        vel = attrs[:, 8:10] if self.config.with_velocity else attrs.new_zeros(len(attrs), 2)
        return torch.cat([x[:, None], y[:, None], attrs[:, 2:3], size, yaw[:, None], vel], dim=1)

    def _filter_task(
        self, boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, geo: BevGeometry
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        zlo, zhi = c.z_range
        keep = (
            (scores >= c.score_threshold)
            & (boxes[:, 0] >= geo.xmin)
            & (boxes[:, 0] <= geo.xmax)
            & (boxes[:, 1] >= geo.ymin)
            & (boxes[:, 1] <= geo.ymax)
            & (boxes[:, 2] >= zlo)
            & (boxes[:, 2] <= zhi)
        )
        boxes, scores, labels = boxes[keep], scores[keep], labels[keep]
        if c.nms == "circle":
            dist = boxes.new_tensor([c.circle_nms_dist[n] for n in self.class_names])[labels]
            order = circle_nms(boxes[:, :2], scores, dist, max_out=c.max_per_task)
        elif c.nms == "rotated":
            order = rotated_nms(boxes, scores, c.rotated_nms_iou, max_out=c.max_per_task)
        else:
            order = scores.argsort(descending=True)[: c.max_per_task]
        return boxes[order], scores[order], labels[order]

    def _to_detections(self, parts: list[tuple[torch.Tensor, ...]]) -> Detections:
        boxes = torch.cat([p[0] for p in parts])
        scores = torch.cat([p[1] for p in parts])
        labels = torch.cat([p[2] for p in parts])
        order = scores.argsort(descending=True)[: self.config.max_detections]
        return Detections(
            boxes[order].float().cpu().numpy(),
            scores[order].float().cpu().numpy(),
            labels[order].long().cpu().numpy(),
            self.class_names,
        )


def _top_peaks(heatmap_logits: torch.Tensor, k: int) -> tuple[torch.Tensor, ...]:
    """Top-k local maxima (3x3) over classes and cells: scores (B, K), classes (B, K) and
    peaks (B, K, 3) as (b, y, x)."""
    b, c, h, w = heatmap_logits.shape
    heat = torch.sigmoid(heatmap_logits)
    local_max = F.max_pool2d(heat, 3, stride=1, padding=1)
    heat = heat * (heat == local_max)
    k = min(k, c * h * w)
    scores, flat = heat.reshape(b, -1).topk(k, dim=1)
    classes = flat // (h * w)
    cell = flat % (h * w)
    batch = torch.arange(b, device=heat.device)[:, None].expand(b, k)
    peaks = torch.stack([batch, cell // w, cell % w], dim=-1)
    return scores, classes, peaks


def _draw_gaussians(
    heatmap: torch.Tensor,
    labels: torch.Tensor,
    iy: torch.Tensor,
    ix: torch.Tensor,
    radius: torch.Tensor,
    chunk_cells: int = 1 << 22,
) -> None:
    """Draw a (2r+1)^2 gaussian (sigma = (2r+1)/6) per object into (C, H, W), keeping the max
    where they overlap, as CenterNet's draw_umich_gaussian; vectorised over objects."""
    if len(labels) == 0:
        return
    _, h, w = heatmap.shape
    rmax = int(radius.max())
    offsets = torch.arange(-rmax, rmax + 1, device=heatmap.device)
    dy, dx = offsets[:, None], offsets[None, :]
    per_object = (2 * rmax + 1) ** 2
    step = max(1, chunk_cells // per_object)
    flat = heatmap.view(-1)
    for s in range(0, len(labels), step):
        r = radius[s : s + step, None, None]
        sigma = (2 * r + 1).to(heatmap.dtype) / 6
        value = torch.exp(-(dx**2 + dy**2).to(heatmap.dtype) / (2 * sigma**2))
        y, x = iy[s : s + step, None, None] + dy, ix[s : s + step, None, None] + dx
        inside = (dy.abs() <= r) & (dx.abs() <= r) & (y >= 0) & (y < h) & (x >= 0) & (x < w)
        inside &= value >= torch.finfo(heatmap.dtype).eps
        index = (labels[s : s + step, None, None] * h + y) * w + x
        flat.scatter_reduce_(0, index[inside], value[inside], reduce="amax")
