"""Multi-object tracking: a constant-velocity Kalman filter per track, Hungarian association.

Detections arrive in the world frame with the time of the sweep they were made from (not the
time the result arrived), so a late result updates the filter at the instant it describes and
the track is then predicted forward to now. State (x, y, vx, vy); a detection measures (x, y)
and, when the detector estimates velocity, (vx, vy) too. A track is confirmed after
``min_hits`` updates and dropped when not updated for ``max_age`` seconds.

Association runs in two stages, as in ByteTrack (Zhang et al., ECCV 2022): the confident
detections first, against every track; then an observation's tentative ones (scores under the
detection threshold) against the tracks still unmatched, within the tighter
``tentative_gate``. A tentative detection updates its track's position (not from its own
velocity, nor its class, size or yaw) and counts as a hit; it never starts a track. Given the
confident stage's 3 m gate and its velocities, the weak boxes of the clutter around parked
cars and pedestrians kept their tracks alive and sent parked cars towards the lane at 2 m/s:
the ego stalled in the first two dense-urban runs of the selection seeds. With
``tentative_confirms_only`` weak detections update only tracks not yet confirmed: they let the
one confident box of a half-hidden hazard start a confirmed track, but do not keep alive what
the confident boxes have stopped seeing.

With ``score_noise`` a confident detection's measurement noise (position and velocity
variance) is the configured one times ``(1 - score) / (1 - score_noise_ref)``, the NSA Kalman
filter of StrongSORT (Du et al., IEEE TMM 2023) at ``score_noise_ref`` 0: a box the detector is
sure of pulls its track harder than one it barely kept. Tentative boxes keep the plain noise.

With ``velocity_along_only`` a detection measures only its velocity's component along the
sensor's heading at the keyframe; a new track's velocity across it starts at zero with
``init_vel_sigma``. The reference models read motion across the ego's heading as still: on the
hazards of seeds 0-29, the boxes' speed towards the ego's path was at most 0.1 m/s for
pedestrians stepping out at 1.8-1.9 and trucks pulling out at 6.2-6.4 (medians over runs,
fixed 0.25 m; benchmarks/results/hazard_evidence_fixed_0.25.json), and that zero, taken as a
measurement at every update, pulls a crossing track's velocity back towards it. Off by
default: it did not help MURAL in the closed loop (3 hazard collisions of 30 on the
evaluation's seeds against 1, dense urban at 1.19x the finest fixed size's median;
benchmarks/results/along_velocity_selection/).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class TrackerConfig:
    gate: float = 3.0  # metres: farthest a detection may be from a track's prediction
    tentative_gate: float = 1.0  # metres: the same for a tentative (weak) detection
    # weak detections only confirm: they update tracks with fewer than min_hits hits
    tentative_confirms_only: bool = False
    min_hits: int = 2
    max_age: float = 0.8  # seconds without an update
    accel_sigma: float = 3.0  # m/s^2: process noise (white acceleration)
    pos_sigma: float = 0.3  # m: measurement noise of a position
    vel_sigma: float = 1.0  # m/s: a detector's velocity noise, where its Observation has none
    init_vel_sigma: float = 3.0  # m/s: prior on velocity without a measured one
    use_velocity: bool = True  # use the detector's velocity estimate
    # scale a confident detection's measurement noise (variance) by (1 - score) / (1 - ref):
    # StrongSORT's NSA Kalman filter (Du et al., 2023) is ref 0; a box scoring ``ref`` gets
    # pos_sigma and vel_sigma as they are, weaker ones more, more confident ones less
    score_noise: bool = False
    score_noise_ref: float = 0.0
    score_noise_velocity: bool = True  # the velocity noise too (False: positions only)
    score_noise_floor: float = 0.1  # the smallest (1 - score) counted
    yaw_history: int = 3  # latest detections' yaws kept per track (the planner's still rule)
    # measure only the detector velocity's component along the sensor's heading (Observation.
    # heading); the component across it is left to the positions (see the module doc)
    velocity_along_only: bool = False

    def __post_init__(self) -> None:
        if (self.min_hits < 1 or not self.gate > 0 or not self.tentative_gate > 0
                or not self.max_age > 0 or not self.accel_sigma > 0 or self.yaw_history < 1
                or not 0 < self.score_noise_floor <= 1 or not 0 <= self.score_noise_ref < 1):
            raise ValueError("TrackerConfig: min_hits >= 1, gate > 0, tentative_gate > 0, "
                             "max_age > 0, accel_sigma > 0, yaw_history >= 1, "
                             f"0 < score_noise_floor <= 1 and 0 <= score_noise_ref < 1; got {self}")


@dataclass(frozen=True)
class ClassNoise:
    """A detector's velocity noise (m/s) per class, ``default`` for the classes it has none
    for: a model's velocity error differs by class (the drive model's devkit AVE is 0.9 m/s for
    pedestrians and 6.7 for buses: the setup of benchmarks/results/per_class_vel_selection/),
    and one mean over them under-trusts the classes it reads well. It did not help that model
    in the closed loop: 9 hazard collisions of 60 on the selection seeds against 6 (the same
    folder)."""

    default: float
    per_class: tuple[tuple[str, float], ...] = ()

    def of(self, name: str) -> float:
        return dict(self.per_class).get(name, self.default)

    def describe(self) -> dict[str, Any]:
        return {"default": self.default, "per_class": dict(self.per_class)}


#: m/s for every box, or per class
VelocityNoise = float | ClassNoise


@dataclass
class Observation:
    """World-frame detections of one frame: boxes (K, 9), class names, scores, time, and the
    detector's velocity noise (m/s, one or per class; None: the tracker config's ``vel_sigma``)."""

    boxes: np.ndarray
    names: list[str]
    scores: np.ndarray
    time: float
    vel_sigma: VelocityNoise | None = None
    tentative: np.ndarray = field(default_factory=lambda: np.zeros((0, 9)))  # (J, 9)
    heading: float | None = None  # rad, world frame: the sensor's x axis at ``time``


@dataclass
class Track:
    uid: int
    x: np.ndarray  # (4,) x, y, vx, vy
    p: np.ndarray  # (4, 4)
    t: float  # time of the state
    size: np.ndarray  # (3,) l, w, h
    yaw: float
    name: str
    hits: int = 1
    last_update: float = 0.0
    recent_yaws: list[float] = field(default_factory=list)  # newest last

    def predicted(self, t: float) -> np.ndarray:
        """(4,) state at ``t`` without changing the track."""
        dt = t - self.t
        return np.array([self.x[0] + dt * self.x[2], self.x[1] + dt * self.x[3], self.x[2],
                         self.x[3]])


@dataclass
class TrackView:
    """What the planner sees of a confirmed track at one time (world frame)."""

    uid: int
    x: float
    y: float
    vx: float
    vy: float
    length: float
    width: float
    yaw: float
    name: str
    speed_sigma: float = 0.0  # m/s: the filter's standard deviation of the speed estimate
    hits: int = 0  # detections the track has had (0: unknown, counts as young to the planner)
    recent_yaws: tuple[float, ...] = ()  # the latest detections' yaws (empty: only ``yaw``)


def _speed_sigma(state: np.ndarray, p: np.ndarray) -> float:
    """Standard deviation of the speed along the estimated velocity (the larger axis of the
    velocity covariance when the speed is zero)."""
    v, pv = state[2:4], p[2:4, 2:4]
    speed = float(np.hypot(*v))
    if speed < 1e-9:
        return float(np.sqrt(np.linalg.eigvalsh(pv)[-1]))
    u = v / speed
    return float(np.sqrt(max(u @ pv @ u, 0.0)))


def _transition(dt: float, accel_sigma: float) -> tuple[np.ndarray, np.ndarray]:
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    g = np.array([[dt * dt / 2, 0], [0, dt * dt / 2], [dt, 0], [0, dt]])
    return f, accel_sigma**2 * g @ g.T


@dataclass
class Tracker:
    config: TrackerConfig = field(default_factory=TrackerConfig)
    tracks: list[Track] = field(default_factory=list)
    next_uid: int = 0

    def _predict(self, track: Track, t: float) -> None:
        dt = t - track.t
        if dt <= 0:
            return  # an observation older than the state: no backward prediction
        f, q = _transition(dt, self.config.accel_sigma)
        track.x = f @ track.x
        track.p = f @ track.p @ f.T + q
        track.t = t

    def _along(self, heading: float | None) -> np.ndarray | None:
        """The unit vector the detector's velocity is measured along (None: both axes)."""
        if not self.config.velocity_along_only or heading is None:
            return None
        return np.array([np.cos(heading), np.sin(heading)])

    def _measure(self, box: np.ndarray, vel_sigma: float, velocity: bool = True,
                 score: float | None = None, heading: float | None = None,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c = self.config
        pos_scale = vel_scale = 1.0
        if c.score_noise and score is not None:
            pos_scale = max(1.0 - float(score), c.score_noise_floor) / (1.0 - c.score_noise_ref)
            vel_scale = pos_scale if c.score_noise_velocity else 1.0
        pos_r = [pos_scale * c.pos_sigma**2] * 2
        if not (velocity and c.use_velocity and np.isfinite(box[7:9]).all()):
            return box[:2], np.eye(4)[:2], np.diag(pos_r)
        u = self._along(heading)
        if u is None:
            return box[[0, 1, 7, 8]], np.eye(4), np.diag(pos_r + [vel_scale * vel_sigma**2] * 2)
        h = np.zeros((3, 4))
        h[0, 0] = h[1, 1] = 1.0
        h[2, 2:] = u
        z = np.array([box[0], box[1], float(box[7:9] @ u)])
        return z, h, np.diag(pos_r + [vel_scale * vel_sigma**2])

    def _update_state(self, track: Track, box: np.ndarray, t: float, vel_sigma: float,
                      velocity: bool = True, score: float | None = None,
                      heading: float | None = None) -> None:
        z, h, r = self._measure(box, vel_sigma, velocity, score, heading)
        s = h @ track.p @ h.T + r
        k = track.p @ h.T @ np.linalg.inv(s)
        track.x = track.x + k @ (z - h @ track.x)
        track.p = (np.eye(4) - k @ h) @ track.p
        track.hits += 1
        track.last_update = t

    def _update(self, track: Track, box: np.ndarray, name: str, t: float, vel_sigma: float,
                score: float, heading: float | None) -> None:
        self._update_state(track, box, t, vel_sigma, score=score, heading=heading)
        track.size = 0.7 * track.size + 0.3 * box[3:6]
        track.yaw, track.name = float(box[6]), name
        track.recent_yaws = [*track.recent_yaws, track.yaw][-self.config.yaw_history:]

    def _new(self, box: np.ndarray, name: str, t: float, vel_sigma: float,
             heading: float | None) -> None:
        c = self.config
        measured = c.use_velocity and np.isfinite(box[7:9]).all()
        vel = box[7:9] if measured else np.zeros(2)
        vs = vel_sigma if c.use_velocity else c.init_vel_sigma
        p = np.diag([c.pos_sigma**2] * 2 + [vs**2] * 2)
        u = self._along(heading)
        if measured and u is not None:  # along u as measured; across it unknown
            across = np.array([-u[1], u[0]])
            vel = float(box[7:9] @ u) * u
            p[2:, 2:] = vs**2 * np.outer(u, u) + c.init_vel_sigma**2 * np.outer(across, across)
        self.tracks.append(Track(self.next_uid, np.array([box[0], box[1], *vel], float), p, t,
                                 box[3:6].astype(float), float(box[6]), name, 1, t,
                                 [float(box[6])]))
        self.next_uid += 1

    def update(self, obs: Observation) -> None:
        """Predict every track to the observation's time, associate, update, spawn, prune."""
        t = obs.time
        noise = self.config.vel_sigma if obs.vel_sigma is None else obs.vel_sigma

        def vel_sigma(name: str) -> float:
            return noise.of(name) if isinstance(noise, ClassNoise) else noise

        for tr in self.tracks:
            self._predict(tr, t)
        boxes = np.asarray(obs.boxes, np.float64).reshape(-1, 9)
        matched = self._associate(list(range(len(self.tracks))), boxes, t, self.config.gate)
        for r, c in matched:
            self._update(self.tracks[r], boxes[c], obs.names[c], t, vel_sigma(obs.names[c]),
                         obs.scores[c], obs.heading)
        left = sorted(set(range(len(self.tracks))) - {r for r, _ in matched})
        if self.config.tentative_confirms_only:
            left = [r for r in left if self.tracks[r].hits < self.config.min_hits]
        tentative = np.asarray(obs.tentative, np.float64).reshape(-1, 9)
        for r, c in self._associate(left, tentative, t, self.config.tentative_gate):
            self._update_state(self.tracks[r], tentative[c], t, vel_sigma(self.tracks[r].name),
                               velocity=False)
        used = {c for _, c in matched}
        for j in range(len(boxes)):
            if j not in used:
                self._new(boxes[j], obs.names[j], t, vel_sigma(obs.names[j]), obs.heading)
        self.tracks = [tr for tr in self.tracks if t - tr.last_update <= self.config.max_age]

    def _associate(self, rows: list[int], boxes: np.ndarray, t: float,
                   gate: float) -> list[tuple[int, int]]:
        """(track index, box index) pairs within the gate, Hungarian on centre distance;
        ``rows``: the track indices that may be matched."""
        if not rows or not len(boxes):
            return []
        pos = np.array([self.tracks[r].predicted(t)[:2] for r in rows])
        cost = np.hypot(*(pos[:, None, :] - boxes[None, :, :2]).transpose(2, 0, 1))
        ri, ci = linear_sum_assignment(np.where(cost <= gate, cost, 1e6))
        return [(rows[i], int(j)) for i, j in zip(ri, ci, strict=True) if cost[i, j] <= gate]

    def confirmed(self, t: float) -> list[TrackView]:
        """Confirmed, live tracks predicted to ``t``."""
        out = []
        for tr in self.tracks:
            if tr.hits < self.config.min_hits or t - tr.last_update > self.config.max_age:
                continue
            s = tr.predicted(t)
            out.append(TrackView(tr.uid, float(s[0]), float(s[1]), float(s[2]), float(s[3]),
                                 float(tr.size[0]), float(tr.size[1]), tr.yaw, tr.name,
                                 _speed_sigma(tr.x, tr.p), tr.hits, tuple(tr.recent_yaws)))
        return out
