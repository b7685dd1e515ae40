"""The run config: a model, how to train it, and what data to train on, from one YAML file.

.. code-block:: yaml

    model: {...}            # mural.models.config.ModelConfig
    train: {epochs: 20, batch_size: 4, lr: 0.003, resolutions: [0.25, 0.5], augment: {...}}
    data: {recipe: train, seeds: [0, 40], keyframes_per_scene: 20, cache_dir: cache/train}

Unknown keys and wrong types are errors naming the field.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from mural.config import load_config
from mural.data.dataset import AugmentConfig
from mural.models.config import ModelConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TrainConfig(_Strict):
    """Optimisation: AdamW with OpenPCDet's one-cycle schedule (see mural.train.schedule)."""

    epochs: int = Field(default=20, ge=1)
    batch_size: int = Field(default=4, ge=1, description="per process")
    lr: float = Field(default=3e-3, gt=0, description="peak learning rate of the one cycle")
    weight_decay: float = Field(default=0.01, ge=0)
    grad_clip: float = Field(default=10.0, gt=0, description="max gradient norm")
    div_factor: float = Field(default=10.0, gt=0)
    pct_start: float = Field(default=0.4, gt=0, lt=1)
    moms: tuple[float, float] = (0.95, 0.85)
    beta2: float = Field(default=0.99, gt=0, lt=1)
    checkpoint_every: int = Field(default=200, ge=1, description="optimizer steps")
    keep_checkpoints: int = Field(default=2, ge=1)
    seed: int = 0
    num_workers: int = Field(default=0, ge=0)
    augment: AugmentConfig | None = AugmentConfig()
    resolutions: list[float] | None = Field(
        default=None, description="pillar sizes trained together; default: model.pillar_sizes"
    )
    find_unused_parameters: bool = False
    train_only: list[str] | None = Field(
        default=None,
        description="module paths to train (e.g. [head] or [head.attribute_heads]); every "
        "other parameter is frozen and its BatchNorm statistics kept, as a fine-tune of one "
        "part of a model needs; default: train everything",
    )
    init_from: str | None = Field(
        default=None,
        description="a checkpoint of the same architecture and class list whose weights start "
        "this run (fine-tuning): a plain-BatchNorm one has its BatchNorm copied into every "
        "slot of a multi-resolution run; a resolution-aware one must have been trained at "
        "exactly this run's pillar sizes (its synthesized slots are left out)",
    )

    @field_validator("train_only")
    @classmethod
    def _parts(cls, parts: list[str] | None) -> list[str] | None:
        if parts is not None and (not parts or not all(p.strip(".") for p in parts)):
            raise ValueError(f"train_only must name one or more module paths, got {parts}")
        return parts

    @field_validator("resolutions")
    @classmethod
    def _sizes(cls, sizes: list[float] | None) -> list[float] | None:
        if sizes is None:
            return None
        if not sizes:
            raise ValueError("resolutions must list at least one pillar size (or be omitted)")
        bad = [s for s in sizes if not s > 0]
        if bad:
            raise ValueError(f"pillar sizes must be positive, got {bad}")
        if len(set(sizes)) != len(sizes):
            raise ValueError(f"resolutions has a repeated pillar size: {sizes}")
        return sorted(sizes)


class DataConfig(_Strict):
    """Simulated scenes (``recipe`` + ``seeds``) or, with ``path``, a data source on disk."""

    recipe: str = "train"
    seeds: tuple[int, int] = Field(default=(0, 40), description="half-open range [first, stop)")
    keyframes_per_scene: int = Field(default=20, ge=1)
    cache_dir: str | None = Field(
        default=None, description="frame cache folder; default: OUT_DIR/frame_cache"
    )
    path: str | None = Field(default=None, description="nuScenes folder instead of simulation")
    extra_caches: list[str] = Field(
        default_factory=list,
        description="frame cache folders (mural.data.dataset.cache_frames, e.g. recorded "
        "closed-loop drives) whose frames are added to the training data",
    )
    split: str | None = None
    sweeps: int = Field(default=10, ge=1)

    @field_validator("seeds")
    @classmethod
    def _seed_range(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not v[0] < v[1]:
            raise ValueError(f"seeds is a half-open range [first, stop) with first < stop, got {list(v)}")
        return v

    @property
    def seed_range(self) -> range:
        return range(*self.seeds)


class RunConfig(_Strict):
    model: ModelConfig
    train: TrainConfig = TrainConfig()
    data: DataConfig = DataConfig()

    @model_validator(mode="after")
    def _resolutions_fit(self) -> RunConfig:
        for size in self.train.resolutions or []:
            self.model.grid_for(size)  # GridError names the size and the nearest valid ones
        return self

    @property
    def resolutions(self) -> list[float]:
        """The pillar sizes trained: ``train.resolutions`` or else ``model.pillar_sizes``."""
        return list(self.train.resolutions or self.model.pillar_sizes)

    def effective(self) -> RunConfig:
        """This config with ``model.pillar_sizes`` set to the trained sizes, as checkpointed."""
        model = self.model.model_copy(update={"pillar_sizes": self.resolutions})
        return self.model_copy(update={"model": model})


def load_run_config(path: str | Path) -> RunConfig:
    return load_config(path, RunConfig)
