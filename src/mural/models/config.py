"""Typed detector configs: one schema for PointPillars, PillarNet and CenterPoint.

Resolution-dependent values (pillar size, grid) are not part of a module's construction:
``resolutions`` lists the pillar sizes a model is built to run at, and the detector switches
between them at run time.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mural.types import NUSCENES_CLASSES, GridSpec

Arch = Literal["pointpillars", "pillarnet", "centerpoint"]

DEFAULT_TASKS: list[list[str]] = [
    ["car"],
    ["truck", "construction_vehicle"],
    ["bus", "trailer"],
    ["barrier"],
    ["motorcycle", "bicycle"],
    ["pedestrian", "traffic_cone"],
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PFEConfig(_Strict):
    """Pillar/voxel feature encoder: per-point MLP widths, then max (pillars) or mean (voxels)."""

    channels: list[int] = Field(default_factory=lambda: [64])


class SparseConfig(_Strict):
    """Sparse ResNet backbone: channels per stage; stages after the first downsample by 2."""

    channels: list[int] = Field(default_factory=lambda: [32, 64, 128, 256])
    blocks_per_stage: int = Field(default=1, ge=1)


class BEVConfig(_Strict):
    layer_nums: list[int] = Field(default_factory=lambda: [3, 5, 5])
    layer_strides: list[int] = Field(default_factory=lambda: [2, 2, 2])
    num_filters: list[int] = Field(default_factory=lambda: [64, 128, 256])
    upsample_factors: list[float] = Field(default_factory=lambda: [0.5, 1.0, 2.0])
    num_upsample_filters: list[int] = Field(default_factory=lambda: [128, 128, 128])


class HeadConfig(_Strict):
    tasks: list[list[str]] = Field(default_factory=lambda: [list(t) for t in DEFAULT_TASKS])
    shared_channels: int = Field(default=64, ge=1)
    head_channels: int = Field(default=64, ge=1)
    score_threshold: float = Field(default=0.1, ge=0.0, le=1.0)
    max_detections: int = Field(default=500, ge=1)
    nms: Literal["circle", "rotated_iou"] = "circle"
    # Regression loss weight per channel (offset 2, z 1, size 3, rot 2, vel 2); None keeps
    # CenterPoint's (1 each, 0.2 for velocity). A training choice kept with the model, as
    # OpenPCDet keeps its LOSS_CONFIG.
    code_weights: list[Annotated[float, Field(ge=0.0)]] | None = Field(
        default=None, min_length=10, max_length=10)
    # Negative slope of the attribute branches' hidden activation (0: ReLU, CenterPoint's).
    # A ReLU branch whose hidden units are all off around an object gives its bias alone
    # and learns nothing from that object (benchmarks/velocity_reading.py counts them).
    attribute_leak: float = Field(default=0.0, ge=0.0, lt=1.0)


class ModelConfig(_Strict):
    """A detector: its architecture, classes, range, resolutions and layer sizes."""

    name: str
    arch: Arch
    class_names: list[str] = Field(default_factory=lambda: list(NUSCENES_CLASSES))
    point_range: tuple[float, float, float, float, float, float]
    pillar_sizes: list[float] = Field(min_length=1, description="trained pillar sizes, metres")
    voxel_height: float | None = Field(default=None, gt=0, description="voxel models only")
    max_points_per_frame: int = Field(default=300_000, ge=1)
    pfe: PFEConfig = PFEConfig()
    sparse: SparseConfig | None = None
    bev: BEVConfig = BEVConfig()
    head: HeadConfig = HeadConfig()

    @field_validator("pillar_sizes")
    @classmethod
    def _positive_sizes(cls, sizes: list[float]) -> list[float]:
        bad = [s for s in sizes if not s > 0]
        if bad:
            raise ValueError(f"pillar sizes must be positive, got {bad}")
        return sorted(sizes)

    @model_validator(mode="after")
    def _consistent(self) -> ModelConfig:
        unknown = {c for t in self.head.tasks for c in t} - set(self.class_names)
        if unknown:
            raise ValueError(f"head.tasks name classes not in class_names: {sorted(unknown)}")
        if self.arch == "centerpoint" and self.voxel_height is None:
            raise ValueError("arch centerpoint needs voxel_height (the voxel size along z)")
        if self.arch != "pointpillars" and self.sparse is None:
            raise ValueError(f"arch {self.arch} needs a sparse backbone config (sparse: ...)")
        for size in self.pillar_sizes:
            self.grid_for(size)  # raises GridError naming the size
        return self

    @property
    def total_stride(self) -> int:
        """Every grid side must be a multiple of this (sparse stride x BEV input stride)."""
        sparse = 2 ** (len(self.sparse.channels) - 1) if self.sparse else 1
        bev = 1
        for s in self.bev.layer_strides:
            bev *= s
        return sparse * bev

    def grid_for(self, pillar_size: float) -> GridSpec:
        if self.arch == "centerpoint":
            assert self.voxel_height is not None
            grid = GridSpec(self.point_range, (pillar_size, pillar_size, self.voxel_height))
            grid.check_stride(self.total_stride)
            return grid
        return GridSpec.pillars(self.point_range, pillar_size, stride=self.total_stride)
