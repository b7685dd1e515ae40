"""Non-maximum suppression in plain torch: circle NMS (CenterPoint) and rotated BEV IoU NMS.

Both are exact greedy NMS (the highest score survives, then everything it suppresses goes,
and so on) computed without a Python loop over boxes: see :func:`greedy_keep`.
"""

from __future__ import annotations

import torch

from mural.ops.boxes import rotated_iou_bev


def greedy_keep(suppresses: torch.Tensor) -> torch.Tensor:
    """Greedy NMS keep mask from a (K, K) bool matrix over boxes sorted by descending score.

    ``suppresses[j, i]`` says box j would suppress box i; only j < i is used. Box i is kept iff
    no kept box before it suppresses it. The fixed-point iteration below reaches exactly that:
    after t rounds the first t boxes are final, and it stops as soon as nothing changes, which
    is after a few rounds (the length of the longest suppression chain), not K.
    """
    k = suppresses.shape[0]
    earlier = torch.ones(k, k, dtype=torch.bool, device=suppresses.device).triu(diagonal=1)
    matrix = suppresses & earlier
    keep = torch.ones(k, dtype=torch.bool, device=suppresses.device)
    for _ in range(k + 1):
        new_keep = ~(matrix & keep.unsqueeze(1)).any(dim=0)
        if torch.equal(new_keep, keep):
            break
        keep = new_keep
    return keep


def _check_scores(scores: torch.Tensor, k: int, name: str) -> None:
    if scores.ndim != 1 or scores.shape[0] != k:
        raise ValueError(f"{name}: expected {k} scores, got shape {tuple(scores.shape)}")


def _finish(order: torch.Tensor, keep: torch.Tensor, max_out: int | None) -> torch.Tensor:
    kept = order[keep]
    return kept if max_out is None else kept[:max_out]


def _same_label(labels: torch.Tensor | None, order: torch.Tensor) -> torch.Tensor | bool:
    if labels is None:
        return True
    sorted_labels = labels[order]
    return sorted_labels.unsqueeze(1) == sorted_labels.unsqueeze(0)


def circle_nms(
    centers: torch.Tensor,
    scores: torch.Tensor,
    min_dist: float | torch.Tensor,
    labels: torch.Tensor | None = None,
    max_out: int | None = None,
) -> torch.Tensor:
    """Indices of the boxes kept by circle NMS, in descending score order.

    A kept box suppresses every lower-scoring box whose BEV centre lies within ``min_dist``
    metres of its own (Euclidean distance; a float, or one threshold per box, where the
    higher-scoring box's threshold applies). With ``labels`` only boxes of the same label
    suppress each other. Note: CenterPoint's own circle_nms compares the *squared* distance
    with its "min_radius" numbers, so its car setting 4 means 2 m here.
    """
    if centers.ndim != 2 or centers.shape[1] < 2:
        raise ValueError(f"circle_nms: expected centres (K, >=2), got {tuple(centers.shape)}")
    k = centers.shape[0]
    _check_scores(scores, k, "circle_nms")
    if k == 0:
        return torch.zeros(0, dtype=torch.long, device=centers.device)
    order = scores.argsort(descending=True)
    xy = centers[order, :2].float()
    dist = torch.cdist(xy, xy)
    thr = torch.as_tensor(min_dist, dtype=dist.dtype, device=dist.device)
    if thr.ndim == 1:
        if thr.shape[0] != k:
            raise ValueError(f"circle_nms: {thr.shape[0]} thresholds for {k} boxes")
        thr = thr[order].unsqueeze(1)
    suppresses = (dist <= thr) & _same_label(labels, order)
    return _finish(order, greedy_keep(suppresses), max_out)


def rotated_nms(
    boxes: torch.Tensor,
    scores: torch.Tensor,
    iou_threshold: float,
    labels: torch.Tensor | None = None,
    max_out: int | None = None,
) -> torch.Tensor:
    """Indices of the boxes kept by NMS on rotated BEV IoU (> ``iou_threshold`` suppresses),
    in descending score order; with ``labels`` only boxes of the same label interact."""
    if boxes.ndim != 2 or boxes.shape[1] < 7:
        raise ValueError(f"rotated_nms: expected boxes (K, >=7), got {tuple(boxes.shape)}")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"rotated_nms: iou_threshold must be in [0, 1], got {iou_threshold}")
    k = boxes.shape[0]
    _check_scores(scores, k, "rotated_nms")
    if k == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = scores.argsort(descending=True)
    sorted_boxes = boxes[order].float()
    suppresses = (rotated_iou_bev(sorted_boxes, sorted_boxes) > iou_threshold) & _same_label(
        labels, order
    )
    return _finish(order, greedy_keep(suppresses), max_out)
