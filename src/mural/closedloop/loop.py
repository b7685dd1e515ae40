"""The closed loop: sim time in small steps, sweeps from the world as it is, detection jobs
whose results arrive only after their latency, a tracker, a planner and the ego's dynamics.

Per step of ``dt`` (10 ms): fire scenario triggers; deliver a job's result to the tracker
once ``start + latency`` has come; every sensor period (50 ms, the 20 Hz LiDAR) cast a sweep
from the ego's pose and, when the detector is idle, start a job on the newest keyframe (the
last ``sweeps`` sweeps merged) with the deadline mapped from the ego's speed, so a detector
of latency L runs every L rounded up to the sensor period; every ``plan_period`` the planner
reads the confirmed tracks predicted to now; the ego integrates its commands; a collision is
any overlap of the ego's footprint with an object's true box (the run ends there). The run
ends at the route's end (completed) or at the scenario's time limit (a stall).

The first job sees a full keyframe: the ``sweeps - 1`` sweeps before t = 0 are cast with the
ego extrapolated backwards along its heading at its start speed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from mural.closedloop.collision import overlapping
from mural.closedloop.methods import ClosedLoopMethod, DetectionJob, JobOutcome
from mural.closedloop.planner import (
    VULNERABLE,
    PlannerConfig,
    SpeedCommand,
    held_still,
    nearest_of_kind,
    plan,
)
from mural.closedloop.route import pure_pursuit
from mural.closedloop.scenarios import Scenario
from mural.closedloop.sensing import (
    Keyframe,
    Sensing,
    boxes_to_ego,
    boxes_to_world,
    boxes_world,
    points_per_object,
    target_index,
)
from mural.closedloop.tracker import Observation, Tracker, TrackerConfig, TrackView
from mural.closedloop.vehicle import (
    DEFAULT_PARAMS,
    VehicleParams,
    VehicleState,
    centre,
    footprint,
    sensor_pose,
    step,
)


@dataclass(frozen=True)
class DeadlineMap:
    """d = base - slope * v (ms, v in m/s), clipped to [floor, base]; the paper's 250 - 12.5 v."""

    base_ms: float = 250.0
    slope_ms: float = 12.5
    floor_ms: float = 50.0

    def __post_init__(self) -> None:
        if not (self.base_ms > 0 and self.floor_ms > 0 and self.slope_ms >= 0):
            raise ValueError(f"DeadlineMap: base and floor must be positive, slope >= 0: {self}")

    def seconds(self, speed: float) -> float:
        ms = self.base_ms - self.slope_ms * max(0.0, speed)
        return max(self.floor_ms, min(self.base_ms, ms)) / 1e3


@dataclass(frozen=True)
class LoopConfig:
    dt: float = 0.01
    plan_period: float = 0.05
    sweeps: int = 10  # per keyframe, as in training
    deadline: DeadlineMap = DeadlineMap()
    fp_match_dist: float = 2.0  # m: a detection this close to a true object's centre is a TP
    roi: tuple[float, float, float] = (-5.0, 30.0, 10.0)  # ego frame: x_min, x_max, |y| max
    tracker: TrackerConfig = TrackerConfig()
    planner: PlannerConfig = PlannerConfig()
    vehicle: VehicleParams = DEFAULT_PARAMS
    snapshot_every: int = 0  # keep points + truth of every N-th frame for pictures (0: none)

    def __post_init__(self) -> None:
        if not (self.dt > 0 and self.plan_period >= self.dt and self.sweeps >= 1):
            raise ValueError("LoopConfig: need dt > 0, plan_period >= dt and sweeps >= 1, "
                             f"got {self}")


DEFAULT_LOOP = LoopConfig()


@dataclass
class FrameRecord:
    """One detection job."""

    t_start: float
    t_done: float
    speed: float
    deadline_ms: float
    latency_ms: float
    resolution: str
    deadline_met: bool
    detections: int  # in the region of interest
    false_positives: int
    boxes: list[list[float]] = field(default_factory=list)  # world x, y, l, w, yaw
    names: list[str] = field(default_factory=list)
    reason: str = ""  # why the method ran this resolution (the runtime's trace line)
    # per scenario hazard (Scenario.hazards' order), for closedloop.anatomy: the newest
    # sweep's returns on it, and its true box (world x, y, l, w, yaw) at the keyframe's time
    hazard_points: list[int] = field(default_factory=list)
    hazard_boxes: list[list[float]] = field(default_factory=list)


@dataclass
class Snapshot:
    """What a picture of one frame needs (world frame)."""

    time: float
    ego: list[float]  # x, y, l, w, yaw
    points: list[list[float]]  # subsampled x, y
    truth: list[list[float]]  # x, y, l, w, yaw
    truth_names: list[str]
    frame: int  # index into the frame records


@dataclass
class RunMetrics:
    scenario: str
    kind: str
    method: str
    seed: int
    completed: bool
    completion_time: float | None  # s to reach the route's end
    collided: bool
    collision_kind: str | None
    collision_time: float | None
    hazard_collision: bool
    collision_hazard: int | None  # which of Scenario.hazards was hit
    hazard_starts: list[float | None]  # when each hazard's manoeuvre began (None: never)
    hazard_triggered: bool  # every hazard started (a run that stalled before it never met it)
    sim_time: float
    frames: int  # detector calls
    mean_latency_ms: float
    deadline_miss_rate: float
    detections: int  # in the region of interest, over the run
    false_positives: int
    fp_rate: float  # false_positives / detections (nan without detections)
    resolution_share: dict[str, float]
    mean_speed: float
    min_speed_after_start: float
    wall_s: float
    detector_wall_s: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in d.items()}


class HazardTrack:
    """How the planner read a hazard's track at one plan step (RunTrace.hazard_tracks)."""

    NONE = "none"  # no confirmed track on it
    STILL = "held still"  # held where it is: walking pace, or a vehicle within its speed noise
    CLEAR = "moving clear"  # extrapolated, but no conflict of its own in the corridor
    CONFLICT = "conflict"  # it stops the ego


@dataclass
class RunTrace:
    frames: list[FrameRecord] = field(default_factory=list)
    ego: list[list[float]] = field(default_factory=list)  # t, x, y, yaw, v (plan rate)
    commands: list[str] = field(default_factory=list)  # planner reason per ego sample
    # per ego sample and scenario hazard: how the planner read the confirmed track on it
    # (HazardTrack: none, held still, moving clear, conflict; for closedloop.anatomy)
    hazard_tracks: list[list[str]] = field(default_factory=list)
    snapshots: list[Snapshot] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"frames": [asdict(f) for f in self.frames], "ego": self.ego,
                "commands": self.commands, "hazard_tracks": self.hazard_tracks,
                "snapshots": [asdict(s) for s in self.snapshots]}


@dataclass
class _Pending:
    done: float
    outcome: JobOutcome
    keyframe: Keyframe
    record: FrameRecord


#: Called after each delivered result has updated the tracker, with the loop, the sim time
#: and the observation: what a diagnostic reads of the tracker's state (it must not change it).
Observer = Callable[["ClosedLoop", float, Observation], None]


class ClosedLoop:
    """One run of one method in one scenario; :meth:`run` returns metrics and a trace."""

    def __init__(self, scenario: Scenario, method: ClosedLoopMethod,
                 config: LoopConfig = DEFAULT_LOOP, observer: Observer | None = None) -> None:
        self.sc, self.method, self.cfg, self.observer = scenario, method, config, observer
        self.sensing = Sensing(scenario.world, sweeps=config.sweeps, seed=scenario.seed)
        self.tracker = Tracker(config.tracker)
        self.targets = target_index(scenario.world)
        self.hazard_rows = [int(np.flatnonzero(self.targets == h)[0]) for h in scenario.hazards]
        self.names = [scenario.world.objects[i].kind for i in self.targets]
        self.ego = scenario.start
        self.trace = RunTrace()
        self.pending: _Pending | None = None
        self.busy_until = -math.inf
        self.detector_wall = 0.0
        self.command = SpeedCommand(0.0, scenario.target_speed, "cruise")
        self.stop_hold: dict[int, float] = {}  # track uid -> until when it stays a conflict
        self.steer = 0.0

    # ----- sensing and detection --------------------------------------------------------

    def _preroll(self) -> None:
        p, s = self.cfg.vehicle, self.ego
        for j in range(self.cfg.sweeps - 1, 0, -1):
            t = -j * self.sensing.period
            back = VehicleState(s.x + s.v * t * math.cos(s.yaw), s.y + s.v * t * math.sin(s.yaw),
                                s.yaw, s.v)
            self.sensing.sweep(t, sensor_pose(back, p))

    def _truth(self, t: float) -> np.ndarray:
        return boxes_world(self.sc.world, t, self.targets)

    def _start_job(self, t: float) -> None:
        kf = self.sensing.keyframe()
        truth = self._truth(kf.time)
        gt_ego = boxes_to_ego(truth, kf.pose)
        counts = points_per_object(kf.scan, len(self.sc.world.objects))[self.targets]
        deadline = self.cfg.deadline.seconds(self.ego.v)
        job = DetectionJob(kf, deadline, gt_ego, self.names, counts)
        w0 = time.perf_counter()
        out = self.method.run(job)
        self.detector_wall += time.perf_counter() - w0
        n_roi, n_fp = self._false_positives(out, gt_ego)
        world = boxes_to_world(out.boxes, kf.pose) if len(out.boxes) else np.zeros((0, 9))
        rec = FrameRecord(t, t + out.latency, self.ego.v, 1e3 * deadline, 1e3 * out.latency,
                          out.resolution, out.deadline_met, n_roi, n_fp,
                          [[round(float(v), 3) for v in b[[0, 1, 3, 4, 6]]] for b in world],
                          list(out.names), out.reason,
                          [int(counts[r]) for r in self.hazard_rows],
                          [[round(float(v), 3) for v in truth[r, [0, 1, 3, 4, 6]]]
                           for r in self.hazard_rows])
        self.pending = _Pending(t + out.latency, out, kf, rec)
        self.busy_until = t + out.latency
        if self.cfg.snapshot_every and len(self.trace.frames) % self.cfg.snapshot_every == 0:
            self._snapshot(kf, truth)

    def _false_positives(self, out: JobOutcome, gt_ego: np.ndarray) -> tuple[int, int]:
        x0, x1, hy = self.cfg.roi
        b = out.boxes
        if not len(b):
            return 0, 0
        roi = (b[:, 0] >= x0) & (b[:, 0] <= x1) & (np.abs(b[:, 1]) <= hy)
        if not roi.any():
            return 0, 0
        if len(gt_ego):
            d = np.hypot(*(b[roi, None, :2] - gt_ego[None, :, :2]).transpose(2, 0, 1))
            matched = (d <= self.cfg.fp_match_dist).any(axis=1)
        else:
            matched = np.zeros(int(roi.sum()), bool)
        return int(roi.sum()), int((~matched).sum())

    def _snapshot(self, kf: Keyframe, truth: np.ndarray) -> None:
        pts = kf.sweeps[-1].points  # the newest sweep, in its own (= the keyframe's) frame
        pts = pts[:: max(1, len(pts) // 3000)]
        rot, off = kf.pose[:2, :2], kf.pose[:2, 3]
        xy = pts[:, :2].astype(np.float64) @ rot.T + off
        self.trace.snapshots.append(Snapshot(
            kf.time, [round(float(v), 3) for v in footprint(self.ego, self.cfg.vehicle)],
            np.round(xy, 2).tolist(), [[round(float(v), 3) for v in b[[0, 1, 3, 4, 6]]] for b in truth],
            list(self.names), len(self.trace.frames)))

    def _deliver(self, t: float) -> None:
        p = self.pending
        if p is None or t < p.done - 1e-9:
            return
        out = p.outcome
        pose = p.keyframe.pose
        obs = Observation(boxes_to_world(out.boxes, pose), list(out.names), out.scores,
                          p.keyframe.time, out.vel_sigma, boxes_to_world(out.tentative, pose),
                          math.atan2(pose[1, 0], pose[0, 0]))
        self.tracker.update(obs)
        self.trace.frames.append(p.record)
        self.pending = None
        if self.observer is not None:
            self.observer(self, t, obs)

    # ----- the loop ---------------------------------------------------------------------

    def _collision(self, t: float) -> int | None:
        truth = self._truth(t)
        hit = overlapping(footprint(self.ego, self.cfg.vehicle), truth[:, [0, 1, 3, 4, 6]])
        return int(self.targets[np.argmax(hit)]) if hit.any() else None

    def run(self) -> tuple[RunMetrics, RunTrace]:
        cfg, sc = self.cfg, self.sc
        wall0 = time.perf_counter()
        self.method.reset(sc.seed)
        self._preroll()
        sweep_every = max(1, round(self.sensing.period / cfg.dt))
        plan_every = max(1, round(cfg.plan_period / cfg.dt))
        completed_at = collision_at = None
        collided = None
        speeds = []
        k, limit = 0, round(sc.time_limit / cfg.dt)
        while k <= limit:
            t = k * cfg.dt
            cx, _ = centre(self.ego, cfg.vehicle)
            sc.update(t, cx)
            # a result due by now is delivered first, so that a detector that finished
            # between two sweeps takes the one of this step (delivered after the check, it
            # waited a whole sweep period: 145 ms jobs ran every 200 ms, not every 150)
            self._deliver(t)
            if k % sweep_every == 0:
                self.sensing.sweep(t, sensor_pose(self.ego, cfg.vehicle))
                if self.pending is None and t >= self.busy_until - 1e-9:
                    self._start_job(t)
            if k % plan_every == 0:
                self._plan(t)
                speeds.append(self.ego.v)
            collided = self._collision(t)
            if collided is not None:
                collision_at = t
                break
            if float(sc.route.frenet(np.array(centre(self.ego, cfg.vehicle)))[0]) >= sc.route.length:
                completed_at = t
                break
            self.ego = step(self.ego, self.command.accel, self.steer, cfg.dt, cfg.vehicle)
            k += 1
        t_end = min(k, limit) * cfg.dt
        return self._metrics(completed_at, collided, collision_at, t_end, speeds,
                             time.perf_counter() - wall0), self.trace

    def _plan(self, t: float) -> None:
        tracks = self.tracker.confirmed(t)
        self.stop_hold = {u: until for u, until in self.stop_hold.items() if until >= t}
        self.command = plan(self.ego, self.sc.route, tracks, self.sc.target_speed,
                            self.cfg.planner, self.cfg.vehicle, frozenset(self.stop_hold))
        if self.cfg.planner.stop_hold > 0:
            for uid in self.command.conflict_uids:
                self.stop_hold[uid] = t + self.cfg.planner.stop_hold
        self.steer = pure_pursuit(self.ego, self.sc.route, self.cfg.vehicle)
        e = self.ego
        self.trace.ego.append([round(t, 3), round(e.x, 3), round(e.y, 3), round(e.yaw, 4),
                               round(e.v, 3)])
        self.trace.commands.append(self.command.reason)
        self.trace.hazard_tracks.append(self._hazard_tracks(t, tracks))

    def _hazard_tracks(self, t: float, tracks: list[TrackView]) -> list[str]:
        """Per hazard: how the planner read the confirmed track nearest its true centre (of
        the same kind of road user, within fp_match_dist), or ``none``."""
        if not self.hazard_rows:
            return []
        truth = boxes_world(self.sc.world, t, np.asarray(self.sc.hazards))  # the hazards only
        out = []
        for r, box in zip(self.hazard_rows, truth, strict=True):
            k = nearest_of_kind([(tr.x, tr.y) for tr in tracks], [tr.name for tr in tracks],
                                box[0], box[1], self.names[r] in VULNERABLE,
                                self.cfg.fp_match_dist)
            if k is None:
                out.append(HazardTrack.NONE)
            elif tracks[k].uid in self.command.stopping_uids:
                out.append(HazardTrack.CONFLICT)
            else:  # the planner's rule for one track depends on that track alone
                still = held_still([tracks[k]], self.sc.route, self.cfg.planner)[0]
                out.append(HazardTrack.STILL if still else HazardTrack.CLEAR)
        return out

    def _metrics(self, completed_at: float | None, collided: int | None,
                 collision_at: float | None, t_end: float, speeds: list[float],
                 wall: float) -> RunMetrics:
        frames = self.trace.frames
        lat = [f.latency_ms for f in frames]
        dets = sum(f.detections for f in frames)
        fps = sum(f.false_positives for f in frames)
        res = [f.resolution for f in frames]
        kind = self.sc.world.objects[collided].kind if collided is not None else None
        start = self.sc.start.v
        settled = speeds[int(1.0 / self.cfg.plan_period):] or [start]  # after the first second
        return RunMetrics(
            scenario=self.sc.name, kind=self.sc.kind, method=self.method.name, seed=self.sc.seed,
            completed=completed_at is not None, completion_time=completed_at,
            collided=collided is not None, collision_kind=kind, collision_time=collision_at,
            hazard_collision=collided is not None and collided in self.sc.hazards,
            collision_hazard=(self.sc.hazards.index(collided)
                              if collided is not None and collided in self.sc.hazards else None),
            hazard_starts=[self._start_of(i) for i in self.sc.hazards],
            hazard_triggered=all(getattr(self.sc.world.objects[i].motion, "triggered", True)
                                 for i in self.sc.hazards),
            sim_time=t_end, frames=len(frames),
            mean_latency_ms=float(np.mean(lat)) if lat else math.nan,
            deadline_miss_rate=(sum(not f.deadline_met for f in frames) / len(frames)
                                if frames else math.nan),
            detections=dets, false_positives=fps, fp_rate=fps / dets if dets else math.nan,
            resolution_share={r: res.count(r) / len(res) for r in sorted(set(res))},
            mean_speed=float(np.mean(speeds)) if speeds else 0.0,
            min_speed_after_start=float(min(settled)),
            wall_s=wall, detector_wall_s=self.detector_wall,
        )

    def _start_of(self, index: int) -> float | None:
        t = getattr(self.sc.world.objects[index].motion, "t_trigger", 0.0)
        return float(t) if math.isfinite(t) else None


def run_closed_loop(scenario: Scenario, method: ClosedLoopMethod,
                    config: LoopConfig = DEFAULT_LOOP,
                    observer: Observer | None = None) -> tuple[RunMetrics, RunTrace]:
    """One run (see the module doc); deterministic for a seed when the method's timing is."""
    return ClosedLoop(scenario, method, config, observer).run()
