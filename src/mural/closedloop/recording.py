"""Training keyframes from closed-loop drives: the scenarios' situations, on other seeds.

The simulator's ``train`` recipe seldom shows what the hazard scenarios test: a truck
crossing fast out of an alley, half hidden by a parked bus; a car cutting in; a pedestrian
stepping out from behind a van. This module drives a scenario with an oracle (so the ego
moves as a good detector would make it move) and keeps keyframes along the way, annotated
by the simulator's own keyframe code (:func:`~mural.data.sim.scene.make_keyframe`: boxes of
every target in range, points per box, visibility), ready for a frame cache that a training
run adds to its data (``data.extra_caches``).

Closed-loop evaluation uses seeds ``0 .. runs - 1`` and settings are chosen on seeds from
:data:`FIRST_SELECTION_SEED` on; training seeds lie between, from :data:`FIRST_TRAINING_SEED`,
and :func:`record_drive` refuses any other, so a model never trains on a drive it is
evaluated or chosen on. Keyframes are kept densely (``near_every``) while a
hazard is ahead, near the path and hit by the newest sweep (the moments that decide a
collision) and sparsely (``every``) otherwise.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mural.closedloop.loop import ClosedLoop
from mural.closedloop.methods import DetectionJob, JobOutcome, Oracle
from mural.closedloop.runner import RECORD_VERSION
from mural.closedloop.scenarios import (
    FIRST_SELECTION_SEED,
    FIRST_TRAINING_SEED,
    build_scenario,
    scenario_sha256,
)
from mural.data.sim.scene import make_keyframe
from mural.types import Frame

NEAR_AHEAD = (-2.0, 40.0)  # m along the ego's heading where a hazard "decides"
NEAR_SIDE = 20.0  # m either side
MIN_POINTS = 5  # returns of the newest sweep on the hazard, as the oracle counts


class RecordingError(ValueError):
    """Recording parameters that cannot give training data."""


@dataclass
class Recorder(Oracle):
    """A 50 ms oracle that drives the ego and keeps keyframes as training frames."""

    loop: ClosedLoop | None = None
    scene: str = ""
    every: float = 2.0  # s between kept keyframes while no hazard is near
    near_every: float = 0.2  # s between them while one is
    hazard_slots: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    frames: list[Frame] = field(default_factory=list)
    last_kept: float = -np.inf

    def run(self, job: DetectionJob) -> JobOutcome:
        gap = self.near_every if self._hazard_near(job) else self.every
        if job.time - self.last_kept >= gap - 1e-9:
            self._keep(job)
        return super().run(job)

    def _hazard_near(self, job: DetectionJob) -> bool:
        if not len(self.hazard_slots):
            return False
        g = job.gt_boxes[self.hazard_slots]
        seen = job.gt_points[self.hazard_slots] >= MIN_POINTS
        ahead = (g[:, 0] >= NEAR_AHEAD[0]) & (g[:, 0] <= NEAR_AHEAD[1]) & (np.abs(g[:, 1]) <= NEAR_SIDE)
        return bool((seen & ahead).any())

    def _keep(self, job: DetectionJob) -> None:
        assert self.loop is not None
        kf = job.keyframe
        frame = make_keyframe(self.loop.sc.world, self.loop.sensing.lidar, kf.sweeps, kf.scan,
                              self.scene, len(self.frames))  # fmt: skip
        self.frames.append(frame)
        self.last_kept = job.time


def check_training_seed(seed: int) -> None:
    """Refuse a seed outside the training drives' range (the module docstring says why)."""
    if not FIRST_TRAINING_SEED <= seed < FIRST_SELECTION_SEED:
        raise RecordingError(
            f"seed {seed}: closed-loop evaluation uses the low seeds and settings are chosen "
            f"from {FIRST_SELECTION_SEED} on; record training drives at seeds "
            f"{FIRST_TRAINING_SEED} to {FIRST_SELECTION_SEED - 1}"
        )


def record_drive(scenario: str, seed: int, every: float = 2.0,
                 near_every: float = 0.2) -> list[Frame]:  # fmt: skip
    """The keyframes kept along one oracle drive of ``scenario`` at ``seed``."""
    check_training_seed(seed)
    if not (0 < near_every <= every):
        raise RecordingError(f"need 0 < near_every <= every, got {near_every} and {every}")
    sc = build_scenario(scenario, seed)
    rec = Recorder(scene=f"drive_{scenario}_{seed:05d}", every=every, near_every=near_every)
    loop = ClosedLoop(sc, rec)
    rec.loop = loop
    rec.hazard_slots = np.flatnonzero(np.isin(loop.targets, sc.hazards))
    loop.run()
    return rec.frames


def drives_key(scenarios: Sequence[str], seeds: Sequence[int], every: float, near_every: float,
               dense_every: float | None = None) -> dict:  # fmt: skip
    """What identifies a cache of recorded drives: the settings, and the worlds and the planner
    they were driven in. A cache recorded before a scenario or the planner changed has another
    key, so it is recorded again instead of being read back as current (the oracle drives
    with the closed loop's planner, whose changes bump the run records' ``RECORD_VERSION``)."""
    digest = hashlib.sha256()
    for name in scenarios:
        for seed in seeds:
            digest.update(f"{name}:{seed}:{scenario_sha256(name, seed)};".encode())
    key: dict = {"scenarios": list(scenarios), "seeds": list(seeds), "every": every,
                 "near_every": near_every}  # fmt: skip
    if dense_every is not None:
        key["dense_every"] = dense_every
    key["planner_version"] = RECORD_VERSION
    key["scenarios_sha256"] = digest.hexdigest()
    return key


def how_drives_differ(old: dict, new: dict) -> str:
    """Why a cache's key ``old`` is not :func:`drives_key`'s ``new``, in words."""
    derived = ("planner_version", "scenarios_sha256")
    if any(old.get(k) != v for k, v in new.items() if k not in derived):
        return "other settings"
    if old.get("planner_version") != new["planner_version"]:
        return "recorded with another planner version"
    return "recorded in another version of these scenarios"
