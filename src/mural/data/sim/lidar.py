"""A spinning multi-beam LiDAR that ray-casts one revolution against a :class:`CastScene`.

The sensor knows nothing about roads or object classes: it sees triangles (each tagged with
the index of the object it belongs to), an infinite ground plane, and reflectivities. That
keeps the seam clean for a closed-loop simulation that moves its own objects.

Model: every ray of a revolution is cast at the same instant (no motion during the sweep).
The first hit along each ray, against the ground plane and every triangle (trimesh with the
embree backend), gives the range; gaussian noise of ``range_noise_sigma`` is added along the
ray; each return is dropped with probability ``dropout``; returns outside
[min_range, max_range] are lost. Intensity is ``255 * reflectivity * (0.2 + 0.8 cos i)``, with
``i`` the angle between the ray and the surface normal, times 5 % multiplicative noise,
clipped to 0..255.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from embreex import rtcore, rtcore_scene
from embreex.mesh_construction import TriangleMesh
from trimesh import util as trimesh_util

from mural.data.sim.recipe import SensorConfig

GROUND = -1  #: ray_object / point_object value of a ground return
NOTHING = -2  #: ray_object value of a ray that hit nothing within range

_DEVICE: rtcore.EmbreeDevice | None = None
# metres: slack of the conservative ray pre-selection, far above embree's float32 error
_REACH_MARGIN = 0.1


def _device() -> rtcore.EmbreeDevice:
    # one device for every scene: a new device per scene costs more than a small scene's build
    global _DEVICE
    if _DEVICE is None:
        _DEVICE = rtcore.EmbreeDevice()
    return _DEVICE


_FACE_ROWS: OrderedDict[bytes, np.ndarray] = OrderedDict()


def _face_rows(faces: np.ndarray) -> np.ndarray:
    """``faces`` as a 1-D object array of (i, j, k) tuples, cached for the last few meshes.

    embreex copies the index buffer in an untyped Cython loop (``faces[i][0]``), where a
    tuple row costs a fraction of a numpy row view; and the moving objects' layer has the
    same faces sweep after sweep (only the vertices move), so the tuples are made once.
    """
    key = faces.dtype.str.encode() + faces.tobytes()
    rows = _FACE_ROWS.get(key)
    if rows is None:
        rows = np.fromiter(map(tuple, faces.tolist()), dtype=object, count=len(faces))
        _FACE_ROWS[key] = rows
        if len(_FACE_ROWS) > 8:
            _FACE_ROWS.popitem(last=False)
    return rows


class EmbreeMesh:
    """An embree scene of one triangle soup, queried for the first triangle along rays.

    It reproduces trimesh's ``RayMeshIntersector`` bit for bit (the same scaling of the
    vertices into a box of diagonal 100 and the same float32 rounding), without building a
    ``trimesh.Trimesh`` and its caches every sweep.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        verts = np.array(vertices, dtype=np.float64)
        referenced = np.zeros(len(verts), dtype=bool)
        referenced[faces] = True
        used = verts[referenced]
        diag = float((np.ptp(used, axis=0) ** 2).sum() ** 0.5) if len(used) else 1.0
        self.scale = 100.0 / (diag if diag >= 1e-13 else 1.0)  # trimesh's tol.zero
        self.origin = verts.min(axis=0)
        scaled = ((verts - self.origin) * self.scale).astype(np.float32)
        try:
            self.scene = rtcore_scene.EmbreeScene(_device())
            TriangleMesh(scene=self.scene, vertices=scaled, indices=_face_rows(faces))
        except (TypeError, ValueError):  # an embreex that wants a typed index array
            self.scene = rtcore_scene.EmbreeScene(_device())
            TriangleMesh(scene=self.scene, vertices=scaled, indices=faces.astype(np.int32))

    def first(self, origin32: np.ndarray, unit32: np.ndarray) -> np.ndarray:
        """(R,) int32 first triangle along each ray (-1: none) from one float32 origin along
        float32 unit directions (R, 3)."""
        start = ((origin32.astype(np.float64) - self.origin) * self.scale).astype(np.float32)
        return self.scene.run(np.repeat(start[None], len(unit32), axis=0), unit32)


@dataclass
class MeshLayer:
    """Triangles in the world frame, each tagged with the index of the object it belongs to.

    The embree structure is built on first use and kept: a layer that does not change (the
    static world) is built once and cast against many times.
    """

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    face_object: np.ndarray  # (F,) int64
    # optional (K, 3) circles (x, y, radius) covering the layer in the xy plane: when given,
    # only rays whose azimuth can reach a circle are cast against this layer
    spans: np.ndarray | None = None
    # optional (K,) top (highest z) of what each span covers: with it, rays that pass above
    # every circle of their azimuth, or meet the ground before reaching one, are not cast
    tops: np.ndarray | None = field(default=None)

    @cached_property
    def normals(self) -> np.ndarray:
        """(F, 3) unit face normals."""
        c = self.vertices[self.faces]
        nrm = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
        return nrm / (np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-12)

    @cached_property
    def offsets(self) -> np.ndarray:
        """(F,) plane offsets: a point p on face f has normals[f] . p == offsets[f]."""
        return np.einsum("ij,ij->i", self.normals, self.vertices[self.faces[:, 0]])

    @cached_property
    def embree(self) -> EmbreeMesh:
        return EmbreeMesh(self.vertices, self.faces)


@dataclass
class CastScene:
    """Everything a sweep can hit, in the world frame: mesh layers and the ground plane.

    Layers let a caller keep a static layer across sweeps and rebuild only what moves (the
    embree build costs about as much per triangle as casting a sweep); the first hit over all
    layers wins.
    """

    layers: list[MeshLayer]
    object_reflectivity: np.ndarray  # (O,) float, 0..1, indexed like face_object
    ground_reflectivity: Callable[[np.ndarray], np.ndarray]  # (N, 2) world xy -> (N,)
    ground_z: float = 0.0


@dataclass
class Scan:
    """One revolution: the points, and what every ray hit (before noise and dropout)."""

    points: np.ndarray  # (N, 5) float32, ego frame: x, y, z, intensity, ring
    point_object: np.ndarray  # (N,) int64: object index, or GROUND
    ray_range: np.ndarray  # (R,) float64, true range of the first hit; inf if none
    ray_object: np.ndarray  # (R,) int64: object index, GROUND or NOTHING


@dataclass(frozen=True)
class _Placed:
    """The rays of a revolution turned by one sensor rotation."""

    dirs: np.ndarray  # (R, 3) float64 world-frame directions
    unit32: np.ndarray  # (R, 3) float32, as embree gets them (trimesh's rounding and unitize)
    vertical: bool  # the sensor's z axis is the world's: azimuth and elevation stay separate


class Lidar:
    """Ray directions are fixed in the sensor frame; :meth:`cast` places them with a pose."""

    def __init__(self, sensor: SensorConfig) -> None:
        self.sensor = sensor
        el = np.deg2rad(np.linspace(sensor.elevation_min_deg, sensor.elevation_max_deg,
                                    sensor.beams))  # fmt: skip
        az = 2 * np.pi * np.arange(sensor.azimuth_steps) / sensor.azimuth_steps
        # azimuth-major order, as a spinning sensor fires: all beams at one azimuth, then the next
        el_g, az_g = np.meshgrid(el, az)
        self.elevation = el_g.ravel()
        self.azimuth = az_g.ravel()
        self.ring = np.tile(np.arange(sensor.beams), sensor.azimuth_steps)
        ce = np.cos(self.elevation)
        self.directions = np.stack(
            [ce * np.cos(self.azimuth), ce * np.sin(self.azimuth), np.sin(self.elevation)], axis=1
        )
        self._beam_tan = np.tan(el)
        self._placed: tuple[bytes, _Placed] | None = None
        self._ground: tuple[_Placed, float, np.ndarray] | None = None

    @property
    def num_rays(self) -> int:
        return len(self.directions)

    def _place(self, rot: np.ndarray) -> _Placed:
        # a car driving straight keeps its rotation for a whole scene: place the rays once
        key = rot.tobytes()
        if self._placed is None or self._placed[0] != key:
            dirs = self.directions @ rot.T
            unit32 = trimesh_util.unitize(np.array(dirs, dtype=np.float32)).astype(np.float32)
            vertical = bool(np.array_equal(rot[2], [0.0, 0.0, 1.0]))
            self._placed = (key, _Placed(dirs, unit32, vertical))
        return self._placed[1]

    def _ground_range(self, rays: _Placed, drop: float) -> np.ndarray:
        """(R,) range along each ray to the ground plane ``drop`` metres below (above if
        positive) the sensor; inf for rays that do not point down. Read-only, cached."""
        if self._ground is None or self._ground[0] is not rays or self._ground[1] != drop:
            # rays pointing down meet the plane at drop / dz
            down = rays.dirs[:, 2] < -1e-9
            ground_r = np.full(len(rays.dirs), np.inf)
            ground_r[down] = drop / rays.dirs[down, 2]
            ground_r.flags.writeable = False
            self._ground = (rays, drop, ground_r)
        return self._ground[2]

    def _layer_hits(self, layer: MeshLayer, origin: np.ndarray, rays: _Placed, yaw: float,
                    ground_z: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Rays that hit a triangle of the layer: ray indices, ranges, triangle indices."""
        none = np.zeros(0, np.int64)
        if len(layer.faces) == 0:
            return none, np.zeros(0), none
        idx = self._reachable(layer, origin, yaw, ground_z, rays.vertical)
        if idx is None:
            idx = np.arange(len(rays.dirs))
        if len(idx) == 0:
            return none, np.zeros(0), none
        first = layer.embree.first(origin.astype(np.float32), rays.unit32[idx])
        hit = np.nonzero(first >= 0)[0]
        idx, tri = idx[hit], first[hit].astype(np.int64)
        nrm = layer.normals[tri]
        denom = np.einsum("ij,ij->i", rays.dirs[idx], nrm)
        ok = np.abs(denom) > 1e-9
        dist = (layer.offsets[tri[ok]] - nrm[ok] @ origin) / denom[ok]
        return idx[ok], dist, tri[ok]

    def _reachable(self, layer: MeshLayer, origin: np.ndarray, yaw: float, ground_z: float,
                   vertical: bool) -> np.ndarray | None:  # fmt: skip
        """Indices of the rays that may hit the layer first (None: all rays).

        Conservative: a ray is left out only where no triangle can be its first hit before
        the ground. Rays are azimuth-major and (with ``vertical``) the sensor spins about the
        world's z axis, so each span circle covers a block of azimuth steps; per step, the
        nearest circle and the highest top decide which beams can reach: a beam pointing up
        that is above the top at the nearest circle, or one pointing down that meets the
        ground before it, cannot hit anything there.
        """
        spans = layer.spans
        if spans is None:
            return None
        if len(spans) == 0:
            return np.zeros(0, dtype=np.int64)
        n_az, beams = self.sensor.azimuth_steps, self.sensor.beams
        step = 2 * np.pi / n_az
        rel = spans[:, :2] - origin[:2]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        inside = dist <= spans[:, 2]
        # azimuth steps count from the sensor's x axis, which points along ``yaw``
        centre = np.round((np.arctan2(rel[:, 1], rel[:, 0]) - yaw) / step).astype(np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.minimum(spans[:, 2] / np.where(inside, 1.0, dist), 1.0)
        half = np.ceil(np.arcsin(ratio) / step).astype(np.int64) + 1
        count = np.where(inside, n_az, np.minimum(2 * half + 1, n_az))
        start = np.where(count == n_az, 0, centre - half)
        owner = np.repeat(np.arange(len(spans)), count)
        pos = np.arange(len(owner)) - np.repeat(np.cumsum(count) - count, count)
        bins = (start[owner] + pos) % n_az
        near = np.full(n_az, np.inf)
        np.minimum.at(near, bins, np.maximum(dist - spans[:, 2], 0.0)[owner])
        ok = np.broadcast_to((near <= self.sensor.max_range + _REACH_MARGIN)[:, None],
                             (n_az, beams))  # fmt: skip
        if layer.tops is not None and vertical:
            top = np.full(n_az, -np.inf)
            np.maximum.at(top, bins, layer.tops[owner])
            tan, z0 = self._beam_tan, float(origin[2])
            with np.errstate(invalid="ignore"):
                above = (tan > 0) & (z0 + near[:, None] * tan > top[:, None] + _REACH_MARGIN)
            ok = ok & ~above
            if z0 > ground_z:
                with np.errstate(divide="ignore"):
                    ground_at = np.where(tan < 0, (z0 - ground_z) / -tan, np.inf)
                ok = ok & ~(ground_at < near[:, None] - _REACH_MARGIN)
        return np.nonzero(ok.ravel())[0]

    def _mesh_hits(self, scene: CastScene, origin: np.ndarray, rays: _Placed,
                   yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Per ray over all layers: range (inf if none), layer and triangle of the hit (-1)."""
        n = len(rays.dirs)
        best = np.full(n, np.inf)
        layer_of = np.full(n, -1, dtype=np.int64)
        tri_of = np.full(n, -1, dtype=np.int64)
        for k, layer in enumerate(scene.layers):
            idx, dist, tri = self._layer_hits(layer, origin, rays, yaw, scene.ground_z)
            closer = dist < best[idx]
            won = idx[closer]
            best[won], layer_of[won], tri_of[won] = dist[closer], k, tri[closer]
        return best, layer_of, tri_of

    def cast(self, scene: CastScene, pose: np.ndarray, rng: np.random.Generator) -> Scan:
        """Cast one revolution from the sensor at ``pose`` (4x4 world-from-sensor)."""
        s = self.sensor
        rot, origin = pose[:3, :3], pose[:3, 3]
        rays = self._place(rot)
        dirs = rays.dirs
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        mesh_r, layer_of, tri_of = self._mesh_hits(scene, origin, rays, yaw)
        obj = np.full(len(dirs), NOTHING, dtype=np.int64)
        for k, layer in enumerate(scene.layers):
            won = np.nonzero(layer_of == k)[0]
            obj[won] = layer.face_object[tri_of[won]]
        ground_r = self._ground_range(rays, float(scene.ground_z - origin[2]))
        on_ground = ground_r < mesh_r
        rng_true = np.where(on_ground, ground_r, mesh_r)
        obj = np.where(on_ground, GROUND, obj)
        lost = ~(rng_true <= s.max_range) | (rng_true < s.min_range)
        obj[lost] = NOTHING
        rng_true[lost] = np.inf

        keep = np.nonzero(~lost & (rng.random(len(dirs)) >= s.dropout))[0]
        r = rng_true[keep] + rng.normal(0.0, s.range_noise_sigma, len(keep))
        g = on_ground[keep]
        cos_i = np.empty(len(keep))
        # a kept return is the ground or a triangle (a ray that hit nothing is lost)
        on_mesh = keep[~g]
        nrm = np.empty((len(on_mesh), 3))
        for k, layer in enumerate(scene.layers):
            mine = layer_of[on_mesh] == k
            nrm[mine] = layer.normals[tri_of[on_mesh[mine]]]
        cos_i[~g] = np.abs(np.einsum("ij,ij->i", dirs[on_mesh], nrm))
        on_gnd = keep[g]
        cos_i[g] = np.abs(dirs[on_gnd, 2])  # the ground's normal is +z
        refl = scene.object_reflectivity[np.maximum(obj[keep], 0)]
        hit_xy = origin[:2] + dirs[on_gnd, :2] * rng_true[on_gnd][:, None]
        refl[g] = scene.ground_reflectivity(hit_xy)
        inten = 255.0 * refl * (0.2 + 0.8 * cos_i) * (1.0 + 0.05 * rng.standard_normal(len(keep)))
        points = np.empty((len(keep), 5), dtype=np.float32)
        points[:, :3] = self.directions[keep] * r[:, None]
        points[:, 3] = np.clip(inten, 0.0, 255.0)
        points[:, 4] = self.ring[keep]
        return Scan(points, obj[keep], rng_true, obj)
