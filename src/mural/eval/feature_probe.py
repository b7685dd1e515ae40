"""Do a detector's feature maps carry an object's motion where its head reads none?

``velocity_reading`` found the drive models reading pedestrians' velocity at a few percent of
the truth. Either the features lack it (the encoder and BEV backbone never picked the motion
out of the sweeps' time lags) or the head does not read it (the features hold it; the
velocity branch does not use it). A linear probe tells the two apart: sample the maps at each
annotated object's centre cell, where a CenterPoint head reads its attributes; fit a ridge
regression from them to the true velocity on one set of frames; read the fitted probe on other
frames. A probe that reads far better than the head there says the head is the limit.

Layers sampled (``LAYERS``):

- ``encoder``: the BEV map the pillar (or sparse) encoder makes, a square patch of its cells
  around the centre: a pedestrian's 0.45 s of merged sweeps spans a few of them;
- ``backbone``: the BEV backbone's output at the centre cell, the head's input;
- ``shared``: the head's shared conv at the centre cell, the input of every branch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mural.eval.velocity import DIRECTIONS, read_share
from mural.models.detector import Detector
from mural.types import Frame

LAYERS = ("encoder", "backbone", "shared")
#: Ridge penalties tried; the one kept is chosen on the fitting samples alone (leave-one-out).
ALPHAS = tuple(float(a) for a in np.logspace(-1, 4, 11))


@dataclass(frozen=True)
class CentreSamples:
    """One class's annotated objects: true velocity, the head's own reading at the centre
    cell, and each layer's features there (rows aligned)."""

    truth: np.ndarray  # (n, 2) vx, vy in m/s, sensor frame
    head: np.ndarray  # (n, 2) the head's velocity at the centre cell
    features: dict[str, np.ndarray]  # layer -> (n, d)

    def __len__(self) -> int:
        return len(self.truth)

    @staticmethod
    def join(parts: Sequence[CentreSamples]) -> CentreSamples:
        if not parts:
            raise ValueError("no samples to join")
        return CentreSamples(
            np.concatenate([p.truth for p in parts]), np.concatenate([p.head for p in parts]),
            {k: np.concatenate([p.features[k] for p in parts]) for k in parts[0].features})


def velocity_task(model: Detector, class_name: str) -> int:
    """The head task that holds ``class_name`` and reads velocity; ValueError naming the
    model's classes if none does."""
    head = model.head
    for i, (task, branches) in enumerate(zip(head.config.tasks, head.attribute_heads, strict=True)):
        if class_name in task:
            if "vel" not in branches:
                raise ValueError(f"the head's task {task} reads no velocity")
            return i
    names = sorted(c for t in head.config.tasks for c in t)
    raise ValueError(f"the model has no head task for {class_name!r}; its classes: {', '.join(names)}")


@torch.no_grad()
def centre_samples(model: Detector, frame: Frame, classes: Sequence[str], min_points: int = 5,
                   patch: int = 5) -> dict[str, CentreSamples]:
    """Per class, ``frame``'s objects with at least ``min_points`` LiDAR points and a finite
    velocity, sampled at their centre cells, the model at its current resolution (one forward
    pass for all classes). Objects whose centre lies off the grid are left out, as the head's
    targets leave them."""
    tasks = {c: velocity_task(model, c) for c in classes}
    encoded = model.run_sparse(model.run_pfe([torch.as_tensor(frame.cloud.points)]))
    backbone = model.bev(encoded)
    out = model.head(backbone)
    names = np.asarray(frame.boxes.names)
    seen = np.isfinite(frame.boxes.data[:, 7:9]).all(1)
    if len(frame.num_lidar_pts) == len(seen):  # a source without point counts: all count
        seen &= frame.num_lidar_pts >= min_points
    width = backbone.shape[-1]
    result = {}
    for c, task in tasks.items():
        boxes = frame.boxes.data[seen & (names == c)]
        labels = model.head.labels_from_names([c] * len(boxes))
        targets = model.head.targets([boxes], [labels], model.grid, model.output_stride).tasks[task]
        mask = targets.mask[0]
        cells = targets.indices[0][mask]
        ys, xs = cells // width, cells % width
        result[c] = CentreSamples(
            targets.regression[0][mask][:, -2:].numpy().astype(np.float64),
            _at(out.tasks[task].regression[0][-2:], ys, xs),
            {"encoder": _patches(encoded[0], ys, xs, encoded.shape[-1] / width, patch),
             "backbone": _at(backbone[0], ys, xs), "shared": _at(out.shared[0], ys, xs)})
    return result


def _at(maps: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor) -> np.ndarray:
    """(n, C) values of the (C, H, W) maps at the cells (ys, xs)."""
    return maps[:, ys, xs].T.numpy().astype(np.float64)


def _patches(encoded: torch.Tensor, ys: torch.Tensor, xs: torch.Tensor, ratio: float,
             patch: int) -> np.ndarray:
    """(n, C * patch**2) patches of the (C, H, W) encoder map around head cells (ys, xs),
    zero beyond its edges; ``ratio``: encoder cells per head cell."""
    half = patch // 2
    padded = F.pad(encoded, (half, half, half, half))
    rows = []
    for y, x in zip(ys.tolist(), xs.tolist(), strict=True):
        cy, cx = int((y + 0.5) * ratio), int((x + 0.5) * ratio)  # the encoder cell at the centre
        rows.append(padded[:, cy:cy + patch, cx:cx + patch].reshape(-1))
    if not rows:
        return np.zeros((0, encoded.shape[0] * patch * patch))
    return torch.stack(rows).numpy().astype(np.float64)


@dataclass(frozen=True)
class ShareReading:
    """The median read share of the moving objects in one direction (None: no such object)."""

    direction: str  # "all", or one of DIRECTIONS
    moving: int
    read_share: float | None  # velocity read along the true one, over the true speed


def read_shares(predicted: np.ndarray, truth: np.ndarray, min_speed: float = 0.5) -> list[ShareReading]:
    """Read shares over all moving objects and per direction of motion, as
    ``mural.eval.velocity`` splits them (``along``: |vx| >= |vy|)."""
    speed = np.hypot(truth[:, 0], truth[:, 1])
    moving = speed >= min_speed
    along = np.abs(truth[:, 0]) >= np.abs(truth[:, 1])
    out = []
    for direction, sel in (("all", moving), (DIRECTIONS[0], moving & along),
                           (DIRECTIONS[1], moving & ~along)):
        share = float(np.median(read_share(predicted[sel], truth[sel]))) if sel.any() else None
        out.append(ShareReading(direction, int(sel.sum()), share))
    return out


@dataclass(frozen=True)
class ProbeReading:
    """A ridge probe from one layer to the velocity: fitted on one set, read on another."""

    layer: str
    alpha: float  # the penalty chosen on the fitting set (leave-one-out)
    fitted: list[ShareReading]  # on the samples it was fitted to
    held_out: list[ShareReading]


def probe_layer(fit: CentreSamples, test: CentreSamples, layer: str,
                alphas: Sequence[float] = ALPHAS) -> ProbeReading:
    """Fit standardised ridge regression (scikit-learn's ``RidgeCV``, penalty by efficient
    leave-one-out on ``fit``) from ``layer``'s features to the velocity; read it on both sets."""
    from sklearn.linear_model import RidgeCV
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    if len(fit) < 2 or not len(test):
        raise ValueError(f"a probe needs 2 or more fitting samples and some to test; got "
                         f"{len(fit)} and {len(test)}")
    model = make_pipeline(StandardScaler(), RidgeCV(alphas=tuple(alphas)))
    model.fit(fit.features[layer], fit.truth)
    return ProbeReading(layer, float(model[-1].alpha_),
                        read_shares(model.predict(fit.features[layer]), fit.truth),
                        read_shares(model.predict(test.features[layer]), test.truth))
