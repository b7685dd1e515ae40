"""Checkpoints: weights in safetensors, config and metadata in a JSON file beside them.

``NAME.safetensors`` holds the state dict; ``NAME.json`` holds the schema version, the full
model config, the architecture, class names, resolutions (pillar size, grid, trained or
synthesized, in BatchNorm slot order), whether BatchNorm is resolution-aware (one slot per
resolution; see :mod:`mural.models.norm`), the training step, versions, the creation time and the sha256 of the weights
file. Nothing is ever unpickled: weights load with ``safetensors.torch.load_file`` and any
other state (optimizer, RNG) is stored as a *tree* (:func:`save_tree`): its tensors in a
safetensors file and everything else in JSON.

Writes are atomic (temporary file, then rename). The weights file is written before its JSON,
and the JSON carries the weights' hash, so a pair left half-updated by a crash is detected.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import safetensors.torch
import torch
from torch import nn

import mural
from mural.atomic import atomic_write, atomic_write_json
from mural.config import ConfigError, parse_config
from mural.models.config import ModelConfig
from mural.models.multires import ResolutionError, make_multires, resolutions_of
from mural.models.norm import is_resolution_aware, num_slots
from mural.types import GridError, Resolution

SCHEMA_VERSION = 1
WEIGHTS_SUFFIX = ".safetensors"
META_SUFFIX = ".json"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the model asked for."""


@dataclass(frozen=True)
class ResolutionMeta:
    pillar_size: float
    grid: list[int]  # nx, ny, nz
    synthesized: bool = False


@dataclass
class CheckpointMeta:
    schema_version: int
    arch: str
    class_names: list[str]
    model_config: dict[str, Any]
    resolutions: list[ResolutionMeta]
    step: int
    mural_version: str
    torch_version: str
    created: str
    weights_sha256: str
    # absent in files written before resolution-aware BN existed: those are plain BN
    resolution_aware_bn: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def pillar_sizes(self) -> list[float]:
        return [r.pillar_size for r in self.resolutions]


# ----------------------------------------------------------------------------- paths, hashes


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, metadata) paths for ``NAME``, ``NAME.safetensors`` or ``NAME.json``."""
    path = Path(path)
    if path.suffix in (WEIGHTS_SUFFIX, META_SUFFIX):
        path = path.with_suffix("")
    return path.with_name(path.name + WEIGHTS_SUFFIX), path.with_name(path.name + META_SUFFIX)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _save_tensors(path: Path, tensors: Mapping[str, torch.Tensor]) -> str:
    """Write tensors atomically; return the file's sha256."""
    # safetensors refuses shared or strided storage: give it contiguous CPU copies
    plain = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    atomic_write(path, lambda tmp: safetensors.torch.save_file(plain, str(tmp)))
    return sha256_file(path)


def _load_tensors(path: Path, expected_sha256: str | None) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file not found")
    if expected_sha256 is not None:
        actual = sha256_file(path)
        if actual != expected_sha256:
            raise CheckpointError(
                f"{path}: sha256 {actual[:12]}... does not match {expected_sha256[:12]}... "
                "recorded in its JSON; the file is corrupted or belongs to another checkpoint"
            )
    try:
        return safetensors.torch.load_file(str(path))
    except Exception as err:  # safetensors raises its own SafetensorError, not an OSError
        raise CheckpointError(f"{path}: not a readable safetensors file ({err})") from None


def _read_json(path: Path, what: str) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"{path}: {what} JSON not found (it must sit beside the weights)")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise CheckpointError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise CheckpointError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


# ----------------------------------------------------------------------------- model weights


def _model_config(model: nn.Module) -> ModelConfig:
    config = getattr(model, "config", None)
    if not isinstance(config, ModelConfig):
        raise CheckpointError(
            f"save_checkpoint: {type(model).__name__} has no ModelConfig in .config"
        )
    return config


def default_resolutions(config: ModelConfig) -> list[ResolutionMeta]:
    """Every pillar size of the config, marked trained."""
    return [
        ResolutionMeta(float(s), list(config.grid_for(s).shape), False) for s in config.pillar_sizes
    ]


def resolution_meta(res: Resolution) -> ResolutionMeta:
    return ResolutionMeta(res.pillar_size, list(res.grid.shape), res.synthesized)


def resolutions_from_meta(
    config: ModelConfig, metas: Sequence[ResolutionMeta], source: str
) -> list[Resolution]:
    """The slot table recorded in a checkpoint, each grid checked against the config."""
    table = []
    for r in metas:
        try:
            grid = config.grid_for(r.pillar_size)
        except GridError as err:
            raise CheckpointError(f"{source}: resolution {r.pillar_size:g} m: {err}") from None
        if list(grid.shape) != list(r.grid):
            raise CheckpointError(
                f"{source}: resolution {r.pillar_size:g} m records grid {r.grid}, but the "
                f"model's range gives {list(grid.shape)}"
            )
        table.append(Resolution(grid, bool(r.synthesized)))
    return table


def _slot_metas(model: nn.Module, given: Sequence[ResolutionMeta] | None) -> list[ResolutionMeta]:
    """The resolutions to record: ``given``, or the model's slot table, checked against its
    BatchNorm slots."""
    metas = list(given) if given is not None else [resolution_meta(r) for r in resolutions_of(model)]
    slots = num_slots(model)
    if slots and slots != len(metas):
        raise CheckpointError(
            f"save_checkpoint: the model's BatchNorms hold {slots} resolution slots, but "
            f"{len(metas)} resolutions are recorded ({[r.pillar_size for r in metas]})"
        )
    return metas


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    extra_meta: Mapping[str, Any] | None = None,
    *,
    step: int = 0,
    resolutions: Sequence[ResolutionMeta] | None = None,
) -> CheckpointMeta:
    """Write ``model``'s weights and metadata; ``path`` is ``NAME`` or ``NAME.safetensors``.

    ``resolutions`` default to the model's slot table (``model.resolutions``, see
    :mod:`mural.models.multires`), else the config's pillar sizes, all trained.
    """
    config = _model_config(model)
    metas = _slot_metas(model, resolutions)
    weights, meta_path = checkpoint_paths(path)
    digest = _save_tensors(weights, model.state_dict())
    meta = CheckpointMeta(
        schema_version=SCHEMA_VERSION,
        arch=config.arch,
        class_names=list(config.class_names),
        model_config=config.model_dump(mode="json"),
        resolutions=metas,
        step=int(step),
        mural_version=mural.__version__,
        torch_version=torch.__version__,
        created=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        weights_sha256=digest,
        resolution_aware_bn=is_resolution_aware(model),
        extra=dict(extra_meta or {}),
    )
    atomic_write_json(meta_path, meta.to_json())
    return meta


def _parse_meta(data: dict[str, Any], source: Path) -> CheckpointMeta:
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise CheckpointError(
            f"{source}: checkpoint schema version {version!r}; this mural reads {SCHEMA_VERSION}"
        )
    try:
        optional = ("extra", "resolution_aware_bn")
        fields = {k: data[k] for k in CheckpointMeta.__dataclass_fields__ if k not in optional}
        fields["resolutions"] = [ResolutionMeta(**r) for r in data["resolutions"]]
    except KeyError as err:
        raise CheckpointError(f"{source}: checkpoint metadata lacks the field {err}") from None
    except TypeError as err:
        raise CheckpointError(f"{source}: bad resolutions entry ({err})") from None
    aware = data.get("resolution_aware_bn", False)
    if not isinstance(aware, bool):
        raise CheckpointError(f"{source}: resolution_aware_bn must be true or false, got {aware!r}")
    return CheckpointMeta(**fields, resolution_aware_bn=aware, extra=dict(data.get("extra", {})))


def load_meta(path: str | Path) -> CheckpointMeta:
    """Only the metadata of a checkpoint (no weights read)."""
    _, meta_path = checkpoint_paths(path)
    return _parse_meta(_read_json(meta_path, "checkpoint metadata"), meta_path)


def load_checkpoint(path: str | Path) -> tuple[ModelConfig, dict[str, torch.Tensor], CheckpointMeta]:
    """(model config, state dict, metadata); checks the schema and the weights' hash."""
    weights, meta_path = checkpoint_paths(path)
    if not weights.is_file():
        raise CheckpointError(f"{weights}: weights file not found")
    meta = load_meta(path)
    try:
        config = parse_config(meta.model_config, ModelConfig, f"{meta_path}: model_config")
    except ConfigError as err:
        raise CheckpointError(str(err)) from None
    state = _load_tensors(weights, meta.weights_sha256)
    return config, state, meta


def load_state_strict(model: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """``model.load_state_dict(state)`` with messages that name the first bad keys."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys (first: {', '.join(missing[:5])})")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys (first: {', '.join(unexpected[:5])})")
    shapes = [
        f"{k} {tuple(state[k].shape)} vs model {tuple(v.shape)}"
        for k, v in own.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    ]
    if shapes:
        problems.append(f"{len(shapes)} shape mismatches (first: {'; '.join(shapes[:3])})")
    if problems:
        raise CheckpointError(f"{source}: weights do not fit the model: " + "; ".join(problems))
    model.load_state_dict(dict(state), strict=True)


def build_from_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> nn.Module:
    """A Detector with the checkpoint's config, resolution slots and weights, in eval mode on
    ``device``, set to its first (finest trained) resolution.

    A checkpoint with resolution-aware BatchNorm gets its norms converted before loading (the
    state dict keys hold the slot index) and ``model.resolutions`` lists its slots, trained and
    synthesized.
    """
    from mural.models.detector import Detector  # the detector imports the heavy model code

    config, state, meta = load_checkpoint(path)
    source = str(checkpoint_paths(path)[1])
    model = Detector(config)
    table = resolutions_from_meta(config, meta.resolutions, source)
    try:
        make_multires(model, table, resolution_aware_bn=meta.resolution_aware_bn)
    except (ResolutionError, GridError) as err:
        raise CheckpointError(f"{source}: {err}") from None
    load_state_strict(model, state, str(checkpoint_paths(path)[0]))
    return model.to(device).eval()


def check_slots(meta: CheckpointMeta, model: nn.Module, source: str = "checkpoint") -> None:
    """Refuse a checkpoint whose resolution slots (pillar size, trained or synthesized, order)
    or BatchNorm kind differ from ``model``'s."""
    def names(rs: Sequence[ResolutionMeta]) -> list[str]:
        return [f"{r.pillar_size:.6g}" + ("*" if r.synthesized else "") for r in rs]

    own = [resolution_meta(r) for r in resolutions_of(model)]
    if names(own) != names(meta.resolutions):
        raise CheckpointError(
            f"{source} holds resolution slots {names(meta.resolutions)}, the model "
            f"{names(own)} (* = synthesized)"
        )
    aware = is_resolution_aware(model)
    if aware != meta.resolution_aware_bn:
        kind = {True: "resolution-aware", False: "shared (plain)"}
        raise CheckpointError(
            f"{source} has {kind[meta.resolution_aware_bn]} BatchNorm, the model {kind[aware]}"
        )


def check_compatible(meta: CheckpointMeta, model_config: ModelConfig, source: str = "checkpoint") -> None:
    """Refuse a checkpoint made for another architecture, class list or resolution list."""
    if meta.arch != model_config.arch:
        raise CheckpointError(
            f"{source} was trained for arch {meta.arch}, the config says {model_config.arch}"
        )
    if list(meta.class_names) != list(model_config.class_names):
        raise CheckpointError(
            f"{source} was trained for classes {meta.class_names}, "
            f"the config says {list(model_config.class_names)}"
        )
    trained = sorted(round(r.pillar_size, 6) for r in meta.resolutions if not r.synthesized)
    wanted = sorted(round(s, 6) for s in model_config.pillar_sizes)
    if trained != wanted:
        raise CheckpointError(
            f"{source} was trained for pillar sizes {trained}, the config says {wanted}"
        )
    ckpt_range = list(meta.model_config.get("point_range", []))
    if ckpt_range and [float(v) for v in ckpt_range] != [float(v) for v in model_config.point_range]:
        raise CheckpointError(
            f"{source} was trained for point range {ckpt_range}, "
            f"the config says {list(model_config.point_range)}"
        )


# ----------------------------------------------------------------------------- trees


def _encode(obj: Any, tensors: dict[str, torch.Tensor], where: str) -> Any:
    if isinstance(obj, torch.Tensor):
        key = f"t{len(tensors)}"
        tensors[key] = obj
        return {"$tensor": key}
    if isinstance(obj, bool | int | float | str) or obj is None:
        return obj
    if isinstance(obj, tuple):
        return {"$tuple": [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, tensors, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        if all(isinstance(k, str) and not k.startswith("$") for k in obj):
            return {k: _encode(v, tensors, f"{where}.{k}") for k, v in obj.items()}
        # non-string keys (an optimizer's per-parameter state is keyed by int)
        return {
            "$items": [
                [_encode(k, tensors, where), _encode(v, tensors, f"{where}[{k!r}]")]
                for k, v in obj.items()
            ]
        }
    raise TypeError(f"save_tree: cannot store {type(obj).__name__} at {where}")


def _decode(obj: Any, tensors: Mapping[str, torch.Tensor], source: Path) -> Any:
    if isinstance(obj, list):
        return [_decode(v, tensors, source) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "$tensor" in obj:
        key = obj["$tensor"]
        if key not in tensors:
            raise CheckpointError(f"{source}: refers to tensor {key!r}, absent from its tensors")
        return tensors[key]
    if "$tuple" in obj:
        return tuple(_decode(v, tensors, source) for v in obj["$tuple"])
    if "$items" in obj:
        return {_decode(k, tensors, source): _decode(v, tensors, source) for k, v in obj["$items"]}
    return {k: _decode(v, tensors, source) for k, v in obj.items()}


def save_tree(path: str | Path, tree: Any) -> None:
    """Store nested dicts/lists/tuples of tensors and JSON values (e.g. an optimizer's
    state dict) as ``NAME.safetensors`` (tensors) + ``NAME.json`` (the rest)."""
    weights, meta_path = checkpoint_paths(path)
    tensors: dict[str, torch.Tensor] = {}
    skeleton = _encode(tree, tensors, "tree")
    digest = _save_tensors(weights, tensors)
    atomic_write_json(
        meta_path, {"schema_version": SCHEMA_VERSION, "tensors_sha256": digest, "tree": skeleton}
    )


def load_tree(path: str | Path) -> Any:
    """The tree written by :func:`save_tree`."""
    weights, meta_path = checkpoint_paths(path)
    data = _read_json(meta_path, "state")
    if data.get("schema_version") != SCHEMA_VERSION or "tree" not in data:
        raise CheckpointError(f"{meta_path}: not a mural state file of schema {SCHEMA_VERSION}")
    tensors = _load_tensors(weights, data.get("tensors_sha256"))
    return _decode(data["tree"], tensors, meta_path)
