"""Many runs: scenario x method x seed, one JSON per run in a folder, finished runs skipped.

A run's JSON holds its metrics, its trace (frames, ego samples; snapshots for pictures only
for the first seed, to keep the folder small), the loop settings and the machine. Methods are
built once (the model is shared) and reset with the run's seed before each run.
"""

from __future__ import annotations

import json
import re
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mural.atomic import atomic_write_json
from mural.closedloop.loop import DEFAULT_LOOP, LoopConfig, run_closed_loop
from mural.closedloop.methods import (
    DEFAULT_SCORE,
    ClosedLoopMethod,
    build_method,
    check_association_score,
    device_factor_for,
    velocity_sigma,
)
from mural.closedloop.scenarios import (
    FIRST_SELECTION_SEED,
    FIRST_TRAINING_SEED,
    build_scenario,
    scenario_sha256,
)
from mural.closedloop.score import ScoreThreshold
from mural.closedloop.tracker import ClassNoise, VelocityNoise

# 2: the planner ignores still tracks beside the ego; 3: and holds vehicles whose speed is
# within their noise; 4: emulated dense and post follow the attribute path that ran, which
# the runtime takes only where its calibration says it pays; 5: a still track centred in the
# corridor stops the ego even where its box reaches behind the bumper; 6: a result due by a
# sweep is delivered before the detector's next job is started on it (older records are run
# again)
RECORD_VERSION = 6


@dataclass
class SimSetup:
    """The detector side of a run: a checkpoint and its latency profile (or none: oracle)."""

    model: Any = None
    latency: Any = None
    timing: str = "emulated"
    device_factor: float = 1.0
    score_threshold: ScoreThreshold = ScoreThreshold(DEFAULT_SCORE)
    checkpoint: str | None = None
    vel_sigma: VelocityNoise | None = None  # m/s: the detector's velocity noise for the tracker
    checkpoint_sha256: str | None = None
    association_score: float | None = None  # tentative boxes for the tracker (None: none)

    def __post_init__(self) -> None:
        self.score_threshold = ScoreThreshold.parse(self.score_threshold)  # a number is one too

    def method(self, spec: str, seed: int = 0) -> ClosedLoopMethod:
        return build_method(spec, self.model, self.latency, timing=self.timing,
                            device_factor=self.device_factor, seed=seed,
                            score_threshold=self.score_threshold, vel_sigma=self.vel_sigma,
                            association_score=self.association_score)

    def describe(self) -> dict[str, Any]:
        return {"checkpoint": self.checkpoint, "checkpoint_sha256": self.checkpoint_sha256,
                "timing": self.timing,
                "device_factor": self.device_factor,
                "score_threshold": self.score_threshold.describe(),
                "detector_vel_sigma": (self.vel_sigma.describe()
                                       if isinstance(self.vel_sigma, ClassNoise) else self.vel_sigma),
                "association_score": self.association_score,
                "latency_device": getattr(self.latency, "device", None)}


def load_sim_setup(checkpoint: str | Path | None, latency_path: str | Path | None,
                   timing: str = "emulated", device_factor: float | None = None,
                   finest_ms: float | None = 250.0,
                   score_threshold: float | str | ScoreThreshold = DEFAULT_SCORE,
                   force_latency: bool = False, vel_sigma: float | str | None = None,
                   association_score: float | None = None) -> SimSetup:
    """The model and latency profile; the device factor is given, or set so that the finest
    resolution's end-to-end p99 takes ``finest_ms`` (emulated timing only). ``vel_sigma`` is
    the detector's velocity noise for the tracker: m/s, ``"measured"`` (the model's mAVE on
    val keyframes, :func:`~mural.closedloop.methods.velocity_sigma`), ``"measured-per-class"``
    (each class's AVE there) or None (the tracker config's). ``score_threshold``: one score
    or per class (:class:`ScoreThreshold`); ``association_score``:
    :attr:`~mural.closedloop.methods.RuntimeMethod.association_score`."""
    score_threshold = ScoreThreshold.parse(score_threshold)
    check_association_score(association_score)
    if checkpoint is None:
        return SimSetup(timing=timing, score_threshold=score_threshold,
                        association_score=association_score)
    import torch

    from mural.anytime.latency import load_latency
    from mural.models.checkpoint import build_from_checkpoint, sha256_file

    torch.set_num_threads(1)  # the model is small; one thread is fastest on shared cores
    model = build_from_checkpoint(checkpoint)
    latency = load_latency(latency_path, model, force=force_latency) if latency_path else None
    factor = 1.0
    if device_factor is not None:
        factor = float(device_factor)
    elif finest_ms is not None and latency is not None and timing == "emulated":
        factor = device_factor_for(latency, finest_ms, model, reference_cloud())
    if vel_sigma in ("measured", "measured-per-class"):
        vel_sigma = velocity_sigma(model, per_class=vel_sigma == "measured-per-class")
    elif isinstance(vel_sigma, str):
        raise ValueError(f"vel_sigma: m/s, 'measured', 'measured-per-class' or None, "
                         f"got {vel_sigma!r}")
    return SimSetup(model, latency, timing, factor, score_threshold, str(checkpoint), vel_sigma,
                    sha256_file(Path(checkpoint)), association_score)


def reference_cloud(scenario: str = "dense_urban", seed: int = 0) -> Any:
    """A typical keyframe (the device factor's, by default): ``scenario`` at ``seed``, the ego
    standing at its start (10 sweeps)."""
    from mural.closedloop.sensing import Sensing
    from mural.closedloop.vehicle import sensor_pose

    sc = build_scenario(scenario, seed)
    sensing = Sensing(sc.world, seed=seed)
    for j in range(10):
        sensing.sweep(0.05 * j, sensor_pose(sc.start))
    return sensing.keyframe().cloud


def run_file(out_dir: str | Path, scenario: str, method: str, seed: int) -> Path:
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", method)
    return Path(out_dir) / "runs" / f"{scenario}__{safe}__{seed:03d}.json"


def load_record(path: Path) -> dict[str, Any] | None:
    """A finished run's record, or None (missing, unreadable, older version)."""
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return rec if isinstance(rec, dict) and rec.get("version") == RECORD_VERSION else None


def run_record(setup: SimSetup, scenario: str, method: ClosedLoopMethod, seed: int,
               config: LoopConfig) -> dict[str, Any]:
    metrics, trace = run_closed_loop(build_scenario(scenario, seed), method, config)
    from mural.eval.deadline import machine_info

    return {"version": RECORD_VERSION, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "scenario_sha256": scenario_sha256(scenario, seed),
            "setup": setup.describe(), "loop": loop_dict(config), "machine": machine_info(),
            "metrics": metrics.to_dict(), "trace": trace.to_dict()}


def loop_dict(config: LoopConfig) -> dict[str, Any]:
    """``config`` as the JSON a run records it in."""
    return json.loads(json.dumps(asdict(config), default=str))


class StaleRunError(ValueError):
    """A finished run in the folder was made with another setup than the one asked for."""


#: The setup fields a detector run's result depends on. An oracle depends on none of them:
#: its boxes are the truth, at its own latency, into the loop's tracker.
DETECTOR_SETUP = ("timing", "score_threshold", "detector_vel_sigma", "checkpoint_sha256",
                   "device_factor", "latency_device", "association_score")


#: Loop settings added after runs were recorded, with the value that reproduces those runs: a
#: record without one is read as having that value (its behaviour then was that value's).
ADDED_LOOP_FIELDS: dict[tuple[str, str], Any] = {("tracker", "yaw_history"): 3,
                                                 # any value: no run before it had weak boxes
                                                 ("tracker", "tentative_gate"): 1.0,
                                                 ("tracker", "tentative_confirms_only"): False,
                                                 ("tracker", "score_noise"): False,
                                                 ("tracker", "score_noise_floor"): 0.1,
                                                 ("tracker", "score_noise_ref"): 0.0,
                                                 ("tracker", "score_noise_velocity"): True,
                                                 ("tracker", "velocity_along_only"): False,
                                                 ("planner", "still_narrowest_yaw"): False,
                                                 ("planner", "stop_hold"): 0.0,
                                                 ("planner", "creep_speed"): 0.0,
                                                 ("planner", "hold_ahead_only"): False}


def _with_added_fields(loop: dict[str, Any]) -> dict[str, Any]:
    loop = {k: dict(v) if isinstance(v, dict) else v for k, v in loop.items()}
    for (group, name), value in ADDED_LOOP_FIELDS.items():
        if isinstance(loop.get(group), dict):
            loop[group].setdefault(name, value)
    return loop


def stale_reason(rec: dict[str, Any], setup: SimSetup, config: LoopConfig, method: str,
                 scenario_digest: str) -> str | None:  # fmt: skip
    """Why a finished run does not answer this setup, loop config and scenario (its
    :func:`scenario_sha256`) (None: it does)."""
    have_digest = rec.get("scenario_sha256")
    if have_digest != scenario_digest:
        return f"scenario_sha256 {have_digest!r}, not {scenario_digest!r} (the scenario changed)"
    have, want = rec.get("setup", {}), setup.describe()
    for key in () if method.startswith("oracle") else DETECTOR_SETUP:
        if have.get(key) != want.get(key):
            return f"{key} {have.get(key)!r}, not {want.get(key)!r}"
    if same_loop(rec.get("loop", {}), config):
        return None
    return "other loop settings (tracker, planner, vehicle)"


def same_loop(recorded: dict[str, Any], config: LoopConfig) -> bool:
    """Whether a run's recorded loop settings are ``config``'s: settings added since it was
    recorded count as the value that reproduces it (:data:`ADDED_LOOP_FIELDS`), and the
    pictures' spacing does not count."""
    loops = [_with_added_fields(recorded), loop_dict(config)]
    for loop in loops:
        loop.pop("snapshot_every", None)
    return loops[0] == loops[1]


def _warn_on_training_seeds(seeds: Sequence[int]) -> None:
    seen = sorted(s for s in seeds if FIRST_TRAINING_SEED <= s < FIRST_SELECTION_SEED)
    if seen:
        which = f"seed {seen[0]}" if len(seen) == 1 else f"seeds {seen[0]}-{seen[-1]}"
        warnings.warn(
            f"{which} in the training drives' range ({FIRST_TRAINING_SEED}-"
            f"{FIRST_SELECTION_SEED - 1}, benchmarks/drive_frames.py): a drive model may have "
            f"trained on these very runs; evaluate on the low seeds, choose settings on "
            f"{FIRST_SELECTION_SEED} on", stacklevel=3)


def run_many(setup: SimSetup, scenarios: Sequence[str], methods: Sequence[str],
             seeds: Sequence[int], out_dir: str | Path, config: LoopConfig = DEFAULT_LOOP,
             progress: bool = True, snapshot_every: int = 8) -> list[dict[str, Any]]:
    """Every (scenario, method, seed); finished runs are read back, not run again. A finished
    run made with another checkpoint, latency profile, loop config or version of its scenario
    raises :class:`StaleRunError` (mixing them would report numbers of no one setup)."""
    for s in scenarios:
        build_scenario(s, 0)  # fail on a bad name before any work
    _warn_on_training_seeds(seeds)
    built = {m: setup.method(m) for m in methods}
    jobs = [(s, m, seed) for s in scenarios for m in methods for seed in seeds]
    records: list[dict[str, Any]] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="closed loop", unit="run")
    first = min(seeds) if seeds else 0
    for s, m, seed in jobs:
        path = run_file(out_dir, s, m, seed)
        rec = load_record(path)
        digest = scenario_sha256(s, seed)
        if rec is not None and (why := stale_reason(rec, setup, config, m, digest)):
            raise StaleRunError(f"{path}: a finished run made with {why}; give another output "
                                "folder, or delete the file to run it again")
        if rec is None:
            cfg = config if seed != first else _with_snapshots(config, snapshot_every)
            rec = run_record(setup, s, built[m], seed, cfg)
            atomic_write_json(path, rec)
        records.append(rec)
        if bar is not None:
            mt = rec["metrics"]
            bar.set_postfix_str(f"{s} {m} seed {seed}: {mt['wall_s']:.0f} s wall")
            bar.update()
    if bar is not None:
        bar.close()
    return records


def _with_snapshots(config: LoopConfig, every: int) -> LoopConfig:
    from dataclasses import replace

    return replace(config, snapshot_every=every)


def read_records(out_dir: str | Path) -> list[dict[str, Any]]:
    """Every finished run under ``out_dir/runs``."""
    recs = [load_record(p) for p in sorted((Path(out_dir) / "runs").glob("*.json"))]
    return [r for r in recs if r is not None]
