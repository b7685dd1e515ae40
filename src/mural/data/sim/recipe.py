"""Scene recipes: a pydantic model of everything a simulated scene draws from, and YAML loading.

A recipe fixes a *distribution* of scenes; the seed picks one scene from it. Named recipes live
in ``mural/recipes/<name>.yaml``. The train/val split comes from seeds, not from different
distributions: ``train`` and ``val`` are the same recipe with different ``first_seed`` (train
uses seeds ``0, 1, ...``, val ``10000, 10001, ...``, demo ``20000, ...``); :func:`recipe_seeds`
returns them.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from mural.types import NUSCENES_CLASSES


class RecipeError(ValueError):
    """A recipe file that cannot be found, parsed or validated."""


class _Strict(BaseModel):
    # extra="forbid" so that a misspelt key fails with its own name instead of being ignored
    model_config = ConfigDict(extra="forbid", frozen=True)


class Range(_Strict):
    """A closed interval [min, max] of non-negative values (speeds in m/s, sizes in m)."""

    min: float = Field(ge=0.0)
    max: float = Field(ge=0.0)

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.max < self.min:
            raise ValueError(f"max ({self.max}) is below min ({self.min})")
        return self


class RoadConfig(_Strict):
    """Cross-section and layout of the road, from the centre line outwards."""

    segment_length: float = Field(200.0, gt=0.0, description="metres of main road (at least)")
    lanes_per_direction: int = Field(2, ge=1, le=4)
    lane_width: float = Field(3.5, gt=0.0)
    bike_lane_width: float = Field(1.5, ge=0.0)
    parking_width: float = Field(2.5, ge=0.0)
    sidewalk_width: float = Field(3.5, gt=0.0)
    intersection: bool = True
    # where along the ego's path the crossing road lies, as a fraction of the ego's travel
    intersection_position: Range = Range(min=0.3, max=0.7)
    cross_road_length: float = Field(120.0, gt=0.0, description="metres of crossing road")


class ClassDensity(_Strict):
    """Expected objects per 100 m of road (main plus crossing road), per detection class."""

    car: float = Field(12.0, ge=0.0)
    truck: float = Field(2.0, ge=0.0)
    bus: float = Field(1.0, ge=0.0)
    trailer: float = Field(0.8, ge=0.0)
    construction_vehicle: float = Field(0.6, ge=0.0)
    pedestrian: float = Field(10.0, ge=0.0)
    motorcycle: float = Field(1.5, ge=0.0)
    bicycle: float = Field(2.0, ge=0.0)
    traffic_cone: float = Field(4.0, ge=0.0)
    barrier: float = Field(4.0, ge=0.0)

    def per_class(self) -> dict[str, float]:
        return {c: float(getattr(self, c)) for c in NUSCENES_CLASSES}


class BehaviourConfig(_Strict):
    """Speeds (m/s) and how objects split between moving and not moving."""

    vehicle_speed: Range = Range(min=5.0, max=14.0)
    cycle_speed: Range = Range(min=2.0, max=6.0)
    pedestrian_speed: Range = Range(min=0.8, max=1.8)
    vehicle_parked_fraction: float = Field(0.4, ge=0.0, le=1.0)
    vehicle_stopped_fraction: float = Field(0.1, ge=0.0, le=1.0)
    cycle_parked_fraction: float = Field(0.3, ge=0.0, le=1.0)
    pedestrian_standing_fraction: float = Field(0.3, ge=0.0, le=1.0)
    pedestrian_crossing_fraction: float = Field(0.2, ge=0.0, le=1.0)
    size_jitter: float = Field(0.08, ge=0.0, le=0.5, description="relative sigma of sizes")

    @model_validator(mode="after")
    def _fractions(self) -> BehaviourConfig:
        pairs = (("vehicle_parked_fraction", "vehicle_stopped_fraction"),
                 ("pedestrian_standing_fraction", "pedestrian_crossing_fraction"))  # fmt: skip
        for a, b in pairs:
            if getattr(self, a) + getattr(self, b) > 1.0:
                raise ValueError(f"{a} + {b} exceed 1 (the rest are the moving ones)")
        return self


class DistractorConfig(_Strict):
    """Static clutter that carries no box: poles, trees, building facades."""

    poles_per_100m: float = Field(6.0, ge=0.0, description="lampposts, sign posts, bollards")
    trees_per_100m: float = Field(4.0, ge=0.0)
    facade_coverage: float = Field(0.6, ge=0.0, le=1.0, description="fraction of kerb with walls")


class SensorConfig(_Strict):
    """A spinning multi-beam LiDAR (defaults: the nuScenes Velodyne HDL-32E)."""

    beams: int = Field(32, ge=1, le=256)
    elevation_min_deg: float = Field(-30.67, ge=-90.0, le=90.0)
    elevation_max_deg: float = Field(10.67, ge=-90.0, le=90.0)
    azimuth_steps: int = Field(1100, ge=8, le=10000)
    rate_hz: float = Field(20.0, gt=0.0)
    max_range: float = Field(70.0, gt=0.0)
    min_range: float = Field(1.0, ge=0.0)
    height: float = Field(1.84, gt=0.0, description="sensor above the road, metres")
    range_noise_sigma: float = Field(0.02, ge=0.0)
    dropout: float = Field(0.05, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _ordered(self) -> SensorConfig:
        if self.elevation_max_deg < self.elevation_min_deg:
            raise ValueError("elevation_max_deg is below elevation_min_deg")
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range")
        return self


class KeyframeConfig(_Strict):
    sweeps_per_keyframe: int = Field(10, ge=1, le=50)
    keyframe_interval: int = Field(10, ge=1, description="sweeps between keyframes")


class EgoConfig(_Strict):
    speed: Range = Range(min=4.0, max=12.0)
    lane: int = Field(0, ge=0, description="0 = innermost lane of the ego's direction")


class Recipe(_Strict):
    name: str = "custom"
    first_seed: int = Field(0, ge=0)
    road: RoadConfig = RoadConfig()
    density: ClassDensity = ClassDensity()
    behaviour: BehaviourConfig = BehaviourConfig()
    distractors: DistractorConfig = DistractorConfig()
    sensor: SensorConfig = SensorConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    ego: EgoConfig = EgoConfig()

    @model_validator(mode="after")
    def _ego_lane_exists(self) -> Recipe:
        if self.ego.lane >= self.road.lanes_per_direction:
            raise ValueError(
                f"ego.lane {self.ego.lane} does not exist: the road has "
                f"{self.road.lanes_per_direction} lanes per direction"
            )
        return self


def recipe_seeds(recipe: Recipe, count: int) -> range:
    """The ``count`` seeds of the recipe's split (train 0.., val 10000.., demo 20000..)."""
    return range(recipe.first_seed, recipe.first_seed + count)


def recipe_names() -> list[str]:
    """Names of the recipes shipped with the package."""
    folder = resources.files("mural") / "recipes"
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def _describe(err: ValidationError, source: str) -> str:
    lines = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "(top level)"
        if e["type"] == "extra_forbidden":
            lines.append(f"  {where}: unknown key")
        else:
            lines.append(f"  {where}: {e['msg']} (got {e.get('input')!r})")
    return f"{source}: invalid recipe\n" + "\n".join(lines)


def recipe_from_dict(data: Any, source: str = "recipe") -> Recipe:
    """Validate a parsed mapping; errors name the source, the dotted key and the value."""
    if not isinstance(data, dict):
        raise RecipeError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    try:
        return Recipe.model_validate(data)
    except ValidationError as err:
        raise RecipeError(_describe(err, source)) from None


def load_recipe(name_or_path: str) -> Recipe:
    """A named recipe (``train``, ``val``, ``demo``) or a YAML file path."""
    path = Path(name_or_path)
    # a file by that name wins; a folder does not (`mural demo --out demo` makes one)
    if path.suffix in (".yaml", ".yml") or path.is_file():
        if not path.is_file():
            raise RecipeError(f"{name_or_path}: no such recipe file")
        text, source = path.read_text(), str(path)
    else:
        res = resources.files("mural") / "recipes" / f"{name_or_path}.yaml"
        if not res.is_file():
            raise RecipeError(
                f"unknown recipe {name_or_path!r}; named recipes: {', '.join(recipe_names())} "
                f"(or give a path to a .yaml file)"
            )
        text, source = res.read_text(), f"recipe {name_or_path!r}"
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise RecipeError(f"{source}: not valid YAML: {err}") from None
    return recipe_from_dict(data if data is not None else {}, source)
